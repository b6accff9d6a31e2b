"""The bandwidth budget (docs/budget.md) through ``BudgetSession``: against the real
server, and the session's ordering rules against a scripted stub server.

The real-server scenario (``revisit``): robot "a" stores place A (the place view of a
``scenes.scene``) and four unrelated decoys, all with their LiDAR features deferred;
robot "b" then stores B, the query view of the same scene, whose global descriptor is
A's plus noise. B's direct answer has the global top-k, A first, unverified; the server
then asks a for A's (and the decoys') features and b for B's, on their own streams, and
pushes b the verified result for B: A with the rigid transform T_TRUE. The map's budget
period is 0.2 s so that this takes well under a second; every wait is on an event with a
timeout, not a sleep.
"""

from __future__ import annotations

import concurrent.futures
import threading
import time
from typing import Any, Callable, Dict, Iterator, List, Optional, Tuple

import grpc
import numpy as np
import pytest
from conftest import Server
from scenes import T_TRUE, scene, unrelated_view

import placedb
from placedb import pb
from placedb._proto import placedb_pb2_grpc as pb_grpc

DIM = 4
LIDAR_DIM = 16
SECOND = 1_000_000_000
# A bound on a hung exchange, not a timing assertion (the period is 0.2 s).
WAIT_S = 30.0
BUDGET = placedb.BandwidthBudget(verifications_per_period=5, period_s=0.2)


def lidar_of(view: Any) -> Tuple[np.ndarray, np.ndarray]:
    return (view.keypoints, view.descriptors)


class Revisit:
    """The module docstring's scenario, on map ``name``."""

    def __init__(self, client: placedb.Client, name: str, **create: Any) -> None:
        rng = np.random.default_rng(23)
        self.scene = scene(rng, lidar_dim=LIDAR_DIM)
        self.g = rng.normal(size=DIM)
        client.create_map(name, channels={"g": (DIM, "l2")}, lidar=(LIDAR_DIM, 3), budget=BUDGET, **create)
        self.a = placedb.Place(robot="a", session="a1", stamp_ns=1 * SECOND, pose=(0.0, 0.0, 0.0),
                               globals={"g": self.g}, lidar=lidar_of(self.scene.place_lidar))  # fmt: skip
        self.decoys = [
            placedb.Place(robot="a", session="a1", stamp_ns=(2 + i) * SECOND, pose=(10.0 * (i + 1), 0.0, 0.0),
                          globals={"g": self.g + 3.0 + rng.normal(size=DIM)},
                          lidar=lidar_of(unrelated_view(rng, 40, 3, LIDAR_DIM)))  # fmt: skip
            for i in range(4)
        ]
        self.b = placedb.Place(robot="b", session="b1", stamp_ns=100 * SECOND, pose=(0.0, 0.0, 0.0),
                               globals={"g": self.g + 0.01 * rng.normal(size=DIM)},
                               lidar=lidar_of(self.scene.query_lidar))  # fmt: skip


def wait_for(what: str, ok: Callable[[], bool], timeout: float = WAIT_S) -> None:
    """Polls ``ok`` (a server-side state with no event to wait on) until it holds."""
    deadline = time.monotonic() + timeout
    while not ok():
        if time.monotonic() > deadline:
            pytest.fail(f"{what}: not within {timeout} s")
        time.sleep(0.02)


def verified_hit(s: placedb.BudgetSession, for_place: int, place_id: int) -> placedb.Hit:
    """The verified hit ``for_place`` -> ``place_id`` from the session's results (others,
    e.g. of the pairs with the decoys, are skipped: the server may push them apart)."""
    deadline = time.monotonic() + WAIT_S
    while True:
        r = s.next_result(timeout=max(0.0, deadline - time.monotonic()))
        if r is None:
            pytest.fail(f"no verified result {for_place} -> {place_id} within {WAIT_S} s; stats {s.stats}")
        assert r.place_id == 0 and r.for_place != 0, r
        hits = [h for h in r.hits if h.place_id == place_id]
        if r.for_place == for_place and hits:
            return hits[0]


