"""Issue #34's benchmark: does LiDAR verification ever rank a revisit below where Scan
Context alone put it, and how good is the same-place decision, per scene.

For each scene folder written by ``scenes.py`` it starts ``placedb serve`` (release build)
on 127.0.0.1 with a fresh data directory, creates a map with one Scan Context channel and
FPFH features (the encoder's defaults unless ``--max-range`` / ``--sensor-height``), adds
the database scans as clouds and sends every query scan twice, ``k`` 25 of 25 ring-key
candidates: ``rerank`` none (the column-shift distance) and RANSAC (verified). Beside it,
in the same run, the NumPy Scan Context written from the paper (``scancontext_ref.py``)
on the same scans, and, with ``--open3d``, Open3D's FPFH + RANSAC + ICP on the true pairs
for the transform.

Reported per scene: R@1 / R@5 (a hit is right within ``--radius`` m) for Scan Context
alone, verified, and the reference; the verified transform's error against the truth;
precision / recall of ``is_match`` at the map's default threshold and the PR curve over
the top-1 score; the re-rank time. ``--bin-old`` runs a second binary on the same scene
in the same run (an A/B). Every candidate's fields are kept in ``--out`` (JSON) for
calibration. Asserts nothing.

Run: ``/tmp/bv/bin/python tools/lidar/rank_bench.py --scenes /tmp/scenes [--open3d]``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
sys.path.insert(0, str(HERE))

import scancontext_ref as sc  # noqa: E402
import scenes  # noqa: E402
import terrain  # noqa: E402
from bench import pct, quat, start_server  # noqa: E402

import placedb  # noqa: E402

K = 25


def hit_row(h, index_of: dict[int, int]) -> dict:
    return dict(db=index_of[h.place_id], d=h.global_distance, score=h.score, inliers=h.inliers_lidar,
                match=bool(h.is_match), overlap=h.overlap, T=None if h.rigid_transform is None else np.asarray(h.rigid_transform).tolist(),
                note=h.note)


def run_server(binary: Path, db_scans, meta_db, q_scans, args) -> dict:
    work = Path(tempfile.mkdtemp(prefix="placedb-rank-"))
    proc, grpc, _ = start_server(binary, work / "data", work / "server.log")
    try:
        client = placedb.Client(grpc)
        client.wait_ready()
        enc = dict(name="sc", local_features=True)
        if args.max_range:
            enc["max_range_m"] = args.max_range
        if args.sensor_height:
            enc["sensor_height_m"] = args.sensor_height
        client.create_map("eval", {"scan": (0, "l2", "sc")}, lidar_encoders=[placedb.LidarEncoder(**enc)])
        index_of: dict[int, int] = {}
        for start in range(0, len(db_scans), 8):
            places = [placedb.Place(robot="db", stamp_ns=1 + i, cloud=db_scans[i],
                                    pose=(meta_db[i]["x"], meta_db[i]["y"], meta_db[i]["z"], *quat(meta_db[i]["yaw"])))
                      for i in range(start, min(start + 8, len(db_scans)))]
            for k, pid in enumerate(client.add_places("eval", places)):
                index_of[pid] = start + k
        out = dict(none=[], ransac=[], count=[], rerank_ms=[], none_ms=[], ten_ms=[])
        for cloud in q_scans:
            hits = client.query("eval", cloud=cloud, k=K, candidates=K)
            out["none"].append([hit_row(h, index_of) for h in hits])
            out["none_ms"].append(hits.timing.total_ms - hits.timing.encode_ms)
            extra = {"ratio_test": args.ratio} if args.ratio else {}
            hits = client.query("eval", cloud=cloud, k=K, candidates=K, rerank="ransac", seed=1, **extra)
            out["ransac"].append([hit_row(h, index_of) for h in hits])
            out["rerank_ms"].append(hits.timing.rerank_ms)
            # Inlier counting, the RANSAC scoring before #34 (still SCORING_COUNT).
            hits = client.query("eval", cloud=cloud, k=K, candidates=K, rerank="ransac", seed=1, scoring="count")
            out["count"].append([hit_row(h, index_of) for h in hits])
            # #34's latency yardstick: a verified query over 10 candidates, end to end.
            t = time.perf_counter()
            client.query("eval", cloud=cloud, k=10, candidates=10, rerank="ransac", seed=1)
            out["ten_ms"].append(1e3 * (time.perf_counter() - t))
        return out
    finally:
        proc.terminate()
        proc.wait(10)


def latency_ab(old: Path, new: Path, db_scans, meta_db, q_scans, args, rounds: int = 3) -> dict:
    """#34's latency yardstick, fair on a noisy machine: both binaries serve the same map
    at once and every query goes to one and then the other (order alternating), a
    verified query over 10 candidates end to end; medians in ms."""
    procs, clients = [], []
    work = Path(tempfile.mkdtemp(prefix="placedb-ab-"))
    try:
        for label, binary in (("old", old), ("new", new)):
            proc, grpc, _ = start_server(binary, work / label / "data", work / f"{label}.log")
            procs.append(proc)
            c = placedb.Client(grpc)
            c.wait_ready()
            c.create_map("eval", {"scan": (0, "l2", "sc")},
                         lidar_encoders=[placedb.LidarEncoder(name="sc", local_features=True)])
            for start in range(0, len(db_scans), 8):
                c.add_places("eval", [placedb.Place(robot="db", stamp_ns=1 + i, cloud=db_scans[i])
                                      for i in range(start, min(start + 8, len(db_scans)))])
            clients.append(c)
        ms = {"old": [], "new": []}
        for r in range(rounds):
            for n, cloud in enumerate(q_scans):
                order = (0, 1) if (n + r) % 2 == 0 else (1, 0)
                for i in order:
                    t = time.perf_counter()
                    clients[i].query("eval", cloud=cloud, k=10, candidates=10, rerank="ransac", seed=1)
                    ms[("old", "new")[i]].append(1e3 * (time.perf_counter() - t))
        return {k: dict(median=pct(v, 50), p90=pct(v, 90), n=len(v)) for k, v in ms.items()}
    finally:
        for proc in procs:
            proc.terminate()
            proc.wait(10)


def recall(ranked: list[list[int]], truth: list[np.ndarray], k: int) -> tuple[int, int]:
    """(queries with a right answer in their top k, queries with any right answer)."""
    pos = [n for n, t in enumerate(truth) if len(t)]
    return sum(any(d in truth[n] for d in ranked[n][:k]) for n in pos), len(pos)


def claim_right(h: dict, m_db: dict, m_q: dict) -> bool:
    """A same-place claim is right when its transform is a usable loop closure: within
    1 m and 5 deg of the truth (a neighbour 6 m off with a 2 cm transform is right; a
    radius alone would call it wrong)."""
    if h["T"] is None:
        return False
    gt = terrain.relative_transform(m_db, m_q)
    T = np.asarray(h["T"]).reshape(4, 4)
    c = (np.trace(T[:3, :3] @ gt[:3, :3].T) - 1) / 2
    return float(np.linalg.norm(T[:3, 3] - gt[:3, 3])) < 1.0 and math.degrees(math.acos(max(-1.0, min(1.0, c)))) < 5.0


def decision(rows: list[list[dict]], truth: list[np.ndarray], meta_db, meta_q) -> dict:
    """Precision and recall of ``is_match`` on the top-1 hit, and the curve over its score.
    Precision: claims whose transform is right (``claim_right``), and, beside it, claims
    within the radius; recall: right claims over the queries with a true place within the
    radius."""
    pos = sum(len(t) > 0 for t in truth)
    claims = [(r[0]["score"], claim_right(r[0], meta_db[r[0]["db"]], meta_q[n]), r[0]["match"],
               r[0]["db"] in truth[n], len(truth[n]) > 0) for n, r in enumerate(rows) if r]
    tp = sum(1 for _, ok, m, _, _ in claims if m and ok)
    fp = sum(1 for _, ok, m, _, _ in claims if m and not ok)
    found = sum(1 for _, ok, m, _, has in claims if m and ok and has)
    near = sum(1 for _, _, m, inside, _ in claims if m and inside)
    curve, best_f1 = [], (0.0, 0.0)
    for s, _, _, _, _ in sorted(claims, key=lambda c: -c[0]):
        t = sum(1 for c in claims if c[0] >= s and c[1])
        f = sum(1 for c in claims if c[0] >= s and not c[1])
        p, r = t / max(t + f, 1), sum(1 for c in claims if c[0] >= s and c[1] and c[4]) / max(pos, 1)
        curve.append((float(s), p, r))
        best_f1 = max(best_f1, (2 * p * r / max(p + r, 1e-9), float(s)))
    return dict(tp=tp, fp=fp, positives=pos, precision=tp / max(tp + fp, 1), recall=found / max(pos, 1),
                precision_radius=near / max(tp + fp, 1), f1_max=best_f1[0], f1_at=best_f1[1], curve=curve)


def transform_errors(rows, meta_db, meta_q, truth) -> dict:
    rot, trans = [], []
    for n, r in enumerate(rows):
        if r and r[0]["T"] is not None and r[0]["db"] in truth[n]:
            gt = terrain.relative_transform(meta_db[r[0]["db"]], meta_q[n])
            T = np.asarray(r[0]["T"]).reshape(4, 4)
            c = (np.trace(T[:3, :3] @ gt[:3, :3].T) - 1) / 2
            rot.append(math.degrees(math.acos(max(-1.0, min(1.0, c)))))
            trans.append(float(np.linalg.norm(T[:3, 3] - gt[:3, 3])))
    return dict(n=len(rot), rot_median=pct(rot, 50), rot_p95=pct(rot, 95), trans_median=pct(trans, 50),
                trans_p95=pct(trans, 95))


def open3d_errors(db_scans, meta_db, q_scans, meta_q, truth) -> dict:
    import references as ref

    rot, trans, secs = [], [], []
    for n, t in enumerate(truth):
        if len(t):
            o = ref.open3d_register_detail(q_scans[n], db_scans[t[0]], refine_icp=True)
            gt = terrain.relative_transform(meta_db[t[0]], meta_q[n])
            rot.append(ref.rotation_error_deg(o["T_icp"], gt))
            trans.append(ref.translation_error_m(o["T_icp"], gt))
            secs.append(o["ransac_s"])
    return dict(n=len(rot), rot_median=pct(rot, 50), rot_p95=pct(rot, 95), trans_median=pct(trans, 50),
                trans_p95=pct(trans, 95), within_5deg_2m=int(sum(r < 5 and t < 2 for r, t in zip(rot, trans))),
                ransac_ms=1e3 * pct(secs, 50))


def summarise(raw: dict, meta_db, meta_q, truth, ref_idx) -> dict:
    none = [[h["db"] for h in r] for r in raw["none"]]
    ver = [[h["db"] for h in r] for r in raw["ransac"]]
    count = [[h["db"] for h in r] for r in raw["count"]]
    s = {}
    for name, ranked in (("scan_context", none), ("verified", ver), ("count", count),
                         ("numpy", [list(r) for r in ref_idx])):
        (r1, n), (r5, _) = recall(ranked, truth, 1), recall(ranked, truth, 5)
        s[name] = dict(R1=r1 / max(n, 1), R5=r5 / max(n, 1), hits1=r1, hits5=r5, positives=n)
    # Queries where verification put the right place lower than Scan Context had it.
    s["demoted"] = [n for n in range(len(truth)) if len(truth[n]) and none[n][:1] and none[n][0] in truth[n]
                    and not (ver[n][:1] and ver[n][0] in truth[n])]
    s["promoted"] = [n for n in range(len(truth)) if len(truth[n]) and ver[n][:1] and ver[n][0] in truth[n]
                     and not (none[n][:1] and none[n][0] in truth[n])]
    s["same_place"] = decision(raw["ransac"], truth, meta_db, meta_q)
    s["claims"] = [(r[0]["score"], claim_right(r[0], meta_db[r[0]["db"]], meta_q[n]), len(truth[n]) > 0)
                   for n, r in enumerate(raw["ransac"]) if r]
    s["transform"] = transform_errors(raw["ransac"], meta_db, meta_q, truth)
    s["rerank_ms_median"] = pct(raw["rerank_ms"], 50)
    s["none_ms_median"] = pct(raw["none_ms"], 50)
    s["ten_ms_median"] = pct(raw["ten_ms"], 50)
    return s


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenes", type=Path, default=Path("/tmp/scenes"), help="a folder written by scenes.py")
    ap.add_argument("--scene", action="append", help="default: every scene folder present")
    ap.add_argument("--bin", type=Path, default=REPO / "target/release/placedb")
    ap.add_argument("--bin-old", type=Path, help="a second binary to run on the same scenes (A/B)")
    ap.add_argument("--radius", type=float, default=5.0)
    ap.add_argument("--max-range", type=float, default=0.0, help="the encoder's max_range_m (0: its default)")
    ap.add_argument("--sensor-height", type=float, default=0.0, help="the encoder's sensor_height_m (0: its default)")
    ap.add_argument("--ratio", type=float, default=0.0, help="Lowe's ratio for the FPFH matches (0: the map's, off)")
    ap.add_argument("--open3d", action="store_true", help="also Open3D FPFH + RANSAC + ICP on the true pairs")
    ap.add_argument("--out", type=Path, default=REPO / "target/lidar-rank.json")
    ap.add_argument("--from", dest="saved", type=Path, help="summarise a saved --out again; runs no server")
    ap.add_argument("--plot", type=Path, help="write the same-place precision-recall curves (PNG)")
    ap.add_argument("--latency", action="store_true",
                    help="only the latency A/B of --bin-old against --bin (interleaved, 10 candidates)")
    args = ap.parse_args()
    names = args.scene or [s for s in scenes.SCENES if (args.scenes / s / "meta.json").exists()]
    saved = json.loads(args.saved.read_text()) if args.saved else None
    if saved:
        names = [n for n in names if n in saved]
    result = {}
    if args.latency:
        for name in names:
            db_scans, meta_db, q_scans, _ = scenes.load(args.scenes / name)
            ab = latency_ab(args.bin_old, args.bin, db_scans, meta_db, q_scans, args)
            print(f"{name:9} 10 candidates, verified, end to end: old {ab['old']['median']:.1f} ms "
                  f"(p90 {ab['old']['p90']:.1f}), new {ab['new']['median']:.1f} ms (p90 {ab['new']['p90']:.1f}), "
                  f"{ab['new']['n']} queries each")
        return
    for name in names:
        db_scans, meta_db, q_scans, meta_q = scenes.load(args.scenes / name)
        truth = terrain.truth(meta_db, meta_q, args.radius)
        # The reference with the encoder's own shape, so that both compute one descriptor.
        shape = dict(max_range_m=args.max_range or sc.MAX_RANGE_M, height_offset_m=args.sensor_height or sc.HEIGHT_OFFSET_M)
        descs_db = np.stack([sc.descriptor(p, **shape) for p in db_scans])
        descs_q = np.stack([sc.descriptor(p, **shape) for p in q_scans])
        ref_idx, _, _ = sc.search(descs_db, descs_q, candidates=K, top=5)
        entry = {}
        for label, binary in (("new", args.bin), ("old", args.bin_old)):
            if saved:
                if label in saved[name]:
                    raw = saved[name][label]["raw"]
                    entry[label] = dict(summary=summarise(raw, meta_db, meta_q, truth, ref_idx), raw=raw,
                                        seconds=saved[name][label]["seconds"])
                continue
            if binary is None:
                continue
            t = time.perf_counter()
            raw = run_server(binary, db_scans, meta_db, q_scans, args)
            entry[label] = dict(summary=summarise(raw, meta_db, meta_q, truth, ref_idx), raw=raw,
                                seconds=time.perf_counter() - t)
        if saved and "open3d" in saved[name]:
            entry["open3d"] = saved[name]["open3d"]
        elif args.open3d:
            entry["open3d"] = open3d_errors(db_scans, meta_db, q_scans, meta_q, truth)
        entry["truth"] = [t.tolist() for t in truth]
        result[name] = entry
        report(name, entry)
        # Written after every scene: a long run that stops keeps what it measured.
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, default=lambda x: np.asarray(x).tolist()))
    print(f"wrote {args.out}")
    thresholds(result)
    if args.plot:
        plot(result, args.plot)


def thresholds(result: dict) -> None:
    """What a same-place decision costs at each threshold, all scenes pooled: right and
    wrong claims (transform within 1 m / 5 deg or not) and the recall they give."""
    claims, pos = [], 0
    for e in result.values():
        if "new" not in e:
            continue
        sp = e["new"]["summary"]["same_place"]
        pos += sp["positives"]
        claims += e["new"]["summary"]["claims"]
    print("threshold | claims right / wrong | precision | recall")
    for th in (0.35, 0.4, 0.45, 0.5, 0.55, 0.6, 0.65, 0.7):
        right = sum(1 for s, ok, has in claims if s > th and ok and has)
        ok_all = sum(1 for s, ok, _ in claims if s > th and ok)
        wrong = sum(1 for s, ok, _ in claims if s > th and not ok)
        print(f"{th:.2f} | {ok_all} / {wrong} | {ok_all / max(ok_all + wrong, 1):.3f} | {right / max(pos, 1):.3f}")


def plot(result: dict, path: Path) -> None:
    """Same-place precision against recall over the top-1 geometric score, one curve a
    scene, the built-in threshold marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.8), dpi=120)
    for name, e in result.items():
        curve = e["new"]["summary"]["same_place"]["curve"]
        if not curve:
            continue
        s, p, r = map(np.asarray, zip(*curve))
        line, = ax.plot(r, p, label=name, lw=1.6)
        k = int(np.argmin(np.abs(s - 0.5)))
        ax.plot(r[k], p[k], "o", color=line.get_color(), ms=5)
    ax.set(xlabel="recall (right claims / queries with a place within 5 m)", ylabel="precision (transform within 1 m, 5°)",
           title="LiDAR same_place over the geometric score (dot: threshold 0.5)", xlim=(0, 1.02), ylim=(0.9, 1.005))
    ax.grid(alpha=0.3)
    ax.legend(loc="lower left")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    print(f"wrote {path}")


