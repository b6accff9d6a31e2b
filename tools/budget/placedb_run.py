"""The keyframes of keyframes.py through the real server's ``Localize`` streams, one per
robot (docs/budget.md), with or without a bandwidth budget.

Per run: a new map (a 256-d cosine channel ``g``, LiDAR locals 32-d at 3-d keypoints,
RANSAC defaults, ``closures`` so verified hits become closures, and ``budget`` or not);
per robot a sender thread that sends its keyframes at their scheduled times (with the
budget: ``locals_deferred``, no features) and a reader thread that answers every
``wanted`` push with the robot's own kept features; a WatchClosures stream that times
every closure change. The raw generated stubs are used (protoc on the repository's proto
into a temporary directory), not the Python client.
"""

from __future__ import annotations

import queue
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np

import references as ref

REPO = Path(__file__).resolve().parents[2]
_CLOSE = object()


def stubs():
    """placedb_pb2 and placedb_pb2_grpc generated now from proto/placedb/v1/placedb.proto
    (copied flat so the modules do not clash with an installed ``placedb`` package)."""
    from grpc_tools import protoc
    out = Path(tempfile.mkdtemp(prefix="budget-pb-"))
    (out / "placedb.proto").write_bytes((REPO / "proto/placedb/v1/placedb.proto").read_bytes())
    if protoc.main(["protoc", f"-I{out}", f"--python_out={out}", f"--grpc_python_out={out}", str(out / "placedb.proto")]):
        raise SystemExit("protoc failed on proto/placedb/v1/placedb.proto")
    sys.path.insert(0, str(out))
    import placedb_pb2
    import placedb_pb2_grpc
    return placedb_pb2, placedb_pb2_grpc


def start_server(binary: Path, data_dir: Path, log: Path) -> tuple:
    """``placedb serve`` on ports 0; (process, gRPC address, HTTP address) from its start-up lines."""
    proc = subprocess.Popen([str(binary), "serve", "--data-dir", str(data_dir), "--grpc-addr", "127.0.0.1:0",
                             "--http-addr", "127.0.0.1:0"], stdout=subprocess.PIPE, stderr=open(log, "wb"), text=True)
    addr = {}
    deadline = time.time() + 60
    while len(addr) < 2 and time.time() < deadline:
        line = proc.stdout.readline()
        if not line:
            raise SystemExit(f"the server exited; see {log}")
        for kind in ("grpc", "http"):
            if f"{kind} listening on" in line:
                addr[kind] = line.rsplit(" ", 1)[-1].strip()
    if len(addr) < 2:
        proc.terminate()
        raise SystemExit(f"the server did not start; see {log}")
    return proc, addr["grpc"], addr["http"]


def metrics(http: str, map_name: str) -> dict:
    """This map's lines of /metrics (and the budget's / locals' map-less ones): {line key: value}."""
    with urllib.request.urlopen(f"http://{http}/metrics", timeout=10) as r:
        text = r.read().decode()
    out = {}
    for line in text.splitlines():
        if line.startswith("#") or " " not in line:
            continue
        key, val = line.rsplit(" ", 1)
        if f'map="{map_name}"' in key or (("budget" in key or "locals" in key) and "map=" not in key):
            try:
                out[key] = float(val)
            except ValueError:
                pass
    return out


def _pose(pb, T: np.ndarray):
    import lie
    x, y, z, qw, qx, qy, qz = (float(v) for v in lie.pose7(T[None])[0])
    return pb.Pose(x=x, y=y, z=z, qw=qw, qx=qx, qy=qy, qz=qz)


def _lidar(pb, kf, i: int):
    return pb.LocalFeatures(keypoints=kf.keypoints[i].ravel().tolist(), descriptors=kf.descriptors[i].ravel().tolist())


def create_map(pb, stub, name: str, budget: dict | None, threshold: float, min_matches: int, drift: tuple) -> None:
    schema = pb.MapSchema(
        channels=[pb.DescriptorChannel(name="g", dim=kf_dims()[0], metric=pb.METRIC_COSINE)],
        lidar=pb.LocalSchema(descriptor_dim=kf_dims()[1], keypoint_dim=3),
        defaults=pb.RerankDefaults(threshold=threshold, min_matches_lidar=min_matches, scoring_ransac=pb.SCORING_COUNT),
        closures=pb.ClosureConfig(rotation_drift_rad=drift[0], translation_drift_m=drift[1], anchor_robot_id="r0"))
    if budget is not None:
        schema.budget.CopyFrom(pb.BandwidthBudget(**budget))
    stub.CreateMap(pb.CreateMapRequest(name=name, schema=schema))


def kf_dims() -> tuple:
    import keyframes
    return keyframes.GLOBAL_DIM, keyframes.LOCAL_DIM


