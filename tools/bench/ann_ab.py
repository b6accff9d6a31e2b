#!/usr/bin/env python3
"""A/B of placedb HNSW builds, with FAISS HNSW32 beside them, on the same clustered vectors.

Every binary gets its own server and the same --n vectors (an m = --m HNSW channel); then
query rounds interleave the servers and FAISS, so a drift of the shared machine hits all
of them alike. Prints per binary the build time (first AddPlaces to "+ 0 unlinked") and
RSS, then per ef_search and system recall@25 against the exact
top-25 and the server p50 (`timing.total_ms`; FAISS: wall time of index.search, 1 thread,
nq = 1) of every round and their median.

  target/bench-venv/bin/python tools/bench/ann_ab.py --n 200000 --faiss \\
      target/bench-bin/placedb-before target/release/placedb
  # BIN@VAR=VALUE runs that binary with one environment variable set

Uses the venv of scripts/bench-faiss (target/bench-venv); never builds.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
import types

import numpy as np

import ann_vs_faiss as av
import bench_common as fb
from bench_common import faiss
from placedb import pb


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=200_000)
    ap.add_argument("--m", type=int, default=32)
    ap.add_argument("--efc", type=int, default=100)
    ap.add_argument("--ef", default="32,64,128", help="comma list of ef_search values")
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--queries", type=int, default=300)
    ap.add_argument("--faiss", action="store_true", help="build and time FAISS HNSW32 too")
    ap.add_argument("bins", nargs="+", help="server binaries, each BIN or BIN@VAR=VALUE")
    a = ap.parse_args()
    efs = [int(e) for e in a.ef.split(",")]
    os.chdir(fb.ROOT)
    print(fb.machine_notes(), flush=True)
    args = types.SimpleNamespace(m=a.m, efc=a.efc, ef=[efs[0]], batch=1000)
    x, qa = fb.make_clustered(a.n, a.queries, 256, 2000, 0.75, 13)
    pos = np.random.default_rng(14).uniform(0, 10_000, (a.n, 2))
    flat = faiss.IndexFlatIP(256)
    flat.add(x)
    _, truth = flat.search(qa, 25)
    del flat
    workdir = tempfile.mkdtemp(prefix="placedb-ann-ab-", dir=os.environ.get("TMPDIR", "/var/tmp"))
    servers = []
    try:
        for spec in a.bins:
            binary, env = spec, {}
            if "@" in spec:
                binary, kv = spec.split("@", 1)
                k, v = kv.split("=", 1)
                env[k] = v
            srv = fb.Server(f"ab{len(servers)}", os.path.abspath(binary), workdir, env)
            servers.append((spec, srv))
            t_load = av.load(srv, "big", x, pos, True, args, lambda *_: None)
            t_link = av.wait_linked(srv, "big", qa[0], lambda *_: None)
            print(f"{spec}: loaded {t_load:.0f} s, linked {t_link:.0f} s later (build {t_load + t_link:.0f} s), "
                  f"RSS {av.rss_bytes(srv.proc.pid) / 2**20:.0f} MiB", flush=True)
        hn = None
        if a.faiss:
            faiss.omp_set_num_threads(2)
            hn = faiss.IndexHNSWFlat(256, 32, faiss.METRIC_INNER_PRODUCT)
            hn.hnsw.efConstruction = a.efc
            t0 = time.monotonic()
            hn.add(x)
            print(f"FAISS HNSW32: built in {time.monotonic() - t0:.0f} s (2 threads)", flush=True)
            faiss.omp_set_num_threads(1)
        res: dict = {}
        for _ in range(a.rounds):
            for ef in efs:
                reqs = [pb.QueryRequest(map="big", k=25, global_descriptor=v, ef_search=ef) for v in qa]
                for spec, srv in servers:
                    r = av.timed(srv, reqs)
                    res.setdefault((spec, ef), []).append((av.recall(r["ids"], truth, 25), fb.pct(r["total"], 50)))
                if hn is not None:
                    hn.hnsw.efSearch = ef
                    lat, got = [], []
                    for i in range(len(qa)):
                        t1 = time.perf_counter()
                        _, ids = hn.search(qa[i:i + 1], 25)
                        lat.append((time.perf_counter() - t1) * 1e3)
                        got.append(ids[0].tolist())
                    res.setdefault(("FAISS HNSW32", ef), []).append((av.recall(got, truth, 25), fb.pct(lat, 50)))
        print(f"\n{a.n} x 256 clustered, k = 25, {a.queries} queries, {a.rounds} rounds (p50 ms per round; median)")
        for ef in efs:
            for (name, e), v in res.items():
                if e == ef:
                    p = [x_[1] for x_ in v]
                    print(f"  ef {ef:4d}  {name:60s} recall {v[0][0]:.4f}  p50 " + " ".join(f"{x_:.3f}" for x_ in p)
                          + f"  median {np.median(p):.3f}", flush=True)
    finally:
        for _, srv in servers:
            srv.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
