#!/usr/bin/env python3
"""Speed of the server's image encoders (issue #12), against the release server, with
Python onnxruntime on the same model in the same run as the yardstick.

    target/py-venv/bin/python tools/encoders/bench_server.py \\
        --server target/release/placedb --model-dir target/vit-models \\
        --images target/photo-eval/database.pb --json docs/eval/vit/bench.json

(``scripts/bench-encoder`` does the set-up and runs this.) The server is started
(``placedb serve`` on loopback ports, a fresh data directory each time, ORT_DYLIB_PATH
from the environment) once per configuration:

1. **Encode time, one core**: ``--encode-threads 1``. ``--rounds`` rounds, each of
   ``--n`` sequential AddPlaces of one image, ``--n`` sequential queries by image, and
   ``--n`` runs of Python onnxruntime on one thread (a long-lived process with
   ``bench_ort.py``'s session settings: intra-op 1, inter-op 1, sequential): the
   server's own time per image from ``GET /metrics`` (``placedb_image_encode_seconds`` /
   ``placedb_images_encoded``: decode + resize + normalise + model run + pooling + patch
   features) and the queries' ``Timing.encode_ms``, next to onnxruntime's
   ``session.run``. Alternating the two sides makes a slow spell of a shared machine hit
   both; the ratio is the median of the per-round ratios.
2. **Throughput, two cores**: ``--encode-threads 2``. Rounds of 2 concurrent client
   processes sending queries by image for ``--duration`` s, then two 1-thread
   onnxruntime processes at once for as long (what the server's two encode threads do):
   images/s. Then 1 and 4 clients, and AddPlaces batches of 8 images from one client.
3. **The yardstick on its own**: ``tools/encoders/bench_ort.py`` run as it is, with 1
   thread, with 2 intra-op threads (one image's latency), and batch 8 on 2 threads.
4. **Descriptor queries under image load**: a map of ``--places`` random 384-d places;
   one client sends global-only queries in a loop for ``--duration`` s, alone and then
   while 4 client processes send image queries (with ``--encode-threads 2``,
   ``--encode-threads 1``, and ``--encode-threads 2 --encode-queue 2``); client and
   server (``Timing.total_ms``) p50/p99, and the image clients' RESOURCE_EXHAUSTED
   answers (the encoder queue's busy answer) counted apart from other errors.

Prints a summary table and writes every figure to ``--json``. On a shared machine the
figures move with whatever else runs, so each measurement first waits until no build
(rustc, cargo, clippy) runs and the machine is otherwise idle, and
a measurement during which other processes used more than 5 % of the CPUs (counted
from /proc/stat: everything but this benchmark, its workers and servers) is taken again
(up to 3 times; ``"clean": false`` marks one that never ran alone, and the summary lists
them with their foreign share).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, Dict, List

import numpy as np

from bench_support import (
    LIVE,
    ROOT,
    VIT,
    Quiet,
    Server,
    adder_worker,
    client,
    descriptor_worker,
    image_map,
    image_worker,
    pct,
    read_images,
    run_parallel,
    set_output_name,
    summary,
)

# -- phases --------------------------------------------------------------------------------


#: A long-lived Python onnxruntime process with bench_ort.py's session settings, driven
#: over stdin so its runs can alternate with the server's (drift on a shared machine then
#: hits both sides alike). "runs N,GAP": N timed runs with GAP s idle between them;
#: "until START,STOP": back-to-back runs between two epoch times.
ORT_DRIVER = r"""
import json, sys, time
import numpy as np
sys.path.insert(0, sys.argv[1])
import bench_ort
model, inp, outp, threads, batch = sys.argv[2], sys.argv[3], sys.argv[4], int(sys.argv[5]), int(sys.argv[6])
sess = bench_ort.session(model, threads)
x = np.random.default_rng(0).standard_normal((batch, 3, 224, 224)).astype(np.float32)
for _ in range(3):
    sess.run([outp], {inp: x})