def report(name: str, e: dict) -> None:
    for label in ("old", "new"):
        if label not in e:
            continue
        s = e[label]["summary"]
        sp, tf = s["same_place"], s["transform"]
        print(f"{name:9} {label}: R@1 SC {s['scan_context']['hits1']}/{s['scan_context']['positives']}"
              f"  verified {s['verified']['hits1']}  counting {s['count']['hits1']}  NumPy {s['numpy']['hits1']}"
              f" | R@5 {s['scan_context']['hits5']} / {s['verified']['hits5']} / {s['numpy']['hits5']}"
              f" | demoted {s['demoted']} promoted {s['promoted']}"
              f" | same_place P {sp['precision']:.3f} (in radius {sp['precision_radius']:.3f}) R {sp['recall']:.3f}"
              f" (tp {sp['tp']} fp {sp['fp']}; best F1 {sp['f1_max']:.3f} at {sp['f1_at']:.3f})"
              f" | T {tf['rot_median']:.2f}°/{tf['trans_median']:.3f} m"
              f" | rerank {s['rerank_ms_median']:.1f} ms, 10 candidates {s['ten_ms_median']:.1f} ms")
    if "open3d" in e:
        o = e["open3d"]
        print(f"{name:9} open3d: {o['within_5deg_2m']}/{o['n']} within 5°/2 m, {o['rot_median']:.2f}° / "
              f"{o['trans_median']:.3f} m median, RANSAC {o['ransac_ms']:.0f} ms a pair")


if __name__ == "__main__":
    main()