class Robot:
    """One robot's Localize stream: a sender (keyframes on schedule) and a reader."""

    def __init__(self, pb, stub, kf, r: int, rows: np.ndarray, send_t: np.ndarray, map_name: str, deferred: bool,
                 k: int, shared: dict):
        self.pb, self.kf, self.r, self.rows, self.send_t = pb, kf, r, rows, send_t
        self.deferred, self.shared, self.map = deferred, shared, map_name
        self.q: queue.Queue = queue.Queue()
        self.fifo: list = []  # what each direct answer answers, in order
        self.lock = threading.Lock()
        self.query = pb.QueryRequest(map=map_name, channel="g", k=k, candidates=k, rerank=pb.RERANK_RANSAC,
                                     modality=pb.MODALITY_LIDAR, seed=1)
        self.bytes = {"global": 0, "local": 0, "other": 0}
        self.log = {"acks": [], "verified": [], "wanted": [], "uploads": 0, "refused": [], "locals_acks": 0,
                    "errors": [], "unknown_wanted": []}
        self.call = stub.Localize(self._requests())
        self.reader = threading.Thread(target=self._read, daemon=True)
        self.sender = threading.Thread(target=self._send, daemon=True)

    def _requests(self):
        while True:
            item = self.q.get()
            if item is _CLOSE:
                return
            yield item

    def _put(self, req, what) -> None:
        total = req.ByteSize()
        glob = loc = 0
        if req.HasField("keyframe"):
            glob = self.pb.Place(global_descriptors=req.keyframe.global_descriptors).ByteSize()
            loc = self.pb.Place(vision=req.keyframe.vision, lidar=req.keyframe.lidar).ByteSize() if \
                (req.keyframe.HasField("lidar") or req.keyframe.HasField("vision")) else 0
        loc += sum(pl.ByteSize() for pl in req.locals)
        self.bytes["global"] += glob
        self.bytes["local"] += loc
        self.bytes["other"] += total - glob - loc
        with self.lock:
            self.fifo.append(what)
            self.q.put(req)

    def _send(self) -> None:
        pb, kf = self.pb, self.kf
        t0 = self.shared["t0"]
        for i in self.rows:
            place = pb.Place(robot_id=kf.robots[self.r], session_id="s", stamp_ns=int(kf.stamp_ns[i]),
                             pose=_pose(pb, kf.odo[i]), locals_deferred=self.deferred)
            place.global_descriptors["g"].values.extend(kf.globals[i].tolist())
            if not self.deferred:
                place.lidar.CopyFrom(_lidar(pb, kf, i))
            delay = t0 + self.send_t[i] - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            self._put(pb.LocalizeRequest(keyframe=place, query=self.query, add=True),
                      ("kf", int(i), time.perf_counter() - t0))

    def _read(self) -> None:
        t0 = self.shared["t0"]
        try:
            for resp in self.call:
                now = time.perf_counter() - t0
                if resp.wanted:
                    self._answer(resp, now)
                elif resp.for_place and resp.place_id == 0:  # verified, after the uploads it needed
                    self.log["verified"].append((now, resp.for_place, _hits(resp), _closures(resp)))
                else:
                    with self.lock:
                        what = self.fifo.pop(0)
                    if resp.HasField("refused"):
                        self.log["refused"].append((now, what, resp.refused.code, resp.refused.message))
                    elif what[0] == "kf":
                        with self.shared["lock"]:
                            self.shared["row_of"][resp.place_id] = what[1]
                        self.log["acks"].append((now, what[1], what[2], resp.place_id, resp.for_place, _hits(resp),
                                                 _closures(resp)))
                    else:
                        self.log["locals_acks"] += 1
        except Exception as e:  # noqa: BLE001 - a stream error is a result to report
            self.log["errors"].append(f"{type(e).__name__}: {getattr(e, 'details', lambda: e)()}")

    def _answer(self, resp, now: float) -> None:
        pb = self.pb
        locals_ = []
        for w in resp.wanted:
            with self.shared["lock"]:
                row = self.shared["row_of"].get(w.place_id)
            if row is None or self.kf.robot[row] != self.r:
                self.log["unknown_wanted"].append(int(w.place_id))
                continue
            locals_.append(pb.PlaceLocals(place_id=w.place_id, lidar=_lidar(pb, self.kf, row)))
        self.log["wanted"].append((now, [(int(w.place_id), int(w.modality)) for w in resp.wanted]))
        if locals_:
            self.log["uploads"] += len(locals_)
            self._put(pb.LocalizeRequest(locals=locals_), ("locals", [int(p.place_id) for p in locals_], now))

    def close(self, wait_s: float = 30.0) -> None:
        self.q.put(_CLOSE)
        self.reader.join(wait_s)
        if self.reader.is_alive():
            self.call.cancel()
            self.log["errors"].append("stream not ended by the server after half-close; cancelled")
            self.reader.join(5)


