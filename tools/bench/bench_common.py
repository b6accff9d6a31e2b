"""What the FAISS benchmarks share (``faiss_vs_placedb.py``, ``ann_vs_faiss.py``,
``ann_ab.py``): the seeded data sets, the watch on other processes that would disturb a
timing, a placedb server started on port 0 with a data directory of its own, and
percentiles and machine notes for the reports.
"""

from __future__ import annotations

import os
import platform
import shutil
import signal
import subprocess
import tempfile
import threading
import time
from typing import Dict, List, Tuple

import numpy as np

import faiss  # noqa: E402  (after numpy, as FAISS expects)
import placedb

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".."))
HEAVY_F = ["rustc", "bench_server.py", "bench-encoder", "make_photo_eval"]  # pgrep -f
HEAVY_X = ["cargo"]  # pgrep -x (the process name; -f would match unrelated command lines)
CLK = os.sysconf("SC_CLK_TCK")


# -- data ----------------------------------------------------------------------------


def normalise(x: np.ndarray) -> np.ndarray:
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    return x


def make_clustered(n: int, nq: int, dim: int, clusters: int, spread: float, seed: int):
    """Descriptors that cluster like an encoder's: `clusters` centres uniform on the
    sphere, cluster sizes log-normal (some places seen often, most a few times), each
    vector = centre + Gaussian noise of norm ~ spread x U(0.7, 1.3) (per cluster),
    L2-normalised. Queries: fresh points drawn the same way (re-observations of known
    places, never a stored vector)."""
    rng = np.random.default_rng(seed)
    centres = normalise(rng.standard_normal((clusters, dim), dtype=np.float32))
    w = rng.lognormal(0.0, 1.0, clusters)
    w /= w.sum()
    r = (spread * rng.uniform(0.7, 1.3, clusters)).astype(np.float32)

    def draw(m: int) -> np.ndarray:
        c = rng.choice(clusters, m, p=w)
        noise = rng.standard_normal((m, dim), dtype=np.float32) / np.float32(np.sqrt(dim))
        return normalise(centres[c] + r[c, None] * noise)

    return draw(n), draw(nq)


def make_random(n: int, nq: int, dim: int, seed: int):
    rng = np.random.default_rng(seed)
    return (normalise(rng.standard_normal((n, dim), dtype=np.float32)),
            normalise(rng.standard_normal((nq, dim), dtype=np.float32)))


def exact_topk(x: np.ndarray, q: np.ndarray, k: int) -> Tuple[np.ndarray, np.ndarray]:
    """float64 ground truth: (ids [nq, k] best first, scores [nq, n] as float64 cos)."""
    x64 = x.astype(np.float64)
    s = q.astype(np.float64) @ x64.T
    ids = np.argsort(-s, axis=1, kind="stable")[:, :k]
    return ids, s


# -- machine state ---------------------------------------------------------------------


def heavy_running() -> List[str]:
    me = {os.getpid(), os.getppid()}
    found = []
    for flag, pats in (("-f", HEAVY_F), ("-x", HEAVY_X)):
        for p in pats:
            out = subprocess.run(["pgrep", flag, p], capture_output=True, text=True).stdout.split()
            pids = [int(x) for x in out if int(x) not in me]
            if pids:
                found.append(f"{p} (pid {','.join(map(str, pids[:4]))})")
    return found


def others_cpu(our_pids: List[int], secs: float) -> float:
    """Cores used by processes other than ours over the next `secs` seconds."""
    with CpuWatch(our_pids) as cw:
        time.sleep(secs)
    return cw.others_cores


def wait_quiet(what: str, max_s: float, our_pids: List[int], idle_cores: float,
               poll_s: float = 20.0, log=print) -> Tuple[float, bool]:
    """Waits (polling every `poll_s`, at most `max_s`) until no compiler or other
    benchmark runs (pgrep) and processes other than ours use at most `idle_cores` over
    3 s; returns (seconds waited, quiet)."""
    t0 = time.monotonic()
    said = ""

    def busy() -> str:
        h = heavy_running()
        if h:
            return "; ".join(h) + " running"
        c = others_cpu(our_pids, 3.0)
        return f"other processes use {c:.2f} cores" if c > idle_cores else ""

    b = busy()
    while b and time.monotonic() - t0 < max_s:
        if b.split(" (")[0] != said.split(" (")[0]:
            log(f"  [{what}] waiting: {b}")
            said = b
        time.sleep(poll_s)
        b = busy()
    waited = time.monotonic() - t0
    if said or b:
        state = "quiet now" if not b else f"STILL BUSY, timing anyway: {b}"
        log(f"  [{what}] waited {waited:.0f} s; {state}")
    return waited, not b