print(json.dumps({"ready": True}), flush=True)
for line in sys.stdin:
    cmd, arg = line.split()
    if cmd == "runs":  # "runs N,GAP_S": N timed runs, idle GAP_S seconds between them
        n, gap = arg.split(",")
        ms = []
        for _ in range(int(n)):
            t = time.perf_counter()
            sess.run([outp], {inp: x})
            ms.append((time.perf_counter() - t) * 1e3)
            if float(gap) > 0:
                time.sleep(float(gap))
        print(json.dumps({"ms": ms}), flush=True)
    elif cmd == "until":
        start, stop = float(arg.split(",")[0]), float(arg.split(",")[1])
        while time.time() < start:
            time.sleep(0.001)
        n = 0
        while time.time() < stop:
            sess.run([outp], {inp: x})
            n += 1
        print(json.dumps({"images": n * batch, "s": time.time() - start}), flush=True)
"""


class Ort:
    """One ORT_DRIVER process (intra-op ``threads``, inter-op 1, as bench_ort.py)."""

    def __init__(self, a: argparse.Namespace, threads: int = 1, batch: int = 1) -> None:
        model = os.path.join(a.model_dir, VIT["model"])
        cmd = [a.ort_python, "-c", ORT_DRIVER, str(ROOT / "tools" / "encoders"), model, VIT["input"], VIT["output"],
               str(threads), str(batch)]  # fmt: skip
        self.p = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        LIVE.add(self.p.pid)
        self._read()

    def _read(self) -> Dict[str, Any]:
        assert self.p.stdout is not None
        line = self.p.stdout.readline()
        if not line:
            raise SystemExit("bench_server: the onnxruntime driver died (does --ort-python have onnxruntime?)")
        return json.loads(line)

    def send(self, cmd: str) -> None:
        assert self.p.stdin is not None
        self.p.stdin.write(cmd + "\n")
        self.p.stdin.flush()

    def runs(self, n: int, gap_s: float = 0.0) -> List[float]:
        self.send(f"runs {n},{gap_s}")
        return self._read()["ms"]

    def close(self) -> None:
        assert self.p.stdin is not None
        self.p.stdin.close()
        self.p.wait(timeout=60)  # reaped: its CPU time now counts as this process's (Quiet)
        LIVE.discard(self.p.pid)


def phase_one_core(a: argparse.Namespace, images: List[bytes], quiet: Quiet) -> Dict[str, Any]:
    """--encode-threads 1. Rounds of: n single-image AddPlaces, n queries by image (one at
    a time), 2n queries by image from two client threads (so the encoder always has the
    next image waiting and runs back to back), then Python onnxruntime on 1 thread: n runs
    back to back and n runs with a 5 ms idle gap between them (on this kind of VM a run
    that follows an idle gap is slower, and one-at-a-time requests leave such gaps)."""
    import placedb

    out: Dict[str, Any] = {"server_flags": ["--encode-threads", "1", "--encode-intra-threads", "1"], "rounds": []}
    ort = Ort(a, threads=1)
    with Server(a.server, a.model_dir, *out["server_flags"]) as s:
        c = client(s.grpc)
        image_map(c)
        for img in images[:3]:  # warm-up (first runs allocate)
            c.add_places("cams", [placedb.Place(robot="warm", image=img)])
        k = 0

        def one_round() -> Dict[str, Any]:
            nonlocal k
            batch = [images[(k + j) % len(images)] for j in range(a.n)]
            k += a.n
            n0, t0 = s.encoded()
            for img in batch:
                c.add_places("cams", [placedb.Place(robot="bench", image=img)])
            n1, t1 = s.encoded()
            enc, wall = [], []
            for img in batch:
                t = time.perf_counter()
                h = c.query("cams", image=img, k=5)
                wall.append((time.perf_counter() - t) * 1e3)
                enc.append(h.timing.encode_ms)
            n2, t2 = s.encoded()

            def loop() -> None:
                for img in batch:
                    c.query("cams", image=img, k=5)

            ths = [threading.Thread(target=loop) for _ in range(2)]
            for th in ths:
                th.start()
            for th in ths:
                th.join()
            n3, t3 = s.encoded()
            back = ort.runs(a.n)
            gaps = ort.runs(a.n, 0.005)
            per = lambda na, ta, nb, tb: (tb - ta) * 1e3 / max(nb - na, 1)
            return {
                "add_server_ms_per_image": per(n0, t0, n1, t1),
                "query_server_ms_per_image": per(n1, t1, n2, t2),
                "query_timing_encode_ms_p50": pct(enc, 50),
                "query_client_ms_p50": pct(wall, 50),
                "pipelined_server_ms_per_image": per(n2, t2, n3, t3),
                "ort_ms_mean": statistics.mean(back),
                "ort_ms_p50": pct(back, 50),
                "ort_gap_ms_mean": statistics.mean(gaps),
                "ort_gap_ms_p50": pct(gaps, 50),
            }

        for r in range(a.rounds):
            out["rounds"].append(quiet(f"1-thread round {r + 1}", one_round))
        c.close()
    ort.close()
    rs = out["rounds"]
    med = lambda f: statistics.median(f(x) for x in rs)
    for key in ("add_server_ms_per_image", "query_server_ms_per_image", "query_timing_encode_ms_p50",
                "query_client_ms_p50", "pipelined_server_ms_per_image", "ort_ms_mean", "ort_ms_p50",
                "ort_gap_ms_mean", "ort_gap_ms_p50"):  # fmt: skip
        out[key] = med(lambda x: x[key])
    out["ratio_pipelined"] = med(lambda x: x["pipelined_server_ms_per_image"] / x["ort_ms_mean"])
    out["ratio_query"] = med(lambda x: x["query_server_ms_per_image"] / x["ort_gap_ms_mean"])
    out["ratio_add"] = med(lambda x: x["add_server_ms_per_image"] / x["ort_gap_ms_mean"])
    out["ratio_timing"] = med(lambda x: x["query_timing_encode_ms_p50"] / x["ort_gap_ms_p50"])
    return out


def phase_two_cores(a: argparse.Namespace, images: List[bytes], ctx: Any, quiet: Quiet) -> Dict[str, Any]:
    """--encode-threads 2. Rounds of: 2 image clients for --duration s, then two 1-thread
    Python onnxruntime processes at once for as long (what the server's two encode
    threads do); then 1 and 4 clients and AddPlaces batches of 8 once each."""
    import placedb

    out: Dict[str, Any] = {"server_flags": ["--encode-threads", "2", "--encode-intra-threads", "1"], "rounds": []}
    orts = [Ort(a, threads=1), Ort(a, threads=1)]
    with Server(a.server, a.model_dir, *out["server_flags"]) as s:
        c = client(s.grpc)
        image_map(c)
        c.add_places("cams", [placedb.Place(robot="warm", image=img) for img in images[:4]])

        def queries(clients: int) -> Dict[str, Any]:
            n0, t0 = s.encoded()
            start = time.time() + 2.0
            stop = start + a.duration
            res = run_parallel(ctx, [(image_worker, (s.grpc, images, start, stop, 100 + i)) for i in range(clients)])
            n1, t1 = s.encoded()
            lat = [x for r in res for x in r["latency_ms"]]
            return {
                "clients": clients,
                "images_per_s": sum(r["ok"] for r in res) / a.duration,
                "server_ms_per_image": (t1 - t0) * 1e3 / max(n1 - n0, 1),
                "timing_encode_ms_p50": pct([x for r in res for x in r["encode_ms"]], 50),
                "client_ms_p50": pct(lat, 50),
                "client_ms_p99": pct(lat, 99),
                "busy": sum(r["busy"] for r in res),
                "other_errors": sum(r["other_errors"] for r in res),
            }

        def ort_pair() -> Dict[str, Any]:
            start = time.time() + 0.5
            for o in orts:
                o.send(f"until {start},{start + a.duration}")
            res = [o._read() for o in orts]
            return {"images_per_s": sum(r["images"] / r["s"] for r in res)}

        def one_round() -> Dict[str, Any]:
            q = queries(2)
            o = ort_pair()
            return {"server": q, "ort_pair_images_per_s": o["images_per_s"],
                    "ratio": o["images_per_s"] / q["images_per_s"]}  # fmt: skip

        for r in range(max(1, a.rounds // 2)):
            out["rounds"].append(quiet(f"2-thread round {r + 1}", one_round))
        out["query_1_clients"] = quiet("1 image client", lambda: queries(1))
        out["query_4_clients"] = quiet("4 image clients", lambda: queries(4))
        out["ort_pair_after"] = quiet("two onnxruntime processes", ort_pair)

        def batches() -> Dict[str, Any]:
            n0, t0 = s.encoded()
            start = time.time() + 2.0
            (res,) = run_parallel(ctx, [(adder_worker, (s.grpc, images, 8, start, start + a.duration))])
            n1, t1 = s.encoded()
            return {
                "images_per_s": res["images"] / (sum(res["latency_ms"]) / 1e3),
                "server_ms_per_image": (t1 - t0) * 1e3 / max(n1 - n0, 1),
                "batch_ms_p50": pct(res["latency_ms"], 50),
            }

        out["add_batch_8"] = quiet("AddPlaces batches of 8", batches)
        c.close()
    for o in orts:
        o.close()
    rs = out["rounds"]
    out["query_2_clients_images_per_s"] = statistics.median(x["server"]["images_per_s"] for x in rs)
    out["ort_pair_images_per_s"] = statistics.median(x["ort_pair_images_per_s"] for x in rs)
    out["ratio_2_clients"] = statistics.median(x["ratio"] for x in rs)
    return out


def phase_yardstick(a: argparse.Namespace, quiet: Quiet) -> Dict[str, Any]:
    model = os.path.join(a.model_dir, VIT["model"])
    base = [a.ort_python, str(ROOT / "tools" / "encoders" / "bench_ort.py"), "--model", model, "--input", VIT["input"],
            "--output", VIT["output"], "--width", "224", "--height", "224", "--images", str(max(32, 4 * a.n))]  # fmt: skip

    def runs(cmds: List[List[str]]) -> List[List[Dict[str, Any]]]:
        procs = [subprocess.Popen(c, stdout=subprocess.PIPE, text=True) for c in cmds]
        outs = []
        for p in procs:
            so, _ = p.communicate(timeout=900)
            if p.returncode:
                raise SystemExit(f"bench_server: bench_ort.py failed ({p.returncode})")
            outs.append([json.loads(l) for l in so.splitlines() if l.startswith("{")])
        return outs

    out: Dict[str, Any] = {}
    out["threads_1"] = quiet("onnxruntime, 1 thread", lambda: runs([base + ["--threads", "1"]])[0][0])
    out["threads_2"] = quiet("onnxruntime, 2 threads", lambda: runs([base + ["--threads", "2"]])[0][0])
    b8 = quiet("onnxruntime, batch 8", lambda: runs([base + ["--threads", "2", "--batch", "8"]])[0][-1])
    if b8.get("batch") == 8:
        out["threads_2_batch_8"] = b8

    return out


def phase_descriptors(a: argparse.Namespace, images: List[bytes], ctx: Any, quiet: Quiet) -> Dict[str, Any]:
    import placedb

    configs = [
        ("no image load", ["--encode-threads", "2"], 0),
        ("4 image clients, --encode-threads 2", ["--encode-threads", "2"], 4),
        ("4 image clients, --encode-threads 1", ["--encode-threads", "1"], 4),
        ("4 image clients, --encode-threads 2 --encode-queue 2", ["--encode-threads", "2", "--encode-queue", "2"], 4),
    ]
    rng = np.random.default_rng(7)
    vecs = rng.standard_normal((a.places, 384)).astype(np.float32)
    out: Dict[str, Any] = {"places": a.places, "runs": []}
    for label, flags, loaders in configs:
        with Server(a.server, a.model_dir, *flags) as s:
            c = client(s.grpc)
            c.create_map("desc", channels={"g": (384, "cosine")})
            for i in range(0, a.places, 500):
                c.add_places("desc", [placedb.Place(robot=f"r{j % 8}", stamp_ns=j + 1, pose=(j * 1.0, 0, 0),
                                                    globals={"g": vecs[j]}) for j in range(i, min(i + 500, a.places))])  # fmt: skip
            image_map(c)
            c.add_places("cams", [placedb.Place(robot="warm", image=img) for img in images[:4]])
            for _ in range(20):
                c.query("desc", vecs[0], k=10)
            c.close()

            def measure() -> Dict[str, Any]:
                start = time.time() + 2.0
                stop = start + a.duration
                jobs = [(descriptor_worker, (s.grpc, 384, start + 1.0, stop - 1.0, 1))]
                jobs += [(image_worker, (s.grpc, images, start, stop, 200 + i)) for i in range(loaders)]
                res = run_parallel(ctx, jobs)
                d, imgs = res[0], res[1:]
                span = a.duration - 2.0
                return {
                    "config": label,
                    "server_flags": flags,
                    "image_clients": loaders,
                    "descriptor_queries": d["ok"],
                    "descriptor_qps": d["ok"] / span,
                    "descriptor_client_ms_p50": pct(d["latency_ms"], 50),
                    "descriptor_client_ms_p99": pct(d["latency_ms"], 99),
                    "descriptor_server_ms_p50": pct(d["server_ms"], 50),
                    "descriptor_server_ms_p99": pct(d["server_ms"], 99),
                    "descriptor_errors": d["errors"],
                    "image_queries_ok": sum(r["ok"] for r in imgs),
                    "image_per_s": sum(r["ok"] for r in imgs) / a.duration,
                    "image_busy": sum(r["busy"] for r in imgs),
                    "image_other_errors": sum(r["other_errors"] for r in imgs),
                    "image_client_ms_p50": pct([x for r in imgs for x in r["latency_ms"]], 50),
                    "image_client_ms_p99": pct([x for r in imgs for x in r["latency_ms"]], 99),
                }

            run = quiet(label, measure)
            out["runs"].append(run)
            print(f"  {label}: descriptor p50 {run['descriptor_client_ms_p50']:.2f} ms, p99 "
                  f"{run['descriptor_client_ms_p99']:.2f} ms ({run['descriptor_queries']} queries); images "
                  f"{run['image_queries_ok']} ok, {run['image_busy']} busy", flush=True)  # fmt: skip
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--server", default=str(ROOT / "target" / "release" / "placedb"))
    ap.add_argument("--model-dir", required=True, help="holds vit_s14_tokens.onnx (scripts/fetch-vit)")
    ap.add_argument("--images", type=Path, required=True, help="a Place stream with images (make_photo_eval's database.pb)")
    ap.add_argument("--ort-python", default=sys.executable, help="the Python that runs bench_ort.py (needs onnxruntime)")
    ap.add_argument("--n", type=int, default=10, help="images per side of a 1-thread round")
    ap.add_argument("--rounds", type=int, default=6, help="1-thread rounds (2-thread rounds: half as many)")
    ap.add_argument("--duration", type=float, default=20.0, help="seconds per concurrent measurement")
    ap.add_argument("--places", type=int, default=5000, help="places of the descriptor map")
    ap.add_argument("--json", type=Path, help="write every figure here")
    ap.add_argument("--wait-build-s", type=float, default=1800, help="longest wait for a build to finish before a measurement")
    ap.add_argument("--only", default="one,two,ort,desc", help="phases to run (comma-separated)")
    ap.add_argument("--output-name", default=VIT["output"], help="the model's output name (default: scripts/fetch-vit's)")
    a = ap.parse_args()
    set_output_name(a.output_name)
    a.model_dir = os.path.abspath(a.model_dir)
    if not os.environ.get("ORT_DYLIB_PATH"):
        print("bench_server: ORT_DYLIB_PATH is not set (export ORT_DYLIB_PATH=$(scripts/install-onnxruntime | tail -1))",
              file=sys.stderr)  # fmt: skip
    images = read_images(a.images, 64)
    quiet = Quiet(a.wait_build_s)
    ctx = mp.get_context("spawn")
    phases = set(a.only.split(","))
    r: Dict[str, Any] = {
        "about": "tools/encoders/bench_server.py",
        "cpus": os.cpu_count(),
        "cpu": platform.processor() or platform.machine(),
        "images": len(images),
        "n": a.n,
        "duration": a.duration,
        "image_bytes_mean": statistics.mean(len(i) for i in images),
    }
    if "one" in phases:
        print("phase 1: --encode-threads 1, sequential", flush=True)
        r["one_core"] = phase_one_core(a, images, quiet)
        print(json.dumps(r["one_core"]), flush=True)
    if "two" in phases:
        print("phase 2: --encode-threads 2, concurrent clients", flush=True)
        r["two_cores"] = phase_two_cores(a, images, ctx, quiet)
        print(json.dumps(r["two_cores"]), flush=True)
    if "ort" in phases:
        print("phase 3: Python onnxruntime (bench_ort.py)", flush=True)
        r["yardstick"] = phase_yardstick(a, quiet)
        print(json.dumps(r["yardstick"]), flush=True)
    if "desc" in phases:
        print("phase 4: descriptor queries with and without image load", flush=True)
        r["descriptors"] = phase_descriptors(a, images, ctx, quiet)
    r["measurements_retaken_for_a_build"] = quiet.retaken
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(r, indent=1) + "\n")
    if phases >= {"one", "two", "ort", "desc"}:
        text = summary(r)
        print(text)
        if a.json:
            a.json.with_suffix(".md").write_text(text.lstrip("\n"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
