"""A node coming back to a big backlog: node B is stopped (SIGSTOP) while node A commits
`--events` places (batches of 1 000, 256-d globals), then B is resumed and a client
writes single places through B at once, one after another, until B has applied A's
last seq. Reports how long B took to apply the backlog and the latency of B's local
writes meanwhile (p50 / p99 / max), beside A's own single-place write latency measured
just before (the yardstick: the same write with nothing to catch up).

    python tools/nodes/backlog.py [--bin target/release/placedb] [--old-bin OTHER]
        [--events 100000] [--pg postgres://root@127.0.0.1:5432/test]

With `--old-bin` the whole run is repeated with that binary, as an A/B on one machine.
Needs the Python client and numpy.
"""
import argparse, os, signal, statistics, subprocess, sys, tempfile, threading, time, uuid

import numpy as np
import placedb

sys.path.insert(0, os.path.dirname(__file__))
from startup import psql, start, stop  # noqa: E402


def pct(v, q):
    v = sorted(v)
    return v[min(len(v) - 1, int(q * len(v)))]


def one(binary, pg, events, dim):
    tmp = tempfile.mkdtemp()
    log = os.path.join(tmp, "node.log")
    db = "placedb_backlog_" + uuid.uuid4().hex[:12]
    psql(pg, f"CREATE DATABASE {db}")
    url = pg.rsplit("/", 1)[0] + "/" + db
    procs = []
    try:
        pa, addr_a, _ = start(binary, ["--store", url], tempfile.mkdtemp(dir=tmp), log)
        pb, addr_b, _ = start(binary, ["--store", url], tempfile.mkdtemp(dir=tmp), log)
        procs = [pa, pb]
        ca, cb = placedb.Client(addr_a), placedb.Client(addr_b)
        ca.create_map("m", channels={"g": (dim, "cosine")})
        while True:
            try:
                cb.get_map("m")
                break
            except placedb.Error:
                time.sleep(0.01)
        rng = np.random.default_rng(7)
        single = lambda robot: [placedb.Place(robot=robot, globals={"g": rng.standard_normal(dim).astype(np.float32)})]
        base = []
        for _ in range(200):
            t0 = time.perf_counter()
            ca.add_places("m", single("a"))
            base.append((time.perf_counter() - t0) * 1e3)
        pb.send_signal(signal.SIGSTOP)
        for first in range(0, events, 1000):
            v = rng.standard_normal((min(1000, events - first), dim)).astype(np.float32)
            ca.add_places("m", [placedb.Place(robot="a", globals={"g": row}) for row in v])
        head = ca.get_map("m").last_seq
        pb.send_signal(signal.SIGCONT)
        t0 = time.perf_counter()
        lat = []
        while True:
            w0 = time.perf_counter()
            cb.add_places("m", single("b"))
            lat.append((time.perf_counter() - w0) * 1e3)
            if cb.get_map("m").last_seq >= head:
                break
        caught = time.perf_counter() - t0
        print(f"{binary}: B applied a {events}-event backlog in {caught:.2f} s; its {len(lat)} local writes meanwhile "
              f"p50 {statistics.median(lat):.1f} ms, p99 {pct(lat, 0.99):.1f} ms, max {max(lat):.1f} ms "
              f"(A's single-place writes with no backlog: p50 {statistics.median(base):.1f} ms, p99 {pct(base, 0.99):.1f} ms)",
              flush=True)
    finally:
        for p in procs:
            p.send_signal(signal.SIGCONT)
            stop(p)
        psql(pg, f"DROP DATABASE IF EXISTS {db} WITH (FORCE)")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--bin", default="target/release/placedb")
    ap.add_argument("--old-bin")
    ap.add_argument("--events", type=int, default=100_000)
    ap.add_argument("--dim", type=int, default=256)
    ap.add_argument("--pg", default=os.environ.get("PLACEDB_TEST_POSTGRES", "postgres://root@127.0.0.1:5432/test"))
    a = ap.parse_args()
    for b in [a.bin] + ([a.old_bin] if a.old_bin else []):
        one(b, a.pg, a.events, a.dim)


if __name__ == "__main__":
    main()
