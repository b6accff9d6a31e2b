"""Two placedb nodes on one PostgreSQL: how long a write acknowledged on node A takes to
be applied on node B (freshness), and durable ingest through one node and through two.

    target/py-venv/bin/python tools/nodes/freshness.py [--bin target/release/placedb]
        [--pg postgres://root@127.0.0.1:5432/test] [--writes 300]

Each run makes a database of its own (dropped at the end) and starts the nodes on
127.0.0.1 port 0. Freshness is measured from the client: the time from A's AddPlaces
answer until B's GetMap shows that seq (B polled in a loop), so it includes one gRPC
round trip to B.
"""
import argparse, os, random, statistics, subprocess, sys, tempfile, threading, time, uuid

import placedb


def start(binary, url, tmp):
    p = subprocess.Popen(
        [binary, "serve", "--store", url, "--data-dir", tempfile.mkdtemp(dir=tmp),
         "--grpc-addr", "127.0.0.1:0", "--http-addr", "127.0.0.1:0"],
        stdout=subprocess.PIPE, stderr=open(os.path.join(tmp, "node.log"), "a"), text=True)
    for line in p.stdout:
        if line.startswith("grpc listening on "):
            threading.Thread(target=lambda: [None for _ in p.stdout], daemon=True).start()
            return p, line.split()[-1]
    raise SystemExit("the node exited before listening")


def psql(url, stmt):
    subprocess.run(["psql", url, "-qc", stmt], check=True)


def place(rng, dim=256):
    return placedb.Place(robot="r", globals={"g": [rng.uniform(-1, 1) for _ in range(dim)]})


def pct(v, q):
    v = sorted(v)
    return v[min(len(v) - 1, int(q * len(v)))]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--bin", default="target/release/placedb")
    ap.add_argument("--pg", default=os.environ.get("PLACEDB_TEST_POSTGRES", "postgres://root@127.0.0.1:5432/test"))
    ap.add_argument("--writes", type=int, default=300)
    ap.add_argument("--batches", type=int, default=40)
    ap.add_argument("--restart-places", type=int, default=0,
                    help="then fill the map to this many places and time a third node's start (load + catch-up)")
    a = ap.parse_args()
    db = "placedb_fresh_" + uuid.uuid4().hex[:12]
    psql(a.pg, f"CREATE DATABASE {db}")
    url = a.pg.rsplit("/", 1)[0] + "/" + db
    tmp = tempfile.mkdtemp()
    nodes = []
    try:
        (pa, addr_a), (pb, addr_b) = start(a.bin, url, tmp), start(a.bin, url, tmp)
        nodes = [pa, pb]
        ca, cb = placedb.Client(addr_a), placedb.Client(addr_b)
        ca.create_map("m", channels={"g": (256, "cosine")})
        rng = random.Random(1)
        while True:
            try:
                cb.get_map("m")
                break
            except placedb.Error:
                time.sleep(0.01)
        lags = []
        for _ in range(a.writes):
            ca.add_places("m", [place(rng)])
            t0 = time.perf_counter()
            seq = ca.get_map("m").last_seq  # the writer's own seq (one extra round trip, counted)
            while cb.get_map("m").last_seq < seq:
                pass
            lags.append((time.perf_counter() - t0) * 1e3)
        print(f"freshness A->B over {a.writes} single-place writes: p50 {statistics.median(lags):.2f} ms, "
              f"p99 {pct(lags, 0.99):.2f} ms, max {max(lags):.2f} ms (load {os.getloadavg()[0]:.2f})")

        batch = [place(rng) for _ in range(64)]
        def ingest(clients):
            done = [0]
            def run(c):
                for _ in range(a.batches // len(clients)):
                    c.add_places("m", batch)
                    done[0] += len(batch)
            t0 = time.perf_counter()
            ts = [threading.Thread(target=run, args=(c,)) for c in clients]
            [t.start() for t in ts]
            [t.join() for t in ts]
            return done[0] / (time.perf_counter() - t0)
        one = ingest([ca, placedb.Client(addr_a)])
        two = ingest([ca, cb])
        print(f"durable ingest, batches of 64 x 256-d, 2 writers: through one node {one:.0f} places/s, "
              f"split over two nodes {two:.0f} places/s")

        def queries(clients, seconds=10.0):
            n = [0]
            end = time.perf_counter() + seconds
            def run(c):
                r = random.Random(id(c))
                while time.perf_counter() < end:
                    c.query("m", v=[r.uniform(-1, 1) for _ in range(256)], k=10)
                    n[0] += 1
            ts = [threading.Thread(target=run, args=(c,)) for c in clients]
            [t.start() for t in ts]
            [t.join() for t in ts]
            return n[0] / seconds
        size = ca.get_map("m").place_count
        q1 = queries([ca, placedb.Client(addr_a), placedb.Client(addr_a), placedb.Client(addr_a)])
        q2 = queries([ca, placedb.Client(addr_a), cb, placedb.Client(addr_b)])
        print(f"global queries (k=10, {size} places), 4 clients: one node {q1:.0f}/s, two nodes {q2:.0f}/s")

        if a.restart_places:
            while ca.get_map("m").place_count < a.restart_places:
                ca.add_places("m", [place(rng) for _ in range(500)])
            n = ca.get_map("m").place_count
            t0 = time.perf_counter()
            pc, addr_c = start(a.bin, url, tmp)
            nodes.append(pc)
            print(f"a new node on the {n}-place map: listening (loaded and caught up) after {time.perf_counter() - t0:.2f} s")
    finally:
        for p in nodes:
            p.terminate()
            p.wait()
        psql(a.pg, f"DROP DATABASE IF EXISTS {db} WITH (FORCE)")


if __name__ == "__main__":
    main()
