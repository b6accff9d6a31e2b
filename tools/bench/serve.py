"""A placedb server for the benchmarks that need no FAISS (``request_peak_rss.py``,
``hnsw_churn.py``): started on port 0 with its own data directory, its log beside it,
the bound addresses read from what it prints."""

from __future__ import annotations

import subprocess
import time


def start(binary: str, data: str) -> tuple[subprocess.Popen, str, str]:
    """(process, gRPC address, HTTP address); the server's log goes to ``DATA.log``."""
    p = subprocess.Popen(
        [binary, "serve", "--data-dir", data, "--grpc-addr", "127.0.0.1:0", "--http-addr", "127.0.0.1:0"],
        stdout=subprocess.PIPE, stderr=open(data + ".log", "w"), text=True,
    )  # fmt: skip
    assert p.stdout is not None
    grpc_addr = http_addr = None
    deadline = time.time() + 120  # a bound on a hung start
    while time.time() < deadline and not (grpc_addr and http_addr):
        line = p.stdout.readline()
        if line.startswith("grpc listening on "):
            grpc_addr = line.split()[-1]
        elif line.startswith("http listening on "):
            http_addr = line.split()[-1]
    if not (grpc_addr and http_addr):
        p.kill()
        raise RuntimeError(f"{binary} did not start; see {data}.log")
    return p, grpc_addr, http_addr
