"""PostgreSQL restarted under load: two placedb nodes on one database, a writer on node A
and a reader on node B, then `pg_ctlcluster 15 main restart` in the middle. Reports the
errors each side saw while the database was away, how long until writes succeeded
again, and checks that every acknowledged place is on both nodes afterwards.

    target/py-venv/bin/python tools/nodes/pg_restart.py [--bin target/release/placedb]

Needs the machine's PostgreSQL 15 (Debian's pg_ctlcluster) and the right to restart it.
"""
import argparse, os, random, subprocess, sys, time, threading

sys.path.insert(0, os.path.dirname(__file__))
from freshness import start, psql, place  # noqa: E402

import grpc
import placedb


def health(channel):
    """grpc.health.v1 Check of placedb.v1.PlaceDb by hand (1 SERVING, 2 NOT_SERVING, 0 no answer)."""
    name = b"placedb.v1.PlaceDb"
    check = channel.unary_unary(
        "/grpc.health.v1.Health/Check",
        request_serializer=lambda _: b"\x0a" + bytes([len(name)]) + name,
        response_deserializer=lambda b: b[1] if len(b) >= 2 else 0,
    )
    try:
        return check(None, timeout=1)
    except grpc.RpcError:
        return 0


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--bin", default="target/release/placedb")
    ap.add_argument("--pg", default="postgres://root@127.0.0.1:5432/test")
    ap.add_argument("--seconds", type=float, default=20)
    a = ap.parse_args()
    db = "placedb_restart_%d" % os.getpid()
    psql(a.pg, f"CREATE DATABASE {db}")
    url = a.pg.rsplit("/", 1)[0] + "/" + db
    import tempfile
    tmp = tempfile.mkdtemp()
    (pa, addr_a), (pb, addr_b) = start(a.bin, url, tmp), start(a.bin, url, tmp)
    try:
        ca, cb = placedb.Client(addr_a), placedb.Client(addr_b)
        ca.create_map("m", channels={"g": (16, "l2")})
        rng = random.Random(2)
        acked, errors, read_errors = [], [], [0]
        stop = threading.Event()

        def write():
            while not stop.is_set():
                p = place(rng, 16)
                try:
                    acked.extend(ca.add_places("m", [p]))
                except placedb.Error as e:
                    errors.append((time.monotonic(), e.code))
                    time.sleep(0.05)

        def read():
            while not stop.is_set():
                try:
                    cb.get_map("m")
                except placedb.Error:
                    read_errors[0] += 1
                    time.sleep(0.05)

        states = []

        def watch_health():
            ch = grpc.insecure_channel(addr_b)
            while not stop.is_set():
                h = health(ch)
                if not states or states[-1][1] != h:
                    states.append((time.monotonic(), h))
                time.sleep(0.05)

        ts = [threading.Thread(target=write), threading.Thread(target=read), threading.Thread(target=watch_health)]
        [t.start() for t in ts]
        time.sleep(a.seconds / 3)
        before = len(acked)
        t0 = time.monotonic()
        subprocess.run(["pg_ctlcluster", "15", "main", "restart"], check=True)
        restarted = time.monotonic() - t0
        time.sleep(a.seconds * 2 / 3)
        stop.set()
        [t.join() for t in ts]
        failed = [t for t, _ in errors if t >= t0]
        back = (max(failed) - t0) if failed else 0.0
        codes = sorted({c for _, c in errors})
        print(f"restart took {restarted:.1f} s; {before} places acked before, {len(acked)} in all; "
              f"{len(errors)} write errors {codes}, last one {back:.1f} s after the restart began; "
              f"{read_errors[0]} read errors on B")
        names = {0: "no answer", 1: "SERVING", 2: "NOT_SERVING"}
        print("node B health: " + ", ".join(f"{names.get(h, h)} at {t - t0:+.1f} s" for t, h in states))
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and cb.get_map("m").place_count < len(acked):
            time.sleep(0.05)
        for c, name in [(ca, "A"), (cb, "B")]:
            n = c.get_map("m").place_count
            missing = [i for i in acked if not _has(c, i)]
            print(f"node {name}: {n} places, {len(missing)} acknowledged ones missing")
            assert not missing, missing[:5]
    finally:
        for p in (pa, pb):
            p.terminate()
            p.wait()
        psql(a.pg, f"DROP DATABASE IF EXISTS {db} WITH (FORCE)")


def _has(c, i):
    try:
        c.get_place("m", i)
        return True
    except placedb.Error:
        return False


if __name__ == "__main__":
    main()
