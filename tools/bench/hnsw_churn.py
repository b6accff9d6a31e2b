#!/usr/bin/env python3
"""An HNSW map under churn, per binary (issue 22, item 7): resident memory and recall
while a fleet retires old places as it adds new ones.

For each binary: start it on port 0 with a fresh data directory, load --n clustered
places into an HNSW map (m 16, ef_construction 100), then --rounds times add --churn
new places and delete the --churn oldest. After the load and after each round: wait
until the graph has linked every row (the query plan says how many are unlinked), read
the server's RSS and its index bytes (rows + graph, `placedb_vector_bytes`) from
/metrics, and measure recall@10 of --queries queries (ef 64)
against the exact scan of the same server (`exact: true`). Rows of dead places are kept
by a graph until the index is rebuilt, so without reclaiming them RSS grows each round.

  target/py-venv/bin/python tools/bench/hnsw_churn.py /tmp/placedb-before target/release/placedb

Needs only the Python client's venv (scripts/test-python makes target/py-venv).
"""

from __future__ import annotations

import argparse
import re
import tempfile
import time
import urllib.request

import grpc
import numpy as np

from placedb._proto import placedb_pb2 as pb
from placedb._proto import placedb_pb2_grpc as pb_grpc
from serve import start


def rss_mib(http_addr: str) -> float:
    return gauge(http_addr, "placedb_process_resident_bytes") / 2**20


def clustered(rng: np.random.Generator, centres: np.ndarray, n: int) -> np.ndarray:
    x = centres[rng.integers(0, len(centres), n)] + rng.normal(0, 0.35, (n, centres.shape[1]))
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


def add(stub, x: np.ndarray, first_stamp: int) -> list[int]:
    ids: list[int] = []
    for s in range(0, len(x), 1000):
        places = [
            pb.Place(robot_id="r", stamp_ns=first_stamp + s + i, global_descriptors={"g": pb.Vector(values=v)})
            for i, v in enumerate(x[s : s + 1000].tolist())
        ]
        ids.extend(stub.AddPlaces(pb.AddPlacesRequest(map="m", places=places), timeout=600).ids)
    return ids


def gauge(http_addr: str, name: str) -> float:
    text = urllib.request.urlopen(f"http://{http_addr}/metrics", timeout=30).read().decode()
    m = re.search(rf"^{name} (\S+)$", text, re.M)
    return float(m.group(1)) if m else 0.0


def settle(stub, http_addr: str, q: np.ndarray, limit_s: float = 900) -> None:
    """Until no graph rebuild runs and the plan reports no unlinked rows (a bound on a
    hang, not a timing). Binaries without the rebuild gauge read as 0."""
    deadline = time.time() + limit_s
    while time.time() < deadline:
        plan = stub.Query(pb.QueryRequest(map="m", global_descriptor=q.tolist(), k=1), timeout=60).plan
        rebuilding = gauge(http_addr, "placedb_graph_rebuilds_running")
        if plan.startswith("ann:") and " + 0 unlinked" in plan and rebuilding == 0:
            return
        time.sleep(0.5)
    raise RuntimeError("the graph did not finish linking")


def recall(stub, qs: np.ndarray) -> float:
    hits = 0
    for q in qs.tolist():
        exact = {h.place_id for h in stub.Query(pb.QueryRequest(map="m", global_descriptor=q, k=10, exact=True)).hits}
        ann = [h.place_id for h in stub.Query(pb.QueryRequest(map="m", global_descriptor=q, k=10, ef_search=64)).hits]
        hits += sum(1 for i in ann if i in exact)
    return hits / (10 * len(qs))


def run(binary: str, a: argparse.Namespace) -> None:
    rng = np.random.default_rng(a.seed)
    centres = rng.normal(0, 1, (1000, a.dim))
    qs = clustered(rng, centres, a.queries)
    with tempfile.TemporaryDirectory() as d:
        p, addr, http_addr = start(binary, d + "/data")
        log = d + "/data.log"
        try:
            stub = pb_grpc.PlaceDbStub(grpc.insecure_channel(addr, options=[("grpc.max_send_message_length", 256 << 20)]))
            index = pb.Index(kind=pb.INDEX_HNSW, m=16, ef_construction=100)
            ch = pb.DescriptorChannel(name="g", dim=a.dim, metric=pb.METRIC_COSINE, index=index)
            stub.CreateMap(pb.CreateMapRequest(name="m", schema=pb.MapSchema(channels=[ch])))
            t = time.time()
            ids = add(stub, clustered(rng, centres, a.n), 1)
            settle(stub, http_addr, qs[0])
            print(f"{binary}: loaded {a.n} x {a.dim} in {time.time() - t:.0f} s", flush=True)
            index_mib = lambda: gauge(http_addr, "placedb_vector_bytes") / 2**20  # noqa: E731
            print("  round   places   RSS MiB   index MiB   recall@10", flush=True)
            print(f"  {0:5}  {len(ids):7}  {rss_mib(http_addr):8.0f}   {index_mib():9.0f}   {recall(stub, qs):.3f}", flush=True)
            stamp = a.n + 1
            for r in range(1, a.rounds + 1):
                ids.extend(add(stub, clustered(rng, centres, a.churn), stamp))
                stamp += a.churn
                old, ids = ids[: a.churn], ids[a.churn :]
                for s in range(0, len(old), 10_000):
                    stub.DeletePlaces(pb.DeletePlacesRequest(map="m", ids=old[s : s + 10_000]), timeout=600)
                settle(stub, http_addr, qs[0])
                print(f"  {r:5}  {len(ids):7}  {rss_mib(http_addr):8.0f}   {index_mib():9.0f}   {recall(stub, qs):.3f}", flush=True)
            with open(log) as f:
                rebuilt = [line.strip()[-160:] for line in f if "graph rebuilt" in line]
            print(f"  graph rebuilds: {len(rebuilt)}", *rebuilt, sep="\n    ", flush=True)
        finally:
            p.kill()
            p.wait()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=200_000)
    ap.add_argument("--churn", type=int, default=20_000, help="places added and deleted per round")
    ap.add_argument("--rounds", type=int, default=10)
    ap.add_argument("--dim", type=int, default=64)
    ap.add_argument("--queries", type=int, default=100)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("bins", nargs="+", help="server binaries")
    a = ap.parse_args()
    for b in a.bins:
        run(b, a)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
