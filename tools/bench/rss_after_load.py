#!/usr/bin/env python3
"""A server's resident memory after it has taken an HNSW map, per binary, one after another.

For each binary: start it on port 0 with a fresh data directory, load --n clustered
256-d places (the data and the load of ann_vs_faiss.py: m 32, ef_construction 100,
batches of 1 000 through gRPC), wait until the graph is fully linked, read VmRSS, wait
--settle seconds (past the server's once-a-minute housekeeping, which gives freed heap
back to the kernel) and read it again.

  target/bench-venv/bin/python tools/bench/rss_after_load.py --n 1000000 \\
      target/bench-bin/placedb-before target/release/placedb

Uses the venv of scripts/bench-faiss (target/bench-venv); never builds. Memory does not
depend on timing, so this may run beside other work.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
import types

import numpy as np

import ann_vs_faiss as av
import bench_common as fb


def rss_mib(pid: int) -> int:
    return av.rss_bytes(pid) >> 20


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=200_000)
    ap.add_argument("--settle", type=float, default=65.0, help="seconds to wait after the graph is linked")
    ap.add_argument("bins", nargs="+", help="server binaries")
    a = ap.parse_args()
    x, q = fb.make_clustered(a.n, 10, 256, 2000, 0.75, 13)
    pos = np.random.default_rng(14).uniform(0, 10_000, (a.n, 2))
    raw = x.nbytes >> 20
    args = types.SimpleNamespace(m=32, efc=100, ef=[64], batch=1000)
    workdir = tempfile.mkdtemp(prefix="placedb-rss-", dir=os.environ.get("TMPDIR", "/var/tmp"))
    for i, binary in enumerate(a.bins):
        srv = fb.Server(f"rss{i}", binary, workdir, {})
        try:
            took = av.load(srv, "m", x, pos, True, args, lambda s: None)
            av.wait_linked(srv, "m", q[0], lambda s: None)
            linked = rss_mib(srv.proc.pid)
            time.sleep(a.settle)
            settled = rss_mib(srv.proc.pid)
        finally:
            srv.stop()
        print(f"{binary}: {a.n} places loaded in {took:.0f} s; RSS {linked} MiB when linked, "
              f"{settled} MiB {a.settle:.0f} s later ({settled / raw:.2f} x the {raw} MiB of raw vectors)", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
