"""What ``bench_server.py`` runs on: the server it starts (and the quiet-machine watch
around each timed block), the client worker processes that load it, and the summary
table of a finished run.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "clients" / "python"))

VIT = dict(
    name="vit",
    model="vit_s14_tokens.onnx",
    input="input_image",
    output="/backbone/layernorm/Add_1_output_0",
    width=224,
    height=224,
    mean=(0.485, 0.456, 0.406),
    std=(0.229, 0.224, 0.225),
    pooling="gem",
    normalize=True,
    local_features=True,
)


# -- helpers -------------------------------------------------------------------------------


def read_images(path: Path, limit: int) -> List[bytes]:
    """The images of a stream of length-delimited Places (make_photo_eval.py's database.pb)."""
    from google.protobuf.internal.decoder import _DecodeVarint32

    from placedb._proto import placedb_pb2 as pb

    buf = path.read_bytes()
    out: List[bytes] = []
    pos = 0
    while pos < len(buf) and len(out) < limit:
        n, pos = _DecodeVarint32(buf, pos)
        p = pb.Place()
        p.ParseFromString(buf[pos : pos + n])
        pos += n
        if p.image:
            out.append(p.image)
    if not out:
        raise SystemExit(f"bench_server: {path} holds no images")
    return out


def pct(v: List[float], q: float) -> float:
    if not v:
        return float("nan")
    return float(np.percentile(np.asarray(v, dtype=np.float64), q))


#: Process names of a build or test run (cargo runs test binaries as its children).
BUILDS = {"rustc", "cargo", "cargo-clippy", "clippy-driver", "rustdoc"}
#: Servers now running (their CPU time is this benchmark's own).
LIVE: set = set()
HZ = os.sysconf("SC_CLK_TCK")
NCPU = os.cpu_count() or 1


def build_running() -> bool:
    for pid in os.listdir("/proc"):
        if pid.isdigit():
            try:
                with open(f"/proc/{pid}/comm") as f:
                    if f.read().strip() in BUILDS:
                        return True
            except OSError:
                pass
    return False


def _stat_ticks(pid: str, children: bool) -> int:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    # fields[0] is field 3 (state): utime, stime, cutime, cstime are fields 14..17
    t = int(fields[11]) + int(fields[12])
    return t + int(fields[13]) + int(fields[14]) if children else t


def cpu_snapshot() -> Tuple[float, int, int, int]:
    """(time, busy ticks of the whole machine, steal ticks, ticks of this benchmark: this
    process with its reaped children, and the live servers)."""
    with open("/proc/stat") as f:
        v = [int(x) for x in f.readline().split()[1:9]]
    busy = v[0] + v[1] + v[2] + v[5] + v[6]  # user nice system irq softirq
    own = _stat_ticks("self", True)
    for pid in list(LIVE):
        try:
            own += _stat_ticks(str(pid), False)
        except OSError:
            pass
    return time.time(), busy, v[7], own


def foreign_share(a: Tuple[float, int, int, int], b: Tuple[float, int, int, int]) -> Tuple[float, float]:
    """(CPU used by other processes, CPU stolen by the hypervisor) between two snapshots,
    as shares of the whole machine."""
    cap = max((b[0] - a[0]) * HZ * NCPU, 1.0)
    return max(0.0, ((b[1] - a[1]) - (b[3] - a[3])) / cap), (b[2] - a[2]) / cap


class Quiet:
    """Measurements on a shared machine (builds, other people's benchmarks). Before each
    one it waits until no build runs and the rest of the machine used under ``limit`` of
    the CPUs over 2 s; during it, it counts the CPU time that the machine spent outside
    this benchmark (all busy ticks in /proc/stat minus this process, its reaped workers
    and the live servers) and the hypervisor's steal time. A measurement whose foreign
    share passed ``limit`` is taken again (up to ``tries`` times; the quietest is kept,
    marked ``"clean": false`` if none was)."""

    def __init__(self, max_wait_s: float, limit: float = 0.05, tries: int = 3) -> None:
        self.max_wait_s, self.limit, self.tries = max_wait_s, limit, tries
        self.retaken = 0

    def wait(self) -> float:
        t0 = time.time()
        while time.time() - t0 < self.max_wait_s:
            if not build_running():
                a = cpu_snapshot()
                time.sleep(2.0)
                if foreign_share(a, cpu_snapshot())[0] < self.limit:
                    break
            time.sleep(3.0)
        return time.time() - t0

    def __call__(self, label: str, fn: Any) -> Dict[str, Any]:
        best: Optional[Dict[str, Any]] = None
        for attempt in range(1, self.tries + 1):
            waited = self.wait()
            a = cpu_snapshot()
            res = fn()
            foreign, steal = foreign_share(a, cpu_snapshot())
            res.update(foreign_cpu_share=round(foreign, 3), steal_share=round(steal, 3), attempt=attempt,
                       waited_s=round(waited, 1), clean=foreign < self.limit)  # fmt: skip
            if best is None or foreign < best["foreign_cpu_share"]:
                best = res
            if res["clean"]:
                break
            self.retaken += 1
            more = "; taking it again" if attempt < self.tries else "; keeping the quietest"
            print(f"  {label}: other processes used {100 * foreign:.0f} % of the CPUs meanwhile{more}", flush=True)
        assert best is not None
        return best


class Server:
    """One `placedb serve` on loopback ports with a fresh data directory."""

    def __init__(self, binary: str, model_dir: str, *flags: str) -> None:
        self.data = tempfile.mkdtemp(prefix="placedb-bench-")
        cmd = [binary, "serve", "--data-dir", self.data, "--grpc-addr", "127.0.0.1:0", "--http-addr", "127.0.0.1:0",
               "--model-dir", model_dir, *flags]  # fmt: skip
        self.flags = list(flags)
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        LIVE.add(self.proc.pid)
        self.grpc = self.http = ""
        deadline = time.time() + 60
        assert self.proc.stdout is not None
        while not (self.grpc and self.http):
            line = self.proc.stdout.readline()
            if not line:
                err = self.proc.stderr.read() if self.proc.stderr else ""
                raise SystemExit(f"bench_server: the server did not start ({' '.join(cmd)}):\n{err}")
            if line.startswith("grpc listening on "):
                self.grpc = line.split()[-1]
            elif line.startswith("http listening on "):
                self.http = line.split()[-1]
            if time.time() > deadline:
                raise SystemExit("bench_server: the server printed no addresses within 60 s")
        # Keep draining stderr so the server never blocks on a full pipe.
        threading.Thread(target=lambda: [None for _ in self.proc.stderr], daemon=True).start()  # type: ignore[union-attr]

    def metrics(self) -> Dict[str, float]:
        with urllib.request.urlopen(f"http://{self.http}/metrics", timeout=10) as r:
            text = r.read().decode()
        out = {}
        for line in text.splitlines():
            if line.startswith("#") or not line.strip():
                continue
            parts = line.split()
            if len(parts) >= 2 and "{" not in parts[0]:
                try:
                    out[parts[0]] = float(parts[1])
                except ValueError:
                    pass
        return out

    def encoded(self) -> Tuple[float, float]:
        m = self.metrics()
        return m.get("placedb_images_encoded", 0.0), m.get("placedb_image_encode_seconds", 0.0)

    def stop(self) -> None:
        self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        LIVE.discard(self.proc.pid)
        shutil.rmtree(self.data, ignore_errors=True)

    def __enter__(self) -> "Server":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.stop()


def client(addr: str) -> Any:
    import placedb

    c = placedb.Client(addr, timeout=60)
    c.wait_ready(20)
    return c


def image_map(c: Any, name: str = "cams") -> None:
    import placedb

    c.create_map(name, channels={"vit": (384, "cosine", "vit")}, vision=(384, 2), encoders=[placedb.Encoder(**VIT)])


def set_output_name(name: str) -> None:
    VIT["output"] = name


# -- workers (separate processes: the clients' own Python must not share a GIL) ------------


def image_worker(addr: str, images: List[bytes], start: float, stop: float, seed: int) -> Dict[str, Any]:
    import placedb

    c = client(addr)
    rng = np.random.default_rng(seed)
    lat: List[float] = []
    enc: List[float] = []
    busy = other = 0
    errors: Dict[str, int] = {}
    while time.time() < start:
        time.sleep(0.001)
    while time.time() < stop:
        img = images[int(rng.integers(len(images)))]
        t0 = time.perf_counter()
        try:
            hits = c.query("cams", image=img, k=5)
        except placedb.Error as e:
            if e.code == "RESOURCE_EXHAUSTED":
                busy += 1
                time.sleep(0.02)  # the documented answer: retry with backoff
            else:
                other += 1
                errors[e.code] = errors.get(e.code, 0) + 1
            continue
        lat.append((time.perf_counter() - t0) * 1e3)
        if hits.timing is not None:
            enc.append(hits.timing.encode_ms)
    c.close()
    return {"ok": len(lat), "busy": busy, "other_errors": other, "errors": errors, "latency_ms": lat, "encode_ms": enc}


def descriptor_worker(addr: str, dim: int, start: float, stop: float, seed: int) -> Dict[str, Any]:
    import placedb

    c = client(addr)
    rng = np.random.default_rng(seed)
    lat: List[float] = []
    server: List[float] = []
    errors: Dict[str, int] = {}
    while time.time() < start:
        time.sleep(0.001)
    while time.time() < stop:
        v = rng.standard_normal(dim).astype(np.float32)
        t0 = time.perf_counter()
        try:
            hits = c.query("desc", v, k=10)
        except placedb.Error as e:
            errors[e.code] = errors.get(e.code, 0) + 1
            continue
        lat.append((time.perf_counter() - t0) * 1e3)
        if hits.timing is not None:
            server.append(hits.timing.total_ms)
    c.close()
    return {"ok": len(lat), "errors": errors, "latency_ms": lat, "server_ms": server}


def adder_worker(addr: str, images: List[bytes], batch: int, start: float, stop: float) -> Dict[str, Any]:
    import placedb

    c = client(addr)
    n = 0
    lat: List[float] = []
    while time.time() < start:
        time.sleep(0.001)
    i = 0
    while time.time() < stop:
        b = [placedb.Place(robot="bench", image=images[(i + j) % len(images)]) for j in range(batch)]
        i += batch
        t0 = time.perf_counter()
        c.add_places("cams", b)
        lat.append((time.perf_counter() - t0) * 1e3)
        n += batch
    c.close()
    return {"images": n, "latency_ms": lat}


def run_parallel(ctx: Any, jobs: List[Tuple[Any, tuple]]) -> List[Dict[str, Any]]:
    pool = ctx.Pool(len(jobs))
    try:
        asyncs = [pool.apply_async(f, a) for f, a in jobs]
        out = [r.get(timeout=600) for r in asyncs]
    finally:
        pool.close()
        pool.join()  # reaped, so their CPU time counts as this process's (Quiet)
    return out


# -- report --------------------------------------------------------------------------------


def summary(r: Dict[str, Any]) -> str:
    one, two, y, d = r["one_core"], r["two_cores"], r["yardstick"], r["descriptors"]
    lines = ["", "## Encoder speed: placedb (release) vs Python onnxruntime, ViT-S/14 224x224", "",
             f"Alternating rounds (1 thread: {len(one['rounds'])} rounds of {r['n']} images; 2 threads: "
             f"{len(two['rounds'])} rounds of {r['duration']:.0f} s); medians over rounds, ratio = the median of "
             "the per-round ratios.", "",
             "| measure | placedb | onnxruntime (Python) | ratio |", "|---|---|---|---|"]  # fmt: skip
    lines.append(f"| ms per image, 1 thread, encoder busy back to back (2 clients in flight; server metric) vs "
                 f"back-to-back runs | {one['pipelined_server_ms_per_image']:.1f} | {one['ort_ms_mean']:.1f} | "
                 f"{one['ratio_pipelined']:.2f} |")  # fmt: skip
    g = one["ort_gap_ms_mean"]
    lines.append(f"| ms per image, 1 thread, one query at a time (server metric) vs runs 5 ms apart | "
                 f"{one['query_server_ms_per_image']:.1f} | {g:.1f} | {one['ratio_query']:.2f} |")  # fmt: skip
    lines.append(f"| ms per image, 1 thread, one query at a time (Timing.encode_ms p50) vs runs 5 ms apart (p50) | "
                 f"{one['query_timing_encode_ms_p50']:.1f} | {one['ort_gap_ms_p50']:.1f} | {one['ratio_timing']:.2f} |")  # fmt: skip
    lines.append(f"| ms per image, 1 thread, one AddPlaces of 1 image at a time (server metric) vs runs 5 ms apart | "
                 f"{one['add_server_ms_per_image']:.1f} | {g:.1f} | {one['ratio_add']:.2f} |")  # fmt: skip
    lines.append(f"| images/s, 2 threads: 2 clients vs two 1-thread processes | {two['query_2_clients_images_per_s']:.1f} | "
                 f"{two['ort_pair_images_per_s']:.1f} | {two['ratio_2_clients']:.2f} |")  # fmt: skip
    q4 = two["query_4_clients"]
    op = two["ort_pair_after"]["images_per_s"]
    lines.append(f"| images/s, 2 threads: 4 clients (p50 latency {q4['client_ms_p50']:.0f} ms) | {q4['images_per_s']:.1f} | "
                 f"{op:.1f} | {op / q4['images_per_s']:.2f} |")  # fmt: skip
    b8 = two["add_batch_8"]
    lines.append(f"| images/s, 2 threads: AddPlaces batches of 8 (one client) | {b8['images_per_s']:.1f} | {op:.1f} | "
                 f"{op / b8['images_per_s']:.2f} |")  # fmt: skip
    q1 = two["query_1_clients"]
    lines.append(f"| ms per image, 1 client, --encode-threads 2 (Timing.encode_ms p50) | {q1['timing_encode_ms_p50']:.1f} | "
                 f"{y['threads_2']['per_image_ms_p50']:.1f} (1 image on 2 intra-op threads) | — |")  # fmt: skip
    if "threads_2_batch_8" in y:
        lines.append(f"| images/s, onnxruntime batch 8 in one session.run, 2 threads | — | "
                     f"{y['threads_2_batch_8']['images_per_s']:.1f} | — |")  # fmt: skip
    lines += ["", "ratio: placedb time / onnxruntime time (per image), or onnxruntime rate / placedb rate "
              "(images/s): 1.10 = placedb 10 % slower. placedb's figure includes PNG decode, resize, normalise, "
              "pooling and patch features; onnxruntime's is session.run alone on a ready tensor."]  # fmt: skip
    lines += ["", f"## Descriptor queries ({d['places']} places, 384-d, k 10, one client) under image load", "",
              "| configuration | desc. p50 (ms) | desc. p99 (ms) | server p99 (ms) | desc. q/s | image q/s | "
              "RESOURCE_EXHAUSTED | other errors |", "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for x in d["runs"]:
        lines.append(f"| {x['config']} | {x['descriptor_client_ms_p50']:.2f} | {x['descriptor_client_ms_p99']:.2f} | "
                     f"{x['descriptor_server_ms_p99']:.2f} | {x['descriptor_qps']:.0f} | {x['image_per_s']:.1f} | "
                     f"{x['image_busy']} | {x['image_other_errors'] + sum(x['descriptor_errors'].values())} |")  # fmt: skip
    ms = _measurements(r)
    dirty = [f"{k} ({100 * v['foreign_cpu_share']:.0f} %)" for k, v in ms if not v.get("clean", True)]
    worst = max((v.get("foreign_cpu_share", 0.0) for _, v in ms), default=0.0)
    steal = max((v.get("steal_share", 0.0) for _, v in ms), default=0.0)
    lines += ["", f"Other processes used at most {100 * worst:.1f} % of the CPUs during a kept measurement "
              f"(hypervisor steal at most {100 * steal:.1f} %)." + ("" if not dirty else
              " Never measured alone (foreign share): " + ", ".join(dirty))]  # fmt: skip
    return "\n".join(lines) + "\n"


def _measurements(r: Dict[str, Any]) -> List[Tuple[str, Dict[str, Any]]]:
    out = []
    for phase in ("one_core", "two_cores", "yardstick"):
        for k, v in r.get(phase, {}).items():
            if isinstance(v, dict) and "clean" in v:
                out.append((f"{phase}.{k}", v))
        for i, v in enumerate(r.get(phase, {}).get("rounds", [])):
            out.append((f"{phase}.rounds[{i}]", v))
    for v in r.get("descriptors", {}).get("runs", []):
        out.append((f"descriptors[{v['config']}]", v))
    return out