def _hits(resp) -> list:
    return [(int(h.place_id), float(h.global_distance), bool(h.is_match), int(h.inliers_lidar),
             list(h.rigid_transform), h.note) for h in resp.hits]


def _closures(resp) -> list:
    return [(int(c.id), int(c.from_place), int(c.to_place), int(c.state)) for c in resp.closures]


def watch_closures(pb, stub, map_name: str, shared: dict, events: list):
    call = stub.WatchClosures(pb.WatchClosuresRequest(map=map_name, after_seq=0))

    def loop():
        try:
            for ev in call:
                c = ev.closure
                events.append((time.perf_counter() - shared["t0"], int(c.id), int(c.from_place), int(c.to_place),
                               int(c.state), list(c.transform)))
        except Exception:  # noqa: BLE001 - cancelled at the end
            pass
    th = threading.Thread(target=loop, daemon=True)
    th.start()
    return call, th


def list_closures(pb, stub, map_name: str) -> list:
    out, after = [], 0
    while True:
        page = stub.ListClosures(pb.ListClosuresRequest(map=map_name, after_seq=after, limit=1000)).closures
        out += page
        if len(page) < 1000:
            return out
        after = page[-1].seq


def run(pb, pb_grpc, grpc_addr: str, http: str, kf, send_t: np.ndarray, map_name: str, budget: dict | None,
        k: int = 5, threshold: float = 12.0, min_matches: int = 10, drain_s: float = 3.0,
        answer_wait_s: float = 1800.0) -> dict:
    """One run: every robot's keyframes on schedule, then ``drain_s`` for the last
    uploads, then the streams half-closed. Returns the raw logs and the counters."""
    import grpc
    import world
    chan = grpc.insecure_channel(grpc_addr, options=[("grpc.max_receive_message_length", 64 << 20)])
    stub = pb_grpc.PlaceDbStub(chan)
    drift = (float(world.STEP_ROT[2] / np.sqrt(world.STEP_M)), float(world.STEP_TRANS / np.sqrt(world.STEP_M)))
    create_map(pb, stub, map_name, budget, threshold, min_matches, drift)
    shared = {"t0": time.perf_counter() + 1.0, "lock": threading.Lock(), "row_of": {}}
    events: list = []
    wcall, wth = watch_closures(pb, stub, map_name, shared, events)
    robots = [Robot(pb, stub, kf, r, kf.rows_of(r), send_t, map_name, budget is not None, k, shared)
              for r in range(len(kf.robots))]
    for rb in robots:
        rb.reader.start()
        rb.sender.start()
    for rb in robots:
        rb.sender.join()
    last = time.perf_counter() - shared["t0"]
    # Every keyframe answered first (a slow server falls behind the schedule), then the drain.
    deadline = time.perf_counter() + answer_wait_s
    while any(rb.fifo for rb in robots) and time.perf_counter() < deadline and all(rb.reader.is_alive() for rb in robots):
        time.sleep(0.2)
    answered = time.perf_counter() - shared["t0"]
    time.sleep(drain_s)
    for rb in robots:
        rb.close()
    end = time.perf_counter() - shared["t0"]
    closures = list_closures(pb, stub, map_name)
    time.sleep(0.5)
    wcall.cancel()
    m = metrics(http, map_name)
    chan.close()
    return dict(map=map_name, budget=budget, row_of=dict(shared["row_of"]), last_send_s=last, end_s=end,
                answered_s=answered,
                robots=[dict(r=rb.r, bytes=rb.bytes, **rb.log) for rb in robots], events=events,
                closures=[(int(c.id), int(c.from_place), int(c.to_place), int(c.state), list(c.transform))
                          for c in closures], metrics=m)


