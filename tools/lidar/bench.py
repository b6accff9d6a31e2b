"""Issue #26's benchmark: LiDAR place recognition through the real server, with the
references in the same run on the same scans.

It starts ``placedb serve`` (a release build by default) on 127.0.0.1 with a fresh data
directory and ``--encode-threads 1`` (so encode times are one core's), creates a map
whose channel a Scan Context encoder fills with FPFH local features, adds robot A's scans
as places (sent as clouds: the server encodes them), and sends every scan of robots B
and C as a query cloud:

- retrieval: ``rerank`` none (ring-key k-NN, 25 candidates, then the column-shift
  distance) → Recall@1/@5 at 5 m and 10 m, the precision–recall curve over the top-1
  distance, the yaw error of the shift; beside the NumPy reference Scan Context
  (``scancontext_ref.py``, from the paper) on the same scans, and MapClosures
  (``references.map_closures_run``) unless ``--skip-map-closures``;
- verification: ``rerank`` RANSAC on the true pairs' queries → the share verified, the
  rotation and translation error of the returned transform against the ground truth,
  beside Open3D's FPFH + RANSAC on the same pairs (and Open3D + ICP, for scale);
- time: the server's encode time per scan (its ``Timing.encode_ms`` and
  ``/metrics``), the NumPy reference's descriptor time, Open3D's feature time.

Run: ``/tmp/bv/bin/python tools/lidar/bench.py --data /tmp/lidar-data`` (the dataset from
``terrain.py``; the venv needs the placedb client: ``pip install ./clients/python``).
Prints a table and writes ``--out`` (JSON) and a PR plot next to it. Asserts nothing.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
sys.path.insert(0, str(HERE))

import references as ref  # noqa: E402
import scancontext_ref as sc  # noqa: E402
import terrain  # noqa: E402

import placedb  # noqa: E402


def distractors(data: Path, meta: list[dict], n: int, seed: int = 26) -> list[np.ndarray]:
    """``n`` scans of the same world at seeded random poses at least 15 m from every route
    keyframe (so never a true match), cached in ``data``/distractors: they grow the
    database so the ring-key phase has something to narrow."""
    out = data / "distractors"
    files = [out / f"{i:04d}.npy" for i in range(n)]
    if all(f.exists() for f in files):
        return [np.load(f) for f in files]
    out.mkdir(exist_ok=True)
    world, _, _ = terrain.build_world(seed)
    lidar = terrain.Lidar.with_beams(32)
    rng = np.random.default_rng([seed, 2])
    keyframes = np.array([(m["x"], m["y"]) for m in meta])
    scans = []
    while len(scans) < n:
        x, y = rng.uniform(20, world.extent_m - 20, 2)
        if np.min(np.hypot(*(keyframes - (x, y)).T)) < 15:
            continue
        pts = terrain.scan(world, x, y, rng.uniform(-np.pi, np.pi), lidar, rng)
        if len(pts) < 10_000:  # inside a rock
            continue
        np.save(files[len(scans)], pts)
        scans.append(pts)
        print(f"\rdistractors: {len(scans)}/{n}", end="", flush=True)
    print()
    return scans


def start_server(binary: Path, data_dir: Path, log: Path) -> tuple[subprocess.Popen, str, str]:
    """The server on port 0; its gRPC and HTTP addresses from its start-up lines."""
    proc = subprocess.Popen(
        [str(binary), "serve", "--data-dir", str(data_dir), "--grpc-addr", "127.0.0.1:0",
         "--http-addr", "127.0.0.1:0", "--encode-threads", "1"],
        stdout=subprocess.PIPE, stderr=open(log, "wb"), text=True)
    grpc = http = None
    deadline = time.time() + 60
    while (grpc is None or http is None) and time.time() < deadline:
        line = proc.stdout.readline()
        if not line:
            raise SystemExit(f"the server exited; see {log}")
        if "grpc listening on" in line:
            grpc = line.rsplit(" ", 1)[-1].strip()
        elif "http listening on" in line:
            http = line.rsplit(" ", 1)[-1].strip()
    if grpc is None or http is None:
        raise SystemExit(f"the server did not start; see {log}")
    return proc, grpc, http


def metric(http: str, name: str) -> float:
    text = urllib.request.urlopen(f"http://{http}/metrics").read().decode()
    for line in text.splitlines():
        if line.startswith(name + " "):
            return float(line.split()[-1])
    return float("nan")


def quat(yaw: float) -> tuple[float, float, float, float]:
    return (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))


def pct(values, q) -> float:
    return float(np.percentile(values, q)) if len(values) else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", default="/tmp/lidar-data", help="a dataset written by terrain.py")
    ap.add_argument("--bin", default=str(REPO / "target/release/placedb"), help="the server binary")
    ap.add_argument("--out", default=str(REPO / "target/lidar-bench.json"))
    ap.add_argument("--radius", type=float, default=5.0, help="same place: sensors within this (m)")
    ap.add_argument("--skip-map-closures", action="store_true")
    ap.add_argument("--skip-open3d", action="store_true")
    ap.add_argument("--distractors", type=int, default=0,
                    help="add this many scans from elsewhere on the terrain to the database")
    args = ap.parse_args()

    scans, meta = terrain.load(args.data)
    db = [i for i, m in enumerate(meta) if m["robot"] == "A"]
    qs = [i for i, m in enumerate(meta) if m["robot"] != "A"]
    meta_db, meta_q = [meta[i] for i in db], [meta[i] for i in qs]
    print(f"dataset {args.data}: {len(db)} database scans (A), {len(qs)} queries (B, C), "
          f"{np.mean([len(s) for s in scans]):.0f} points a scan")

    extra = distractors(Path(args.data), meta, args.distractors) if args.distractors else []
    out_extra = len(extra)
    work = Path(tempfile.mkdtemp(prefix="placedb-lidar-"))
    proc, grpc, http = start_server(Path(args.bin), work / "data", work / "server.log")
    out: dict = {"dataset": args.data, "n_db": len(db), "n_q": len(qs), "distractors": out_extra}
    try:
        client = placedb.Client(grpc)
        client.wait_ready()
        client.create_map("moon", {"scan": (0, "l2", "sc")},
                          lidar_encoders=[placedb.LidarEncoder(name="sc", local_features=True)])
        t = time.perf_counter()
        id_of: dict[int, int] = {}
        for start in range(0, len(db), 8):
            batch = db[start:start + 8]
            places = [placedb.Place(robot="A", stamp_ns=1 + meta[i]["index"], cloud=scans[i],
                                    pose=(meta[i]["x"], meta[i]["y"], meta[i]["z"], *quat(meta[i]["yaw"])))
                      for i in batch]
            for i, pid in zip(batch, client.add_places("moon", places)):
                id_of[pid] = db.index(i)
        for start in range(0, len(extra), 8):
            places = [placedb.Place(robot="Z", cloud=p) for p in extra[start:start + 8]]
            for k, pid in enumerate(client.add_places("moon", places)):
                id_of[pid] = len(db) + start + k  # never a true match
        add_s = time.perf_counter() - t
        clouds, cloud_s = metric(http, "placedb_clouds_encoded"), metric(http, "placedb_cloud_encode_seconds")

        # Retrieval, then verification on the same queries.
        idx = np.zeros((len(qs), 5), dtype=int)
        dist = np.zeros((len(qs), 5))
        yaw = np.zeros(len(qs))
        enc_ms, ret_ms = [], []
        for n, i in enumerate(qs):
            hits = client.query("moon", cloud=scans[i], k=5)
            row = [id_of[h.place_id] for h in hits] + [-1] * (5 - len(hits))
            idx[n], dist[n, :len(hits)] = row[:5], [h.global_distance for h in hits]
            yaw[n] = hits[0].yaw_rad if hits else float("nan")
            enc_ms.append(hits.timing.encode_ms)
            ret_ms.append(hits.timing.total_ms - hits.timing.encode_ms)
        # Ring-key candidates the shift distance sees: the paper's 10, the default 25, 50.
        m5 = terrain.truth(meta_db, meta_q, args.radius)
        m10 = terrain.truth(meta_db, meta_q, 2 * args.radius)
        out["server_R1_by_candidates"] = {}
        for cands in (10, 25, 50):
            top = [id_of[h.place_id] for i in qs for h in client.query("moon", cloud=scans[i], k=1, candidates=cands)[:1]]
            out["server_R1_by_candidates"][cands] = sc.recall_at_k([[t] for t in top], m5, 1)
        ver = []
        pairs = terrain.true_pairs(meta_db, meta_q, args.radius)
        for qi, di in pairs:
            t = time.perf_counter()
            hits = client.query("moon", cloud=scans[qs[qi]], k=1, rerank="ransac", seed=1)
            wall = time.perf_counter() - t
            top = hits[0] if hits else None
            # Any database scan within the radius is a right answer, and one within twice it
            # (the next keyframe along) is the right area: its own pose is the truth.
            hit = id_of[top.place_id] if top is not None else -1
            got = hit in m10[qi] and top.rigid_transform is not None
            T_gt = terrain.relative_transform(meta_db[hit], meta_q[qi]) if got else None
            ver.append(dict(q=qi, d=di, hit=hit, verified=bool(got), within_radius=bool(hit in m5[qi]),
                            inliers=top.inliers_lidar if top else 0,
                            note=top.note if top else "no hit",
                            rot=ref.rotation_error_deg(top.rigid_transform, T_gt) if got else None,
                            trans=ref.translation_error_m(top.rigid_transform, T_gt) if got else None,
                            rerank_ms=hits.timing.rerank_ms, wall_ms=wall * 1e3))
    finally:
        proc.terminate()
        proc.wait(10)

    # The NumPy reference on the same database (A and any distractors) and queries.
    t = time.perf_counter()
    descs = np.stack([sc.descriptor(p) for p in scans])
    ddesc = np.stack([sc.descriptor(p) for p in extra]) if extra else np.zeros((0, *descs.shape[1:]), descs.dtype)
    desc_s = (time.perf_counter() - t) / (len(scans) + len(extra))
    db_descs = np.concatenate([descs[db], ddesc])
    t = time.perf_counter()
    ridx, rdist, rshift = sc.search(db_descs, descs[qs], candidates=25, top=5)
    search_s = (time.perf_counter() - t) / len(qs)
    for r in (args.radius, 2 * args.radius):
        m = terrain.truth(meta_db, meta_q, r)
        for name, (i_, d_) in (("server", (idx, dist)), ("numpy", (ridx, rdist))):
            p = sc.pr_curve(i_[:, 0], d_[:, 0], m)
            out[f"{name}@{r:g}m"] = dict(R1=sc.recall_at_k(i_, m, 1), R5=sc.recall_at_k(i_, m, 5),
                                         f1_max=p["f1_max"], ap=p["ap"], recall_at_p1=p["recall_at_p1"],
                                         positives=sum(len(x) > 0 for x in m))
            if r == args.radius:
                out[f"pr_{name}"] = p
    # The ring-key phase's cost: the shift distance over the whole database instead.
    full, _, _ = sc.search(db_descs, descs[qs], candidates=len(db_descs), top=5)
    out["numpy_exhaustive@5m"] = dict(R1=sc.recall_at_k(full, m5, 1), R5=sc.recall_at_k(full, m5, 5))
    yerr = [abs(math.degrees(math.atan2(math.sin(yaw[n] - (meta_q[n]["yaw"] - meta_db[idx[n, 0]]["yaw"])),
                                        math.cos(yaw[n] - (meta_q[n]["yaw"] - meta_db[idx[n, 0]]["yaw"])))))
            for n in range(len(qs)) if len(m5[n]) and idx[n, 0] in m5[n]]
    ryaw = [abs(math.degrees(math.atan2(math.sin(e_), math.cos(e_))))
            for n in range(len(qs)) if len(m5[n]) and ridx[n, 0] in m5[n]
            for e_ in [-sc.yaw_of_shift(rshift[n, 0]) - (meta_q[n]["yaw"] - meta_db[ridx[n, 0]]["yaw"])]]
    out["yaw_err_deg"] = dict(server_median=pct(yerr, 50), server_p95=pct(yerr, 95),
                              numpy_median=pct(ryaw, 50), numpy_p95=pct(ryaw, 95))
    out["time_ms"] = dict(server_encode_per_cloud=1e3 * cloud_s / max(clouds, 1),
                          server_query_encode_median=pct(enc_ms, 50),
                          server_retrieve_median=pct(ret_ms, 50), numpy_descriptor=1e3 * desc_s,
                          numpy_search=1e3 * search_s, server_add_per_place=1e3 * add_s / (len(db) + len(extra)))
    ok = [v for v in ver if v["verified"]]
    out["server_ransac_failures"] = [v for v in ver if not v["verified"]]
    out["server_ransac"] = dict(pairs=len(ver), verified=len(ok), verified_within_radius=sum(v["within_radius"] for v in ok),
                                rot_median=pct([v["rot"] for v in ok], 50), rot_p95=pct([v["rot"] for v in ok], 95),
                                trans_median=pct([v["trans"] for v in ok], 50),
                                trans_p95=pct([v["trans"] for v in ok], 95),
                                rerank_ms_median=pct([v["rerank_ms"] for v in ver], 50))
    if not args.skip_open3d:
        o3 = [ref.open3d_register_detail(scans[qs[qi]], scans[db[di]], refine_icp=True) for qi, di in pairs]
        gts = [terrain.relative_transform(meta_db[di], meta_q[qi]) for qi, di in pairs]
        for key, name in (("T", "open3d_ransac"), ("T_icp", "open3d_ransac_icp")):
            rot = [ref.rotation_error_deg(o[key], g) for o, g in zip(o3, gts)]
            tr = [ref.translation_error_m(o[key], g) for o, g in zip(o3, gts)]
            good = [k for k in range(len(o3)) if rot[k] < 5 and tr[k] < 2]
            out[name] = dict(pairs=len(o3), within_5deg_2m=len(good), rot_median=pct(rot, 50), rot_p95=pct(rot, 95),
                             trans_median=pct(tr, 50), trans_p95=pct(tr, 95))
        out["time_ms"]["open3d_features_per_scan"] = 1e3 * np.median([o["feature_s"] for o in o3]) / 2
        out["time_ms"]["open3d_ransac_per_pair"] = 1e3 * np.median([o["ransac_s"] for o in o3])
    if not args.skip_map_closures:
        mc = ref.map_closures_run([scans[i] for i in db], [scans[i] for i in qs])
        best = [[b] if b is not None and b >= 0 else [] for b in mc["best"]]
        out["map_closures@5m"] = dict(R1=sc.recall_at_k(best, m5, 1),
                                      accepted_correct=sum(1 for n, a in enumerate(mc["accepted"])
                                                           if a and best[n] and best[n][0] in m5[n]))
    report(out)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1, default=lambda x: np.asarray(x).tolist()))
    plot(out, Path(args.out).with_suffix(".png"))
    print(f"wrote {args.out}")


def report(o: dict) -> None:
    r = "5m"
    print(f"\nretrieval ({o['n_q']} queries, {o[f'server@{r}']['positives']} with a true match within {r}; "
          f"database {o['n_db']} scans + {o['distractors']} distractors):")
    print(f"{'':28} {'R@1':>6} {'R@5':>6} {'maxF1':>6} {'AP':>6} {'R@P=1':>6}")
    for name, key in (("placedb (server)", f"server@{r}"), ("NumPy reference", f"numpy@{r}"),
                      ("placedb @10 m", "server@10m"), ("NumPy reference @10 m", "numpy@10m")):
        v = o[key]
        print(f"{name:28} {v['R1']:6.3f} {v['R5']:6.3f} {v['f1_max']:6.3f} {v['ap']:6.3f} {v['recall_at_p1']:6.3f}")
    v = o["numpy_exhaustive@5m"]
    print(f"{'NumPy, shift over all (no key)':28} {v['R1']:6.3f} {v['R5']:6.3f}")
    print("placedb R@1 by ring-key candidates: " + ", ".join(f"{k}: {v:.3f}" for k, v in o["server_R1_by_candidates"].items()))
    if "map_closures@5m" in o:
        v = o["map_closures@5m"]
        print(f"{'MapClosures (best closure)':28} {v['R1']:6.3f}      —  (accepted and correct: {v['accepted_correct']})")
    y = o["yaw_err_deg"]
    print(f"yaw from the column shift: median {y['server_median']:.2f}°, p95 {y['server_p95']:.2f}° "
          f"(reference {y['numpy_median']:.2f}° / {y['numpy_p95']:.2f}°)")
    s = o["server_ransac"]
    print(f"\nverification of the {s['pairs']} true pairs (rotation °, translation m; median / p95):")
    print(f"  placedb RANSAC+ICP  verified {s['verified']:3d} ({s['verified_within_radius']} to a scan within {r}, "
          f"the rest to the next one)")
    print(f"  {'':18}  {'':13}  rot {s['rot_median']:.2f} / {s['rot_p95']:.2f}"
          f"  trans {s['trans_median']:.2f} / {s['trans_p95']:.2f}   rerank {s['rerank_ms_median']:.1f} ms/query")
    for name in ("open3d_ransac", "open3d_ransac_icp"):
        if name in o:
            v = o[name]
            print(f"  {name:18}  ≤5°,2m  {v['within_5deg_2m']:3d}  rot {v['rot_median']:.2f} / {v['rot_p95']:.2f}"
                  f"  trans {v['trans_median']:.2f} / {v['trans_p95']:.2f}")
    t = o["time_ms"]
    print("\ntime (ms): " + ", ".join(f"{k} {v:.1f}" for k, v in t.items()))


def plot(o: dict, path: Path) -> None:
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    fig, ax = plt.subplots(figsize=(5, 4))
    for key, label, style in (("pr_server", "placedb (server)", dict(lw=4, alpha=0.5)),
                              ("pr_numpy", "NumPy reference", dict(lw=1.5, ls="--", color="k"))):
        p = o[key]
        ax.plot(p["recall"], p["precision"], label=f"{label}, AP {p['ap']:.3f}", drawstyle="steps-post", **style)
    ax.set_xlabel("recall")
    ax.set_ylabel("precision")
    ax.set_title("Scan Context on simulated lunar scans (5 m)")
    ax.set_ylim(0, 1.02)
    ax.legend(loc="lower left")
    fig.tight_layout()
    fig.savefig(path, dpi=120)


if __name__ == "__main__":
    main()