def test_a_true_revisit_is_verified_after_the_server_asks_for_both_endpoints(
    server: Server, client: placedb.Client, map_name: str
) -> None:
    rv = Revisit(client, map_name)
    assert client.get_map(map_name).budget == BUDGET
    with client.budget_session(map_name, "a", k=5, threshold=10.0, seed=5) as sa, \
            client.budget_session(map_name, "b", k=5, threshold=10.0, seed=5) as sb:  # fmt: skip
        a_id = sa.send(rv.a).place_id
        decoy_ids = [sa.send(d).place_id for d in rv.decoys]
        assert a_id > 0 and len(set(decoy_ids + [a_id])) == 5
        # Deferred: stored with descriptors and pose only (a's own recent places are no
        # candidates of its keyframes, so nothing has asked for them yet).
        stored_a = client.get_place(map_name, a_id)
        assert stored_a.locals_deferred and stored_a.lidar is None
        assert stored_a.pose is not None and stored_a.globals["g"].shape == (DIM,)
        assert sa.stored == sorted([a_id] + decoy_ids)

        direct = sb.send(rv.b)
        b_id = direct.place_id
        assert b_id > 0 and direct.for_place == b_id, direct
        assert direct.hits and direct.hits[0].place_id == a_id, [h.place_id for h in direct.hits]
        assert all(h.rigid_transform is None and h.inliers_lidar == 0 for h in direct.hits), "not verified yet"

        hit = verified_hit(sb, b_id, a_id)
        assert hit.rigid_transform is not None and hit.inliers_lidar > 0 and hit.is_match, hit
        np.testing.assert_allclose(hit.rigid_transform[:3, 3], T_TRUE[:3, 3], atol=5e-2)
        np.testing.assert_allclose(hit.rigid_transform[:3, :3], T_TRUE[:3, :3], atol=1e-2)

        # The pair needed both endpoints: each robot was asked for its own place, and each
        # session answered from what its keyframe left with it.
        for s, own in ((sa, a_id), (sb, b_id)):
            # The server may push b the result before a's stream has carried a's ack.
            wait_for(f"the ack of {s.robot}'s upload", lambda: own not in s.stored)  # noqa: B023
            st = s.stats
            assert st.wanted >= 1 and st.uploads >= 1 and st.places_uploaded >= 1, st
            assert st.unanswered == 0 and st.local_bytes_sent > 0 and st.local_bytes_deferred > 0, st
            assert own not in s.stored
        assert sb.stats.places_uploaded == 1, "b has one place"
        assert sb.stats.verified >= 1 and sa.stats.verified == 0, "results go to the keyframe's robot"
        for pid, view in ((a_id, rv.scene.place_lidar), (b_id, rv.scene.query_lidar)):
            p = client.get_place(map_name, pid)
            assert not p.locals_deferred and p.lidar is not None, pid
            np.testing.assert_allclose(p.lidar.keypoints, view.keypoints)
            np.testing.assert_allclose(p.lidar.descriptors, view.descriptors, atol=1e-6)
        assert sa.anomalies == [] and sb.anomalies == []
    assert sa.stats.keyframes == 5 and sb.stats.keyframes == 1
    # The server counts the same encoded bytes (docs/budget.md, Counters): the uploads as
    # "local", its answers and pushes as "sent".
    status, stats = server.rest("GET", f"/v1/maps/{map_name}/stats")
    assert status == 200, stats
    for robot, s in (("a", sa), ("b", sb)):
        counted = stats["robot_bytes"][robot]
        assert counted["received_local"] == s.stats.local_bytes_sent, (robot, counted, s.stats)
        assert counted["sent"] == s.stats.bytes_received, (robot, counted, s.stats)
        assert counted["received_global"] > 0


