#!/usr/bin/env python3
"""ANN global top-k: a placedb HNSW channel against FAISS IndexHNSWFlat, same vectors, one run.

Issue #13's yardsticks, on clustered 256-d descriptors (fb.make_clustered):
  * ANN at --n (default 1M): recall@25 against the exact top-25 (FAISS IndexFlatIP) and
    server p50 / p99 per ef_search, beside FAISS HNSW32 (M = 32, 2 threads to build, 1
    thread and nq = 1 to search) per efSearch; build time and memory beside FAISS's and
    beside the raw vectors (n x dim x 4 bytes);
  * a 1 % robot filter on the same map: the planner's answer equals exact: true;
  * `near` with a 20 m radius on a 10 km x 10 km map: server p50;
  * --clients concurrent query clients (threads, one gRPC channel each) on a --tp-n map:
    queries/s and p99 with both cores busy.

placedb's build time is from the first AddPlaces to the plan saying "+ 0 unlinked" (the
graph links in the background while places arrive). Its memory is the server's RSS after
the build, less its RSS with an empty map. FAISS's memory is the RSS growth of this
process while it builds (vectors + links). Run through scripts/bench-ann.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import threading
import time
from typing import Dict, List

import numpy as np

import bench_common as fb  # noqa: E402  (same folder: data, servers, machine notes)
from bench_common import faiss
from placedb import pb

ROBOT_SHARE = 0.01


def rss_bytes(pid: int) -> int:
    with open(f"/proc/{pid}/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    return 0


def recall(got: List[List[int]], truth: np.ndarray, k: int) -> float:
    return float(np.mean([len(set(g[:k]) & set(t[:k].tolist())) / k for g, t in zip(got, truth)]))


def load(srv: fb.Server, name: str, x: np.ndarray, pos: np.ndarray, hnsw: bool, args, log) -> float:
    ch = pb.DescriptorChannel(name="g", dim=x.shape[1], metric=pb.METRIC_COSINE)
    if hnsw:
        ch.index.CopyFrom(pb.Index(kind=pb.INDEX_HNSW, m=args.m, ef_construction=args.efc, ef_search=args.ef[0]))
    srv.client.stub.CreateMap(pb.CreateMapRequest(name=name, schema=pb.MapSchema(channels=[ch])), timeout=60)
    t0 = time.monotonic()
    every = max(len(x) // 10, args.batch)
    for s in range(0, len(x), args.batch):
        req = pb.AddPlacesRequest(map=name)
        for i in range(s, min(s + args.batch, len(x))):
            p = req.places.add(id=i + 1, robot_id="scout" if i % int(1 / ROBOT_SHARE) == 0 else f"r{i % 7}",
                               session_id="s", stamp_ns=i + 1)
            p.pose.x, p.pose.y, p.pose.qw = float(pos[i, 0]), float(pos[i, 1]), 1.0
            p.global_descriptors["g"].values.extend(x[i].tolist())
        srv.client.stub.AddPlaces(req, timeout=600)
        if (s + args.batch) % every < args.batch:
            log(f"    {name}: {s + args.batch} places in {time.monotonic() - t0:.0f} s")
    return time.monotonic() - t0


def wait_linked(srv: fb.Server, name: str, q: np.ndarray, log) -> float:
    t0 = time.monotonic()
    last = ""
    while True:
        plan = srv.client.stub.Query(pb.QueryRequest(map=name, k=1, global_descriptor=q), timeout=600).plan
        if plan.startswith("ann:") and "+ 0 unlinked" in plan:
            return time.monotonic() - t0
        if time.monotonic() - t0 > 30 and plan != last and int(time.monotonic() - t0) % 60 < 2:
            log(f"    waiting for the graph: {plan}")
            last = plan
        time.sleep(0.5)


def timed(srv: fb.Server, reqs) -> Dict[str, list]:
    out = {"total": [], "wall": [], "ids": [], "plans": {}}
    for r in reqs:
        t0 = time.perf_counter()
        resp = srv.client.stub.Query(r, timeout=120)
        out["wall"].append((time.perf_counter() - t0) * 1e3)
        out["total"].append(resp.timing.total_ms)
        out["ids"].append([h.place_id - 1 for h in resp.hits])
        kind = resp.plan.split(":")[0]
        out["plans"][kind] = out["plans"].get(kind, 0) + 1
    return out


def throughput(srv: fb.Server, reqs, clients: int, secs: float) -> dict:
    stop = time.monotonic() + secs
    lat: List[float] = []
    lock = threading.Lock()

    def worker(j: int):
        c = fb.placedb.Client(srv.addr, timeout=120)
        mine, i = [], j
        while time.monotonic() < stop:
            t0 = time.perf_counter()
            c.stub.Query(reqs[i % len(reqs)], timeout=120)
            mine.append((time.perf_counter() - t0) * 1e3)
            i += clients
        c.close()
        with lock:
            lat.extend(mine)

    with fb.CpuWatch([srv.proc.pid]) as cw_srv:
        with fb.CpuWatch([os.getpid()]) as cw_me:
            ts = [threading.Thread(target=worker, args=(j,)) for j in range(clients)]
            t0 = time.monotonic()
            [t.start() for t in ts]
            [t.join() for t in ts]
            dt = time.monotonic() - t0
    return {"qps": len(lat) / dt, "p50": fb.pct(lat, 50), "p99": fb.pct(lat, 99),
            "server_cores": cw_srv.ours_cores, "client_cores": cw_me.ours_cores}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=1_000_000)
    ap.add_argument("--tp-n", type=int, default=100_000, help="map size for the concurrency test")
    ap.add_argument("--dim", type=int, default=256)
    ap.add_argument("--queries", type=int, default=300)
    ap.add_argument("--k", type=int, default=25)
    ap.add_argument("--m", type=int, default=16, help="placedb HNSW m (layer 0 has 2m links)")
    ap.add_argument("--efc", type=int, default=100, help="ef_construction for placedb and FAISS")
    ap.add_argument("--faiss-m", type=int, default=32)
    ap.add_argument("--ef", default="32,64,128,256", help="comma list of ef_search values (both systems)")
    ap.add_argument("--clients", type=int, default=16)
    ap.add_argument("--tp-secs", type=float, default=20)
    ap.add_argument("--clusters", type=int, default=2000)
    ap.add_argument("--spread", type=float, default=0.75)
    ap.add_argument("--seed", type=int, default=13)
    ap.add_argument("--batch", type=int, default=1000)
    ap.add_argument("--bin", default="target/release/placedb")
    ap.add_argument("--markdown", help="write the log and tables here")
    args = ap.parse_args()
    args.ef = [int(v) for v in args.ef.split(",")]
    os.chdir(fb.ROOT)
    lines: List[str] = []

    def log(s=""):
        print(s, flush=True)
        lines.append(s)

    log(fb.machine_notes())
    log(f"args: {vars(args)}")
    n, dim, k = args.n, args.dim, args.k
    t0 = time.monotonic()
    x, qa = fb.make_clustered(n, args.queries, dim, args.clusters, args.spread, args.seed)
    rng = np.random.default_rng(args.seed + 1)
    pos = rng.uniform(0, 10_000, (n, 2))
    log(f"generated {n} x {dim} clustered ({args.clusters} centres, spread {args.spread}) in {time.monotonic() - t0:.0f} s")
    raw = n * dim * 4
    flat = faiss.IndexFlatIP(dim)
    flat.add(x)
    faiss.omp_set_num_threads(2)
    _, truth = flat.search(qa, k)
    del flat
    log("exact top-25 from FAISS IndexFlatIP")

    workdir = tempfile.mkdtemp(prefix="placedb-ann-", dir=os.environ.get("TMPDIR", "/var/tmp"))
    srv = fb.Server("hnsw", os.path.abspath(args.bin), workdir, {})
    rows = []
    try:
        rss0 = rss_bytes(srv.proc.pid)
        t_load = load(srv, "big", x, pos, True, args, log)
        t_link = wait_linked(srv, "big", qa[0], log)
        rss1 = rss_bytes(srv.proc.pid)
        pl_build = t_load + t_link
        log(f"placedb: loaded in {t_load:.0f} s, graph linked {t_link:.0f} s later: build {pl_build:.0f} s; "
            f"RSS +{(rss1 - rss0) / 2**20:.0f} MiB = {(rss1 - rss0) / raw:.2f} x the raw vectors ({raw / 2**20:.0f} MiB)")

        # FAISS HNSW, built while the server idles.
        faiss.omp_set_num_threads(2)
        me0 = rss_bytes(os.getpid())
        t0 = time.monotonic()
        hn = faiss.IndexHNSWFlat(dim, args.faiss_m, faiss.METRIC_INNER_PRODUCT)
        hn.hnsw.efConstruction = args.efc
        hn.add(x)
        f_build = time.monotonic() - t0
        f_mem = rss_bytes(os.getpid()) - me0
        log(f"FAISS HNSW{args.faiss_m}: built in {f_build:.0f} s (2 threads), RSS +{f_mem / 2**20:.0f} MiB = {f_mem / raw:.2f} x raw")

        faiss.omp_set_num_threads(1)
        for ef in args.ef:
            reqs = [pb.QueryRequest(map="big", k=k, global_descriptor=v, ef_search=ef) for v in qa]
            timed(srv, reqs[:30])
            r = timed(srv, reqs)
            rows.append(("placedb HNSW m=%d" % args.m, ef, recall(r["ids"], truth, k), fb.pct(r["total"], 50),
                         fb.pct(r["total"], 99), fb.pct(r["wall"], 50), r["plans"]))
            hn.hnsw.efSearch = ef
            lat, got = [], []
            for i in range(len(qa)):
                t1 = time.perf_counter()
                _, ids = hn.search(qa[i:i + 1], k)
                lat.append((time.perf_counter() - t1) * 1e3)
                got.append(ids[0].tolist())
            rows.append((f"FAISS HNSW{args.faiss_m}", ef, recall(got, truth, k), fb.pct(lat, 50), fb.pct(lat, 99),
                         fb.pct(lat, 50), {}))
            log(f"  ef {ef}: placedb recall {rows[-2][2]:.4f} p50 {rows[-2][3]:.3f} ms | "
                f"FAISS recall {rows[-1][2]:.4f} p50 {rows[-1][3]:.3f} ms")
        del hn

        # 1 % robot filter: the planner's answer against exact: true.
        filt = pb.Filter(robots=["scout"])
        fq = [pb.QueryRequest(map="big", k=k, global_descriptor=v, filter=filt) for v in qa[:100]]
        fe = [pb.QueryRequest(map="big", k=k, global_descriptor=v, filter=filt, exact=True) for v in qa[:100]]
        a, e = timed(srv, fq), timed(srv, fe)
        same = sum(x_ == y_ for x_, y_ in zip(a["ids"], e["ids"]))
        log(f"1 % robot filter: {same}/{len(fq)} answers equal exact; plans {a['plans']}; p50 {fb.pct(a['total'], 50):.2f} ms, "
            f"p99 {fb.pct(a['total'], 99):.2f} ms")
        filt_row = (f"{same}/{len(fq)}", a["plans"], fb.pct(a["total"], 50), fb.pct(a["total"], 99))

        # near 20 m on the 10 km x 10 km map.
        centres = pos[rng.integers(0, n, 100)]
        nq = [pb.QueryRequest(map="big", k=k, global_descriptor=v, filter=pb.Filter(
            near=pb.Near(center=pb.Pose(x=float(c[0]), y=float(c[1])), radius_m=20.0))) for v, c in zip(qa[:100], centres)]
        timed(srv, nq[:10])
        r = timed(srv, nq)
        near_row = (r["plans"], fb.pct(r["total"], 50), fb.pct(r["total"], 99))
        log(f"near 20 m: plans {r['plans']}; p50 {near_row[1]:.3f} ms, p99 {near_row[2]:.3f} ms")
        srv.client.stub.DeleteMap(pb.DeleteMapRequest(name="big"), timeout=120)

        # Concurrency on a --tp-n map, exact and HNSW channels.
        tp = []
        for hnsw in (False, True):
            name = f"tp-{'hnsw' if hnsw else 'exact'}"
            load(srv, name, x[: args.tp_n], pos, hnsw, args, log)
            if hnsw:
                wait_linked(srv, name, qa[0], log)
            reqs = [pb.QueryRequest(map=name, k=k, global_descriptor=v) for v in qa]
            for c in (1, args.clients):
                t = throughput(srv, reqs, c, args.tp_secs)
                tp.append((name, c, t))
                log(f"  {name} {c} clients: {t['qps']:.0f} q/s, p50 {t['p50']:.2f} ms, p99 {t['p99']:.2f} ms, "
                    f"server {t['server_cores']:.2f} cores, this client {t['client_cores']:.2f} cores")
            srv.client.stub.DeleteMap(pb.DeleteMapRequest(name=name), timeout=120)
    finally:
        srv.stop()
        shutil.rmtree(workdir, ignore_errors=True)

    log(f"\n## ANN {n} x {dim} clustered, k = {k}, {args.queries} queries (server p50 = timing.total_ms; FAISS = wall, 1 thread, nq = 1)")
    log("| system | ef_search | recall@25 | p50 ms | p99 ms | client wall p50 ms | plans |")
    log("|---|---|---|---|---|---|---|")
    for sys_, ef, rc, p50, p99, w50, plans in rows:
        log(f"| {sys_} | {ef} | {rc:.4f} | {p50:.3f} | {p99:.3f} | {w50:.3f} | {plans or '-'} |")
    log(f"\nbuild: placedb {pl_build:.0f} s (ingest + background linking, 2 cores) vs FAISS HNSW{args.faiss_m} {f_build:.0f} s (add, 2 threads); "
        f"memory: placedb server RSS +{(rss1 - rss0) / raw:.2f} x raw, FAISS +{f_mem / raw:.2f} x raw (raw = {raw / 2**20:.0f} MiB)")
    log(f"1 % robot filter: {filt_row[0]} equal exact: true; plans {filt_row[1]}; p50 {filt_row[2]:.2f} ms p99 {filt_row[3]:.2f} ms")
    log(f"near 20 m on 10 km x 10 km: plans {near_row[0]}; p50 {near_row[1]:.3f} ms p99 {near_row[2]:.3f} ms")
    log(f"\n## {args.tp_n} places, concurrent clients (threads of this script, one channel each, k = {k})")
    log("| map | clients | queries/s | p50 ms | p99 ms | server cores | client cores |")
    log("|---|---|---|---|---|---|---|")
    for name, c, t in tp:
        log(f"| {name} | {c} | {t['qps']:.0f} | {t['p50']:.2f} | {t['p99']:.2f} | {t['server_cores']:.2f} | {t['client_cores']:.2f} |")
    if args.markdown:
        with open(args.markdown, "w") as fh:
            fh.write("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
