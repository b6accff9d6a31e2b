"""How long a node takes from exec to listening on a big map: the same places (default
100 000 × 256-d globals, posed) in PostgreSQL and in the embedded redb store, restarted
one after the other in the same run, so the two figures share the machine's state.

    python tools/nodes/startup.py [--bin target/release/placedb] [--old-bin OTHER]
        [--places 100000] [--pg postgres://root@127.0.0.1:5432/test] [--runs 3]

The map is filled through the server (batches of 1 000; not timed). Each start is timed
from the process's launch to its "grpc listening" line, which it prints only after every
map is loaded (and, on PostgreSQL, after the node has caught up once); the median of
`--runs` starts is reported. With `--old-bin` that binary fills and starts the same data
of its own (a database schema is never downgraded), interleaved with the new one, as an
A/B on one machine. Needs the Python client and numpy.
"""
import argparse, os, statistics, subprocess, sys, tempfile, threading, time, uuid

import numpy as np
import placedb


def start(binary, store_args, data_dir, log):
    t0 = time.perf_counter()
    p = subprocess.Popen(
        [binary, "serve", *store_args, "--data-dir", data_dir, "--grpc-addr", "127.0.0.1:0", "--http-addr", "127.0.0.1:0"],
        stdout=subprocess.PIPE, stderr=open(log, "a"), text=True)
    for line in p.stdout:
        if line.startswith("grpc listening on "):
            elapsed = time.perf_counter() - t0
            threading.Thread(target=lambda: [None for _ in p.stdout], daemon=True).start()
            return p, line.split()[-1], elapsed
    raise SystemExit(f"{binary} exited before listening; see {log}")


def stop(p):
    p.terminate()
    p.wait()


def psql(url, stmt):
    subprocess.run(["psql", url, "-qc", stmt], check=True)


def fill(addr, n, dim, rng):
    c = placedb.Client(addr)
    c.create_map("m", channels={"g": (dim, "cosine")})
    for first in range(0, n, 1000):
        v = rng.standard_normal((min(1000, n - first), dim)).astype(np.float32)
        xy = rng.uniform(-500, 500, (len(v), 2))
        c.add_places("m", [placedb.Place(robot=f"r{(first + i) % 8}", globals={"g": row},
                                         pose=placedb.Pose(x=float(x), y=float(y)), stamp_ns=first + i + 1)
                           for i, (row, (x, y)) in enumerate(zip(v, xy))])
    return c.get_map("m").place_count


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--bin", default="target/release/placedb")
    ap.add_argument("--old-bin")
    ap.add_argument("--places", type=int, default=100_000)
    ap.add_argument("--dim", type=int, default=256)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--pg", default=os.environ.get("PLACEDB_TEST_POSTGRES", "postgres://root@127.0.0.1:5432/test"))
    a = ap.parse_args()
    tmp = tempfile.mkdtemp()
    log = os.path.join(tmp, "node.log")
    bins = [("new", a.bin)] + ([("old", a.old_bin)] if a.old_bin else [])
    dbs = []
    stores = {}  # (binary label, store) -> (args, data dir); each binary fills its own (schemas differ)
    try:
        for b, binary in bins:
            db = "placedb_start_" + uuid.uuid4().hex[:12]
            psql(a.pg, f"CREATE DATABASE {db}")
            dbs.append(db)
            url = a.pg.rsplit("/", 1)[0] + "/" + db
            for s, args in [("postgres", ["--store", url]), ("redb", [])]:
                data = tempfile.mkdtemp(dir=tmp)
                p, addr, _ = start(binary, args, data, log)
                n = fill(addr, a.places, a.dim, np.random.default_rng(1))
                stop(p)
                stores[(b, s)] = (args, data)
                print(f"{b} binary, {s}: filled with {n} places of {a.dim}-d globals", flush=True)
        times = {k: [] for k in stores}
        for _ in range(a.runs):
            for (b, s), (args, data) in stores.items():
                p, _, t = start(dict(bins)[b], args, data, log)
                stop(p)
                times[(b, s)].append(t)
        for (b, s), ts in times.items():
            print(f"{b} binary, {s}: exec to listening median {statistics.median(ts):.2f} s "
                  f"(runs: {', '.join(f'{t:.2f}' for t in ts)})")
    finally:
        for db in dbs:
            psql(a.pg, f"DROP DATABASE IF EXISTS {db} WITH (FORCE)")


if __name__ == "__main__":
    main()