def cpu_busy_jiffies() -> int:
    with open("/proc/stat") as f:
        v = [int(x) for x in f.readline().split()[1:]]
    # user nice system idle iowait irq softirq steal ...
    return v[0] + v[1] + v[2] + v[5] + v[6] + v[7]


def proc_jiffies(pid: int) -> int:
    try:
        with open(f"/proc/{pid}/stat") as f:
            rest = f.read().rsplit(")", 1)[1].split()
        return int(rest[11]) + int(rest[12])  # utime stime (all threads)
    except OSError:
        return 0


class CpuWatch:
    """CPU used by processes other than ours (this script + the servers) during a block,
    in cores (0.0 = nothing else ran)."""

    def __init__(self, our_pids: List[int]):
        self.pids = our_pids

    def __enter__(self):
        self.t0 = time.monotonic()
        self.busy0 = cpu_busy_jiffies()
        self.ours0 = sum(proc_jiffies(p) for p in self.pids)
        return self

    def __exit__(self, *exc):
        dt = time.monotonic() - self.t0
        busy = cpu_busy_jiffies() - self.busy0
        ours = sum(proc_jiffies(p) for p in self.pids) - self.ours0
        self.others_cores = max(0, busy - ours) / CLK / max(dt, 1e-9)
        self.ours_cores = ours / CLK / max(dt, 1e-9)


# -- servers ---------------------------------------------------------------------------


class Server:
    def __init__(self, label: str, binary: str, workdir: str, env: Dict[str, str]):
        self.label, self.binary, self.env = label, binary, env
        self.data = tempfile.mkdtemp(prefix=f"data-{label}-", dir=workdir)
        self.log = open(os.path.join(workdir, f"server-{label}.log"), "w")
        self.proc = subprocess.Popen(
            [binary, "serve", "--data-dir", self.data, "--grpc-addr", "127.0.0.1:0", "--http-addr", "127.0.0.1:0"],
            stdout=subprocess.PIPE, stderr=self.log, text=True, env={**os.environ, **env},
        )
        self.addr = None
        deadline = time.monotonic() + 60
        assert self.proc.stdout is not None
        while time.monotonic() < deadline:
            line = self.proc.stdout.readline()
            if not line:
                break
            if line.startswith("grpc listening on "):
                self.addr = line.split("grpc listening on ", 1)[1].strip()
                break
        if self.addr is None:
            self.stop()
            raise SystemExit(f"{binary}: no 'grpc listening on' line (see {self.log.name})")
        threading.Thread(target=self._drain, daemon=True).start()
        self.client = placedb.Client(self.addr, timeout=120)
        self.client.wait_ready(30)

    def _drain(self):
        assert self.proc.stdout is not None
        for _ in self.proc.stdout:
            pass

    def stop(self):
        try:
            if getattr(self, "client", None):
                self.client.close()
        except Exception:
            pass
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.log.close()
        shutil.rmtree(self.data, ignore_errors=True)


def load_map(srv: Server, name: str, x: np.ndarray, batch: int):
    srv.client.create_map(name, channels={"g": (x.shape[1], "cosine")})
    for s in range(0, len(x), batch):
        places = [placedb.Place(robot="r0", session="s0", stamp_ns=i + 1, id=i + 1, globals={"g": x[i]})
                  for i in range(s, min(s + batch, len(x)))]
        srv.client.add_places(name, places)


def pct(v: List[float], p: float) -> float:
    return float(np.percentile(np.asarray(v), p)) if v else float("nan")


def machine_notes() -> str:
    cpu = ""
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    nproc = subprocess.run(["nproc"], capture_output=True, text=True).stdout.strip()
    flags = open("/proc/cpuinfo").read()
    simd = [x for x in ("avx2", "avx512f", "avx512_fp16", "avx512_bf16", "f16c") if f" {x}" in flags]
    return (f"machine: {cpu}, nproc {nproc}, {' '.join(simd)}; {platform.platform()}; python {platform.python_version()}; "
            f"faiss {faiss.__version__} (pip faiss-cpu), numpy {np.__version__}; "
            f"FAISS max threads {faiss.omp_get_max_threads()}")
