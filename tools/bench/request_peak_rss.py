#!/usr/bin/env python3
"""How much one AddPlaces raises a server's peak memory, per binary (issue 22, item 3).

For each binary and each case: start it on port 0 with a fresh data directory, create
the case's map, read VmRSS, send the one request, read VmHWM (the peak since start) and
print the rise beside the request's size on the wire. The cases:

  1m-minimal   1 000 000 places with a 1-d global (17 MiB): past max_batch_places
  10k-minimal  10 000 such places: the most one batch may hold
  10k-1600d    10 000 places with a 1 600-d global (64 MB): the largest request the
               default limits admit (max_batch_places, max_request_bytes 64 MiB)

  target/py-venv/bin/python tools/bench/request_peak_rss.py /tmp/placedb-old target/release/placedb

Needs only the Python client's venv (scripts/test-python makes target/py-venv). Memory
does not depend on timing, so this may run beside other work.
"""

from __future__ import annotations

import argparse
import tempfile

import grpc
import numpy as np

from placedb._proto import placedb_pb2 as pb
from placedb._proto import placedb_pb2_grpc as pb_grpc
from serve import start


def status_kib(pid: int, field: str) -> int:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise RuntimeError(f"no {field} for {pid}")


def request(case: str) -> tuple[int, pb.AddPlacesRequest]:
    n, dim = {"1m-minimal": (1_000_000, 1), "10k-minimal": (10_000, 1), "10k-1600d": (10_000, 1600)}[case]
    rng = np.random.default_rng(22)
    v = rng.standard_normal(dim).astype(np.float32).tolist()
    place = pb.Place(robot_id="r", global_descriptors={"g": pb.Vector(values=v)})
    req = pb.AddPlacesRequest(map="m", places=[place] * n)
    return dim, req


def run(binary: str, case: str) -> str:
    dim, req = request(case)
    wire = req.ByteSize()
    with tempfile.TemporaryDirectory() as d:
        p, addr, _ = start(binary, d + "/data")
        try:
            ch = grpc.insecure_channel(addr, options=[("grpc.max_send_message_length", 256 << 20)])
            stub = pb_grpc.PlaceDbStub(ch)
            schema = pb.MapSchema(channels=[pb.DescriptorChannel(name="g", dim=dim, metric=pb.METRIC_L2)])
            stub.CreateMap(pb.CreateMapRequest(name="m", schema=schema))
            before = status_kib(p.pid, "VmRSS")
            try:
                stub.AddPlaces(req, timeout=600)
                answer = "OK"
            except grpc.RpcError as e:
                answer = f"{e.code().name}: {e.details()[:70]}"
            peak = status_kib(p.pid, "VmHWM")
        finally:
            p.kill()
            p.wait()
    rise = (peak - before) / 1024
    return f"{binary:28} {case:12} wire {wire / 2**20:7.1f} MiB  peak rise {rise:8.1f} MiB  ({rise / (wire / 2**20):5.1f}x)  {answer}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", default="1m-minimal,10k-minimal,10k-1600d")
    ap.add_argument("bins", nargs="+", help="server binaries")
    a = ap.parse_args()
    for case in a.cases.split(","):
        for b in a.bins:
            print(run(b, case), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