def test_wanted_features_come_from_the_callback_and_results_with_closures_go_to_on_result(
    client: placedb.Client, map_name: str
) -> None:
    rv = Revisit(client, map_name, closures=placedb.ClosureConfig())
    asked: List[Tuple[int, str]] = []
    lidar_by_id: Dict[int, Tuple[np.ndarray, np.ndarray]] = {}

    def features(place_id: int, modality: str) -> Optional[Tuple[Any, Any]]:
        asked.append((place_id, modality))
        lidar = lidar_by_id.get(place_id)
        return None if lidar is None else (None, lidar)

    results: List[placedb.LocalizeResult] = []
    got = threading.Event()

    def on_result(r: placedb.LocalizeResult) -> None:
        results.append(r)
        if any(h.is_match for h in r.hits):
            got.set()

    with client.budget_session(map_name, "a", features=features, threshold=10.0, seed=5) as sa, \
            client.budget_session(map_name, "b", on_result=on_result, threshold=10.0, seed=5) as sb:  # fmt: skip
        for p in [rv.a] + rv.decoys:
            lidar_by_id[sa.send(p).place_id] = p.lidar  # type: ignore[assignment]
        a_id = min(lidar_by_id)
        assert sa.stored == [], "with a callback the session keeps nothing"
        b_id = sb.send(rv.b).place_id
        assert got.wait(WAIT_S), f"no verified match within {WAIT_S} s; b {sb.stats}, a {sa.stats}"
        assert sb.next_result(timeout=0) is None, "with on_result nothing is queued"
        matched = [(r.for_place, h.place_id) for r in results for h in r.hits if h.is_match]
        assert matched == [(b_id, a_id)], results
        # On a map that records closures the verified match is one, from the keyframe.
        [closure] = [c for r in results for c in r.closures]
        assert (closure.from_place, closure.to_place, closure.state) == (b_id, a_id, "pending"), closure
        assert [c.id for c in client.closures(map_name)] == [closure.id]
        assert (a_id, "lidar") in asked or (a_id, "both") in asked, asked
        assert {pid for pid, _ in asked} <= set(lidar_by_id), f"a was asked for another robot's place: {asked}"
        assert sa.callback_error is None and sb.callback_error is None
        p = client.get_place(map_name, a_id)
        assert not p.locals_deferred and p.lidar is not None


def test_an_upload_the_server_refuses_ends_the_session_with_its_error(client: placedb.Client, map_name: str) -> None:
    rv = Revisit(client, map_name)

    def wrong_dims(place_id: int, modality: str) -> Tuple[None, Tuple[np.ndarray, np.ndarray]]:
        return None, (np.zeros((2, 3)), np.ones((2, LIDAR_DIM + 1)))  # the schema's descriptors are 16-d

    with client.budget_session(map_name, "a", features=wrong_dims) as sa, client.budget_session(map_name, "b") as sb:
        a_id = sa.send(rv.a).place_id
        sb.send(rv.b)
        with pytest.raises(placedb.Error) as e:
            sa.next_result(timeout=WAIT_S)  # returns when the session ends, raising why
        assert e.value.code == "INVALID_ARGUMENT" and e.value.message.startswith("locals[0]."), e.value
        with pytest.raises(placedb.Error) as again:
            sa.send(rv.decoys[0])
        assert again.value is e.value
        assert client.get_place(map_name, a_id).locals_deferred, "nothing was stored"


def test_the_budget_comes_back_with_the_map(client: placedb.Client, map_name: str) -> None:
    given = {"verifications_per_period": 3, "period_s": 0.5, "uplink_bytes_per_s": 20000}
    info = client.create_map(map_name, channels={"g": (DIM, "l2")}, lidar=(LIDAR_DIM, 3), budget=given)
    want = placedb.BandwidthBudget(**given)  # type: ignore[arg-type]
    assert info.budget == want and client.get_map(map_name).budget == want
    assert client.create_map(map_name + "_plain", channels={"g": (DIM, "l2")}).budget is None
    # All zeros is a budget too (the server's defaults), not "none".
    assert client.create_map(map_name + "_zero", channels={"g": (DIM, "l2")}, budget={}).budget is not None


def test_bad_budgets_and_keyframes_are_refused_before_sending(client: placedb.Client, map_name: str) -> None:
    for bad, where in (({"period": 1.0}, "schema.budget"), ({"period_s": -1.0}, "schema.budget.period_s"),
                       ({"verifications_per_period": -2}, "schema.budget.verifications_per_period")):  # fmt: skip
        with pytest.raises(placedb.Error) as e:
            client.create_map(map_name, channels={"g": (DIM, "l2")}, budget=bad)
        assert e.value.code == "INVALID_ARGUMENT" and e.value.message.startswith(where), e.value
    client.create_map(map_name, channels={"g": (DIM, "l2")}, lidar=(LIDAR_DIM, 3), budget=BUDGET)
    with client.budget_session(map_name, "a") as s:
        with pytest.raises(placedb.Error) as e:
            s.send(placedb.Place(robot="a", globals={"g": np.ones(DIM)}), add=False)
        assert e.value.code == "INVALID_ARGUMENT" and e.value.message.startswith("deferred:")
        with pytest.raises(placedb.Error) as e:
            s.send(placedb.Place(robot="b", globals={"g": np.ones(DIM)}))
        assert e.value.code == "INVALID_ARGUMENT" and "keyframe.robot_id" in e.value.message
        # A keyframe without a robot is the session's.
        assert s.send(placedb.Place(robot="", stamp_ns=SECOND, globals={"g": np.ones(DIM)})).place_id > 0
    with pytest.raises(placedb.Error) as e:
        s.send(placedb.Place(robot="a", globals={"g": np.ones(DIM)}))
    assert e.value.code == "FAILED_PRECONDITION"


