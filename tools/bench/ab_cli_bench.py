"""A/B of two placedb binaries with ``placedb-cli bench``: rounds of old and new, in
alternating order, each server on a fresh data directory (``serve.py``), the bench's
output kept per run, then the medians of each figure per binary. The machine's own
run-to-run noise is the yardstick: compare the ranges, not one pair.

    python tools/bench/ab_cli_bench.py --old /tmp/placedb-old --new target/release/placedb \\
        --cli target/release/placedb-cli --rounds 9 --out /tmp/ab -- \\
        --checkpoints 10000 --queries 500 --rerank-queries 200 --area-m 600 --near-radii 30 \\
        --fsync-batches 0 --vision-keypoints 100 --lidar-keypoints 50
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import statistics
import subprocess

from serve import start

FIGURES = {
    "ingest places/s": r"= (\d+) places/s",
    "global p50 ms (server)": r"global only.*?server p50 ([\d.]+) ms",
    "global p99 ms (server)": r"global only.*?server p50 [\d.]+ ms, p99 ([\d.]+) ms",
    "near p50 ms (server)": r"near [\d.]+ m.*?server p50 ([\d.]+) ms",
    "re-rank p50 ms (server)": r"re-ranking p50 ([\d.]+) ms",
    "re-rank p99 ms (server)": r"re-ranking p50 [\d.]+ ms, p99 ([\d.]+) ms",
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--old", required=True)
    ap.add_argument("--new", required=True)
    ap.add_argument("--cli", required=True)
    ap.add_argument("--rounds", type=int, default=9)
    ap.add_argument("--out", default="/tmp/ab")
    ap.add_argument("bench", nargs=argparse.REMAINDER, help="arguments for placedb-cli bench, after --")
    a = ap.parse_args()
    bench = [x for x in a.bench if x != "--"]
    os.makedirs(a.out, exist_ok=True)
    found: dict[str, dict[str, list[float]]] = {"old": {}, "new": {}}
    for r in range(1, a.rounds + 1):
        for name in ["old", "new"] if r % 2 else ["new", "old"]:
            data = os.path.join(a.out, f"{name}{r}")
            shutil.rmtree(data, ignore_errors=True)
            p, grpc, http = start(getattr(a, name), data)
            try:
                run = subprocess.run([a.cli, "bench", "--server", grpc, "--http", http, *bench], capture_output=True, text=True)
            finally:
                p.terminate()
                p.wait()
                shutil.rmtree(data, ignore_errors=True)
            text = run.stdout + run.stderr
            open(data + ".txt", "w").write(text)
            for fig, pat in FIGURES.items():
                m = re.search(pat, text)
                if m:
                    found[name].setdefault(fig, []).append(float(m.group(1)))
            print(f"round {r} {name} done", flush=True)
    print(f"\n| figure | old median (range) | new median (range) |\n|---|---|---|")
    for fig in FIGURES:
        cells = []
        for name in ("old", "new"):
            v = found[name].get(fig, [])
            cells.append(f"{statistics.median(v):g} ({min(v):g}–{max(v):g})" if v else "—")
        print(f"| {fig} | {cells[0]} | {cells[1]} |")


if __name__ == "__main__":
    main()
