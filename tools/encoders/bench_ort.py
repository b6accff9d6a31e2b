#!/usr/bin/env python3
"""The Python onnxruntime yardstick for the server's encoders: how long session.run alone
takes on one model, with the thread settings the server uses.

    python tools/encoders/bench_ort.py --model placedb-data/models/vit_s14_tokens.onnx \\
        --input input_image --output /backbone/layernorm/Add_1_output_0 \\
        --width 224 --height 224 --threads 1 --batch 8 --images 64

Only ``session.run`` is timed (intra_op_num_threads = --threads, inter_op 1, sequential
execution, CPU): no decoding, resizing or pooling. Inputs are seeded random NCHW float32
tensors (the run time of a ViT does not depend on the values). After --warmup runs it
times --images runs of one image; if the model's batch dimension is dynamic and
--batch > 1 it also times runs of --batch images (as many as make up --images). Prints one
JSON line per mode: {threads, batch, per_image_ms_p50, images_per_s, onnxruntime_version,
...}; per_image_ms_p50 is the median run time divided by the batch size, images_per_s
the images over the total time of the timed runs.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from typing import Any, Dict, List

import numpy as np


def session(model: str, threads: int) -> Any:
    import onnxruntime as ort

    o = ort.SessionOptions()
    o.intra_op_num_threads = threads
    o.inter_op_num_threads = 1
    o.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    o.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(model, sess_options=o, providers=["CPUExecutionProvider"])


def batch_is_dynamic(sess: Any, input_name: str) -> bool:
    for i in sess.get_inputs():
        if i.name == input_name:
            return not isinstance(i.shape[0], int)
    raise SystemExit(f"bench_ort: the model has no input {input_name!r} (it has {[i.name for i in sess.get_inputs()]})")


def bench(sess: Any, args: argparse.Namespace, batch: int) -> Dict[str, Any]:
    import onnxruntime as ort

    rng = np.random.default_rng(0)
    x = rng.standard_normal((batch, 3, args.height, args.width)).astype(np.float32)
    feed = {args.input: x}
    for _ in range(args.warmup):
        sess.run([args.output], feed)
    runs = max(1, -(-args.images // batch))
    times: List[float] = []
    shape: List[int] = []
    for _ in range(runs):
        t0 = time.perf_counter()
        y = sess.run([args.output], feed)[0]
        times.append(time.perf_counter() - t0)
        shape = list(y.shape)
    total = sum(times)
    return {
        "threads": args.threads,
        "batch": batch,
        "per_image_ms_p50": round(statistics.median(times) * 1000.0 / batch, 3),
        "per_image_ms_min": round(min(times) * 1000.0 / batch, 3),
        "images_per_s": round(runs * batch / total, 2),
        "images": runs * batch,
        "output_shape": shape,
        "onnxruntime_version": ort.__version__,
        "model": os.path.basename(args.model),
        "cpu": platform.processor() or platform.machine(),
        "cpus_visible": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", required=True)
    ap.add_argument("--input", required=True, help="the model's input name")
    ap.add_argument("--output", required=True, help="the output to fetch")
    ap.add_argument("--width", type=int, required=True)
    ap.add_argument("--height", type=int, required=True)
    ap.add_argument("--threads", type=int, default=1, help="intra_op_num_threads")
    ap.add_argument("--batch", type=int, default=1, help="also time batches of this many if the batch dim is dynamic")
    ap.add_argument("--images", type=int, default=32, help="images per timed mode")
    ap.add_argument("--warmup", type=int, default=3, help="untimed runs first")
    args = ap.parse_args()
    sess = session(args.model, args.threads)
    print(json.dumps(bench(sess, args, 1)), flush=True)
    if args.batch > 1:
        if batch_is_dynamic(sess, args.input):
            print(json.dumps(bench(sess, args, args.batch)), flush=True)
        else:
            print(f"bench_ort: {args.input}'s batch dim is fixed; batch {args.batch} skipped", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