def test_close_waits_for_the_server_to_end_the_stream(client: placedb.Client, map_name: str) -> None:
    client.create_map(map_name, channels={"g": (DIM, "l2")}, lidar=(LIDAR_DIM, 3), budget=BUDGET)
    s = client.budget_session(map_name, "a")
    futures = [s.send_async(placedb.Place(robot="a", stamp_ns=(i + 1) * SECOND, globals={"g": np.full(DIM, i)},
                                          lidar=(np.zeros((3, 3)), np.ones((3, LIDAR_DIM)))))
               for i in range(5)]  # fmt: skip
    s.close(timeout=WAIT_S)
    ids = [f.result(timeout=0).place_id for f in futures]
    assert all(i > 0 for i in ids) and len(set(ids)) == 5, "every keyframe sent before close is answered"
    assert not s._cancelled and not s._reader.is_alive(), "the server ended the stream after the half-close"
    assert s.next_result(timeout=0) is None
    assert client.get_place(map_name, ids[0]).locals_deferred


def test_a_session_of_a_map_that_is_gone_fails_its_callers(client: placedb.Client, map_name: str) -> None:
    with client.budget_session(map_name + "_missing", "a") as s:
        with pytest.raises(placedb.Error) as e:
            s.send(placedb.Place(robot="a", globals={"g": np.ones(DIM)}))
        assert e.value.code == "NOT_FOUND", e.value
        with pytest.raises(placedb.Error):
            s.send(placedb.Place(robot="a", globals={"g": np.ones(DIM)}))


# -- the ordering rules against a scripted stub server -----------------------------------


class Scripted(pb_grpc.PlaceDbServicer):
    """A ``Localize`` that answers each request with ``script(request, n)``'s responses
    (pushes and the direct answer, in the order given); records the requests."""

    def __init__(self, script: Callable[[pb.LocalizeRequest, int], List[pb.LocalizeResponse]]) -> None:
        self.script, self.requests = script, []  # type: ignore[var-annotated]

    def Localize(self, request_iterator: Iterator[pb.LocalizeRequest], context: Any) -> Iterator[pb.LocalizeResponse]:
        for n, req in enumerate(request_iterator):
            self.requests.append(req)
            yield from self.script(req, n)


@pytest.fixture
def scripted() -> Iterator[Callable[[Callable[..., List[pb.LocalizeResponse]]], Tuple[placedb.Client, Scripted]]]:
    servers: List[grpc.Server] = []
    clients: List[placedb.Client] = []

    def start(script: Callable[..., List[pb.LocalizeResponse]]) -> Tuple[placedb.Client, Scripted]:
        srv = grpc.server(concurrent.futures.ThreadPoolExecutor(max_workers=4))
        servicer = Scripted(script)
        pb_grpc.add_PlaceDbServicer_to_server(servicer, srv)
        port = srv.add_insecure_port("127.0.0.1:0")
        srv.start()
        servers.append(srv)
        clients.append(placedb.Client(f"127.0.0.1:{port}", timeout=WAIT_S))
        return clients[-1], servicer

    yield start
    for c in clients:
        c.close()
    for s in servers:
        s.stop(grace=None)


