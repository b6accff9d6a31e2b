"""placedb through its real server, on one case (kept apart so the references run without it).

Per case: a new map with one tiny global channel ``g`` (4-d L2; every place gets a seeded
random descriptor, which nothing here queries) and a ClosureConfig with the run's drift
model, anchored on the case's first robot; the places with their odometry-frame poses, in
each robot's keyframe order; then the closures with AddClosures in a seeded shuffled order,
``batch`` a call, each call timed; then the states (ListClosures, through
``Client.all_closures``, the latest seq of each closure winning) and GetAlignment for every
robot but the anchor, globally and near the places ``references.near_places`` names.

Truth for a near-place alignment T (trajectory frame -> map frame) at place p: the pose it
implies, T @ P_odo(p), against p's true pose in the anchor's frame, inv(W_anchor0) W_p, the
same error ``references.local_errors`` measures for GNC's estimate of p.
"""

from __future__ import annotations

import subprocess
import time
from pathlib import Path

import numpy as np

import lie
import references as ref


def start_server(binary: Path, data_dir: Path, log: Path) -> tuple:
    """``placedb serve`` on port 0; its gRPC address from its start-up lines (as
    tools/lidar/bench.py)."""
    proc = subprocess.Popen(
        [str(binary), "serve", "--data-dir", str(data_dir), "--grpc-addr", "127.0.0.1:0",
         "--http-addr", "127.0.0.1:0"], stdout=subprocess.PIPE, stderr=open(log, "wb"), text=True)
    grpc = None
    deadline = time.time() + 60
    while grpc is None and time.time() < deadline:
        line = proc.stdout.readline()
        if not line:
            raise SystemExit(f"the server exited; see {log}")
        if "grpc listening on" in line:
            grpc = line.rsplit(" ", 1)[-1].strip()
    if grpc is None:
        proc.terminate()
        raise SystemExit(f"the server did not start; see {log}")
    return proc, grpc


def _alignment_metrics(a, T_true: np.ndarray, odo_p=None, true_p=None) -> dict:
    out = dict(state=a.state, closures=int(a.closures))
    if a.transform is None:
        return out
    T = np.asarray(a.transform)
    if odo_p is None:
        out.update(rot_deg=float(lie.rot_err_deg(T, T_true)), trans_m=float(lie.trans_err(T, T_true)))
    else:  # the pose it implies at the place
        out.update(rot_deg=float(lie.rot_err_deg(T @ odo_p, true_p)), trans_m=float(lie.trans_err(T @ odo_p, true_p)))
    out["transform"] = T.tolist()
    if a.covariance is not None:
        S = np.asarray(a.covariance)
        try:
            # The server's covariances are right perturbations (verify/src/pcm.rs, Uncertain);
            # the left one is kept in case the alignment's are not.
            out["nees"] = lie.nees(T, T_true, S, "right")
            out["nees_left"] = lie.nees(T, T_true, S, "left")
            out["nees_ok"] = bool(out["nees"] < lie.CHI2_6[0.95])
        except np.linalg.LinAlgError:
            out["nees"] = None
    return out


def run_case(client, case, drift, map_name: str, batch: int = 50, seed: int = 0,
             fixed_drift: bool = False, confidence: float = 0.99) -> dict:
    import placedb

    cfg = placedb.ClosureConfig(rotation_drift_rad=float(drift[0]), translation_drift_m=float(drift[1]),
                                confidence=confidence, anchor_robot=case.robots[0], fixed_drift=fixed_drift)
    client.create_map(map_name, {"g": (4, "l2")}, closures=cfg)
    rng = np.random.default_rng([seed, 4])
    pose7 = lie.pose7(case.odo)
    ids = np.zeros(case.n_places, dtype=np.int64)
    t0 = time.perf_counter()
    for r, name in enumerate(case.robots):
        rows = case.rows_of(r)
        for s in range(0, len(rows), 500):
            chunk = rows[s:s + 500]
            places = [placedb.Place(robot=name, session="", stamp_ns=int(case.stamp_ns[p]),
                                    pose=tuple(float(v) for v in pose7[p]),
                                    globals={"g": rng.normal(size=4).astype(np.float32)}) for p in chunk]
            ids[chunk] = client.add_places(map_name, places)
    places_s = time.perf_counter() - t0

    order = np.random.default_rng([seed, 5]).permutation(len(case.cl_from))
    cid = np.zeros(len(order), dtype=np.int64)
    first_state = [""] * len(order)
    call_s = []
    for s in range(0, len(order), batch):
        chunk = order[s:s + batch]
        cls = [placedb.Closure(from_place=int(ids[case.cl_from[c]]), to_place=int(ids[case.cl_to[c]]),
                               transform=case.cl_T[c], covariance=case.cl_cov[c], inliers=0, source="bench")
               for c in chunk]
        t = time.perf_counter()
        got = client.add_closures(map_name, cls)
        call_s.append(time.perf_counter() - t)
        for c, (i, st) in zip(chunk, got):
            cid[c], first_state[c] = i, st
    t = time.perf_counter()
    latest: dict = {}
    for c in client.all_closures(map_name):
        if c.id not in latest or c.seq >= latest[c.id][0]:
            latest[c.id] = (c.seq, c.state, c.reason)
    list_s = time.perf_counter() - t
    state = np.array([latest.get(int(i), (0, "missing", ""))[1] for i in cid])
    accepted = state == "accepted"

    align, local = [], {}
    W0 = lie.inv(case.true[case.rows_of(0)[0]])
    t = time.perf_counter()
    for r in range(1, len(case.robots)):
        a = client.alignment(map_name, case.robots[r])
        align.append(dict(robot=case.robots[r], **_alignment_metrics(a, case.align_true[r])))
    for p in ref.near_places(case):
        r = case.place_robot[p]
        a = client.alignment(map_name, case.robots[r], near_place=int(ids[p]))
        true_p = W0 @ case.true[p]
        local[int(p)] = dict(robot=case.robots[r], **_alignment_metrics(a, true_p @ lie.inv(case.odo[p]), case.odo[p], true_p))
    align_s = time.perf_counter() - t
    states, counts = np.unique(state, return_counts=True)
    return dict(ref.scores(case, accepted), seconds=float(sum(call_s)), accepted_mask=accepted,
                add_calls=len(call_s), add_call_ms_median=1e3 * float(np.median(call_s)) if call_s else 0.0,
                add_call_ms_max=1e3 * float(max(call_s)) if call_s else 0.0, places_s=places_s, list_s=list_s,
                alignment_s=align_s, states=dict(zip(states.tolist(), counts.tolist())),
                states_at_add={k: first_state.count(k) for k in set(first_state)},
                rejected_true_reasons=sorted({latest[int(cid[c])][2] for c in np.flatnonzero(case.cl_true & ~accepted)
                                              if int(cid[c]) in latest})[:10],
                align=align, local=local)