def analyse(kf, out: dict, periods: int, period_s: float, pb) -> dict:
    """Verified pairs (true per the world), candidates, accepted closures (true: the
    world's pair and the transform within 1 m / 3°), when the robots were joined, bytes."""
    import lie
    row_of = out["row_of"]
    budget = out["budget"] is not None
    cands, verified, late = [], [], 0
    for rb in out["robots"]:
        for now, i, sent, pid, for_place, hits, _ in rb["acks"]:
            for h in hits:
                j = row_of.get(h[0])
                if j is not None:
                    cands.append((sent, i, j, h[1]))
                    if not budget:  # verified at once: timed by the schedule, not the server's lag
                        verified.append((sent, i, j, h[2], h[3], h[1]))
        for now, for_place, hits, _ in rb["verified"]:
            i = row_of.get(for_place)
            for h in hits:
                j = row_of.get(h[0])
                if i is None or j is None:
                    continue
                if now > (periods + 1) * period_s:  # the references stop after `periods` selections
                    late += 1
                    continue
                verified.append((now, i, j, h[2], h[3], h[1]))
    truth = np.array([kf.is_true(i, j) for _, i, j, _, _, _ in verified], dtype=bool)
    match = np.array([v[3] for v in verified], dtype=bool)
    accepted, acc_true = [], 0
    for cid, f, t, state, T in out["closures"]:
        if state != pb.CLOSURE_ACCEPTED or f not in row_of or t not in row_of:
            continue
        a, b = row_of[f], row_of[t]
        Tm, Tt = np.array(T).reshape(4, 4), lie.inv(kf.true[b]) @ kf.true[a]
        ok = kf.is_true(a, b) and lie.rot_err_deg(Tm, Tt) < 3 and lie.trans_err(Tm, Tt) < 1.0
        accepted.append((a, b, bool(ok)))
        acc_true += ok
    # When were all robots joined by accepted closures? Replay the closure events, each
    # timed by the schedule of the newest keyframe answered before it (a server that falls
    # behind the schedule is not charged its lag twice).
    acks = sorted((a[0], a[2]) for rb in out["robots"] for a in rb["acks"])
    ack_now, ack_sent = np.array([a[0] for a in acks]), np.maximum.accumulate([a[1] for a in acks])
    state, joined_at = {}, None
    for now, cid, f, t, st, _ in sorted(out["events"]):
        k = np.searchsorted(ack_now, now, side="right") - 1
        now = min(now, float(ack_sent[k])) if k >= 0 else now
        state[cid] = (f, t, st)
        comps = ref.Components(len(kf.robots), 1)
        for f2, t2, s2 in state.values():
            if s2 == pb.CLOSURE_ACCEPTED and f2 in row_of and t2 in row_of:
                comps.add(int(kf.robot[row_of[f2]]), int(kf.robot[row_of[t2]]))
        if comps.all_joined():
            joined_at = now
            break
    # ... and by verified true closures, period by period (the references' measure).
    comps1, conn1 = ref.Components(len(kf.robots), 1), None
    for (now, i, j, _, _, _), ok in sorted(zip(verified, truth)):
        if ok:
            comps1.add(int(kf.robot[i]), int(kf.robot[j]))
            if conn1 is None and comps1.all_joined():
                conn1 = int(np.floor(now / period_s)) + 1
    client = {p: sum(rb["bytes"][p] for rb in out["robots"]) for p in ("global", "local", "other")}
    server = {}
    for key, v in out["metrics"].items():
        if key.startswith("placedb_robot_bytes_received_total"):
            part = key.split('part="')[1].split('"')[0] if 'part="' in key else "?"
            server[part] = server.get(part, 0) + v
    pairs = {(i, j) for _, i, j, _, _, _ in verified}
    per = {}
    for (now, _, _, _, _, d), ok in zip(verified, truth):
        e = per.setdefault(int(np.floor(now / period_s)), [0, 0, []])
        e[0] += 1
        e[1] += int(ok)
        e[2].append(d)
    return dict(
        per_period=[(p, n, t, float(np.median(ds))) for p, (n, t, ds) in sorted(per.items())],
        answered_s=out["answered_s"], verified=len(verified), true=int(truth.sum()), per100=100.0 * truth.mean() if len(truth) else 0.0,
        match=int(match.sum()), match_agrees=float(np.mean(match == truth)) if len(truth) else None,
        late_verified=late, candidates=len(cands), pairs=sorted(pairs), true_pairs={p for p, ok in zip(
            [(i, j) for _, i, j, _, _, _ in verified], truth) if ok},
        accepted=len(accepted), accepted_true=int(acc_true), connected_accepted_s=joined_at,
        connected_accepted_period=None if joined_at is None else int(np.floor(joined_at / period_s)) + 1,
        connected1=conn1, bytes_client=client, bytes_client_total=sum(client.values()), bytes_server=server,
        bytes_server_total=sum(server.values()) if server else None,
        uploads=sum(rb["uploads"] for rb in out["robots"]), wanted=sum(len(rb["wanted"]) for rb in out["robots"]),
        refused=sum(len(rb["refused"]) for rb in out["robots"]), errors=[e for rb in out["robots"] for e in rb["errors"]],
        unknown_wanted=sum(len(rb["unknown_wanted"]) for rb in out["robots"]), cand_list=cands,
        last_send_s=out["last_send_s"], end_s=out["end_s"],
        budget_metrics={k: v for k, v in out["metrics"].items() if not k.startswith("placedb_robot_bytes")})