def test_a_request_that_overtakes_its_keyframes_answer_is_answered(scripted: Any) -> None:
    """docs/budget.md allows a push before any direct answer: the session keeps the
    request until the keyframe's answer names the place, then uploads."""
    lidar = (np.arange(6, dtype=np.float32).reshape(2, 3), np.ones((2, 4), dtype=np.float32))

    def script(req: pb.LocalizeRequest, n: int) -> List[pb.LocalizeResponse]:
        if n == 0:
            assert req.keyframe.locals_deferred and not req.keyframe.HasField("lidar") and req.add
            return [pb.LocalizeResponse(wanted=[pb.LocalsWanted(place_id=7, modality=pb.MODALITY_LIDAR)]),
                    pb.LocalizeResponse(place_id=7, for_place=7, hits=[pb.Hit(place_id=3)])]  # fmt: skip
        assert [pl.place_id for pl in req.locals] == [7] and not req.HasField("keyframe")
        return [pb.LocalizeResponse(),  # the upload's ack
                pb.LocalizeResponse(for_place=7, hits=[pb.Hit(place_id=3, is_match=True, inliers_lidar=9)])]

    c, servicer = scripted(script)
    with c.budget_session("m", "r") as s:
        r = s.send(placedb.Place(robot="r", globals={"g": [1.0]}, lidar=lidar))
        assert (r.place_id, r.for_place, [h.place_id for h in r.hits]) == (7, 7, [3])
        v = s.next_result(timeout=WAIT_S)
        assert v is not None and (v.for_place, v.place_id, v.hits[0].inliers_lidar) == (7, 0, 9)
        assert s.stored == [] and s.stats.uploads == 1 and s.stats.unanswered == 0
        assert s.anomalies == []
    up = servicer.requests[1].locals[0]
    np.testing.assert_array_equal(np.array(up.lidar.keypoints).reshape(2, 3), lidar[0])
    assert not up.HasField("vision")


def test_a_request_for_an_unknown_place_is_counted_and_the_session_goes_on(scripted: Any) -> None:
    def script(req: pb.LocalizeRequest, n: int) -> List[pb.LocalizeResponse]:
        return [pb.LocalizeResponse(wanted=[pb.LocalsWanted(place_id=99)]),
                pb.LocalizeResponse(place_id=n + 1, for_place=n + 1)]  # fmt: skip

    c, servicer = scripted(script)
    with c.budget_session("m", "r") as s:
        # Not deferred: nothing is kept, so the request (for a place never seen) is left
        # to the server's timeout.
        futures = [s.send_async(placedb.Place(robot="r", globals={"g": [float(i)]}), deferred=False)
                   for i in range(3)]  # fmt: skip
        assert [f.result(WAIT_S).place_id for f in futures] == [1, 2, 3], "answers resolve in order"
        assert s.stats.wanted == 3 and s.stats.unanswered == 3 and s.stats.uploads == 0
    assert all(r.HasField("keyframe") and not r.locals for r in servicer.requests)


def test_answers_match_their_keyframes_when_threads_send_at_once(scripted: Any) -> None:
    """Each thread's answer is its own keyframe's (the stub answers with the keyframe's
    stamp as its place id), with pushes between the answers."""

    def script(req: pb.LocalizeRequest, n: int) -> List[pb.LocalizeResponse]:
        if req.locals:
            return [pb.LocalizeResponse()]
        pid = req.keyframe.stamp_ns
        push = pb.LocalizeResponse(wanted=[pb.LocalsWanted(place_id=pid)])
        verified = pb.LocalizeResponse(for_place=pid, hits=[pb.Hit(place_id=pid)])
        return [push, pb.LocalizeResponse(place_id=pid, for_place=pid), verified]

    c, servicer = scripted(script)
    lidar = (np.zeros((1, 3)), np.ones((1, 4)))
    with c.budget_session("m", "r") as s:
        def one(i: int) -> int:
            return s.send(placedb.Place(robot="r", stamp_ns=i, globals={"g": [1.0]}, lidar=lidar)).place_id

        with concurrent.futures.ThreadPoolExecutor(max_workers=8) as pool:
            assert list(pool.map(one, range(1, 41))) == list(range(1, 41))
        verified = sorted(r.for_place for r in (s.next_result(timeout=WAIT_S) for _ in range(40)) if r)
        assert verified == list(range(1, 41))
        # Each request came before its keyframe's answer: parked, then uploaded.
        wait_for("every upload", lambda: s.stats.places_uploaded == 40)
        assert s.stats.unanswered == 0 and s.stored == [] and s.anomalies == []
    uploaded = sorted(pl.place_id for r in servicer.requests for pl in r.locals)
    assert uploaded == list(range(1, 41))
