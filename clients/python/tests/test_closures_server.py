"""Loop closures against the real server: AddClosures, ListClosures, WatchClosures,
GetAlignment, the stored ClosureConfig and query-recorded closures (the client-only
tests are in test_closures.py).

The scenario (``two_robots``): robots "a" and "b" drive the same straight line y = 0,
x = 0, 2, ..., 20 m, identity orientation; "b" records its poses in a frame shifted by
+5 m (its pose at true x is x - 5). A closure from a's place at x to b's place at the
same true x is the identity (the two frames coincide), and b's alignment, which maps b's
trajectory frame to the map frame (a's, the first trajectory), translates by +5 m in x.
"""

from __future__ import annotations

from typing import Any, Dict, List, Tuple

import grpc
import numpy as np
import pytest
from scenes import T_TRUE, scene, unrelated_view

import placedb
from placedb import pb

DIM = 4
XS = [2.0 * i for i in range(11)]  # the true x of both robots' places
B_SHIFT = 5.0  # b's frame: x_b = x - B_SHIFT


def two_robots(client: placedb.Client, map_name: str, **create: Any) -> Tuple[List[int], List[int]]:
    """The module docstring's scenario: the places of "a" and of "b", by index into XS."""
    rng = np.random.default_rng(17)
    client.create_map(map_name, channels={"g": (DIM, "l2")}, **create)
    second = 1_000_000_000
    a = [placedb.Place(robot="a", session="a1", stamp_ns=(i + 1) * second, pose=(x, 0.0, 0.0),
                       globals={"g": rng.normal(size=DIM)}) for i, x in enumerate(XS)]  # fmt: skip
    b = [placedb.Place(robot="b", session="b1", stamp_ns=(100 + i) * second, pose=(x - B_SHIFT, 0.0, 0.0),
                       globals={"g": rng.normal(size=DIM)}) for i, x in enumerate(XS)]  # fmt: skip
    return client.add_places(map_name, a), client.add_places(map_name, b)


def same_spot(a: List[int], b: List[int], i: int, **kw: Any) -> placedb.Closure:
    """a's place i -> b's place i: the same true pose, so the identity."""
    return placedb.Closure(from_place=a[i], to_place=b[i], transform=np.eye(4), inliers=50, source="test", **kw)


def test_closures_go_from_pending_to_accepted_and_align_the_robots(client: placedb.Client, map_name: str) -> None:
    a, b = two_robots(client, map_name)
    [(first, state)] = client.add_closures(map_name, [same_spot(a, b, 0)])
    assert first > 0 and state == "pending", "a lone closure waits for consistent ones"
    assert client.alignment(map_name, "b").state == "unaligned"

    cov = np.diag([1e-4] * 3 + [2.5e-3] * 3)
    more = client.add_closures(map_name, [same_spot(a, b, 5), same_spot(a, b, 10, covariance=cov)])
    assert [s for _, s in more] == ["accepted", "accepted"], more
    ids = [first] + [i for i, _ in more]
    assert len(set(ids)) == 3

    listed = {c.id: c for c in client.closures(map_name)}
    assert sorted(listed) == sorted(ids) and {c.state for c in listed.values()} == {"accepted"}
    c10 = listed[ids[2]]
    assert (c10.from_place, c10.to_place, c10.inliers, c10.source) == (a[10], b[10], 50, "test")
    np.testing.assert_allclose(c10.transform, np.eye(4))
    assert c10.covariance is not None
    np.testing.assert_allclose(c10.covariance, cov)
    seqs = [c.seq for c in client.closures(map_name)]
    assert seqs == sorted(seqs) and all(s > 0 for s in seqs), "ListClosures is ordered by seq"

    al = client.alignment(map_name, "b")
    assert (al.robot, al.session, al.anchor_robot, al.anchor_session) == ("b", "b1", "a", "a1")
    assert al.state == "aligned" and al.closures == 3 and al.seq >= max(seqs)
    assert al.transform is not None
    # b's frame -> the map frame (a's): a point at b-coordinate x_b is at x_b + 5.
    np.testing.assert_allclose(al.transform[:3, 3], [B_SHIFT, 0.0, 0.0], atol=1e-3)
    np.testing.assert_allclose(al.transform[:3, :3], np.eye(3), atol=1e-4)
    np.testing.assert_allclose(al.transform[3], [0, 0, 0, 1], atol=1e-12)
    assert al.covariance is not None and al.covariance.shape == (6, 6)
    local = client.alignment(map_name, "b", session="b1", near_place=b[5])
    assert local.state == "aligned" and local.transform is not None
    np.testing.assert_allclose(local.transform[:3, 3], [B_SHIFT, 0.0, 0.0], atol=1e-3)


def test_list_closures_filters_by_state_and_robot(client: placedb.Client, map_name: str) -> None:
    a, b = two_robots(client, map_name)
    good = [i for i, _ in client.add_closures(map_name, [same_spot(a, b, i) for i in (0, 5, 10)])]
    # An outlier: b's place 2 claimed 3 m ahead of where the accepted closures put it.
    wrong = np.eye(4)
    wrong[0, 3] = 3.0
    [(bad, state)] = client.add_closures(map_name, [placedb.Closure(a[2], b[2], wrong, inliers=50)])
    assert state == "rejected"

    assert sorted(c.id for c in client.closures(map_name, state="accepted")) == sorted(good)
    assert [(c.id, c.state) for c in client.closures(map_name, state="rejected")] == [(bad, "rejected")]
    assert client.closures(map_name, state="pending") == []
    assert sorted(c.id for c in client.closures(map_name, robot="b")) == sorted(good + [bad])
    assert client.closures(map_name, robot="nobody") == []
    # Pages: after_seq and limit, and all_closures walking them.
    everything = client.closures(map_name)
    one = client.closures(map_name, limit=1)
    assert [c.id for c in one] == [everything[0].id]
    assert [c.id for c in client.closures(map_name, after_seq=one[0].seq, limit=2)] == [c.id for c in everything[1:3]]
    assert [c.id for c in client.all_closures(map_name, page_size=1)] == [c.id for c in everything]
    assert sorted(c.id for c in client.all_closures(map_name, state="accepted")) == sorted(good)


def test_bad_closures_are_refused(client: placedb.Client, map_name: str) -> None:
    a, b = two_robots(client, map_name)
    with pytest.raises(placedb.Error) as e:
        client.add_closures(map_name, [placedb.Closure(a[0], 10**9, np.eye(4), inliers=50)])
    assert e.value.code == "NOT_FOUND", e.value
    # The raw message skips the client's own check: the server names the field.
    with pytest.raises(placedb.Error) as e:
        client.add_closures(map_name, [pb.Closure(from_place=a[0], to_place=b[0], transform=[1.0] * 15, inliers=50)])
    assert e.value.code == "INVALID_ARGUMENT" and "closures[0].transform" in e.value.message, e.value
    assert client.closures(map_name) == [], "a refused batch adds nothing"
    with pytest.raises(placedb.Error) as e:
        client.add_closures(map_name + "_missing", [same_spot(a, b, 0)])
    assert e.value.code == "NOT_FOUND"


def test_watch_closures_replays_in_seq_order_then_streams_live(client: placedb.Client, map_name: str) -> None:
    a, b = two_robots(client, map_name)
    ids = [i for i, _ in client.add_closures(map_name, [same_spot(a, b, 0)])]
    ids += [i for i, _ in client.add_closures(map_name, [same_spot(a, b, 5), same_spot(a, b, 10)])]
    final = {c.id: c for c in client.closures(map_name)}
    assert sorted(final) == sorted(ids)

    events: List[placedb.ClosureEvent] = []
    latest: Dict[int, placedb.Closure] = {}
    with client.watch_closures(map_name, after_seq=0, timeout=60) as w:
        for ev in w:
            events.append(ev)
            latest[ev.closure.id] = ev.closure
            if all(i in latest and latest[i].seq == final[i].seq for i in ids):
                break
        seqs = [ev.seq for ev in events]
        assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs), f"seqs not increasing: {seqs}"
        assert all(ev.seq == ev.closure.seq for ev in events)
        assert (events[0].closure.id, events[0].closure.state) == (ids[0], "pending")
        assert {i: c.state for i, c in latest.items()} == {i: "accepted" for i in ids}
        assert any(ev.closure.id == ids[0] and ev.closure.state == "accepted" for ev in events), (
            "the first closure's acceptance is a change of its own"
        )
        # Live: a closure added now arrives on the open stream, after the replay.
        [(live_id, _)] = client.add_closures(map_name, [same_spot(a, b, 3)])
        live = next(w)
        assert live.closure.id == live_id and live.seq > seqs[-1]
        assert (live.closure.from_place, live.closure.to_place) == (a[3], b[3])

    # Resume after a seq: only what came later.
    with client.watch_closures(map_name, after_seq=events[0].seq, timeout=60) as w:
        assert next(w).seq == events[1].seq


def test_the_stored_config_comes_back(client: placedb.Client, map_name: str) -> None:
    cfg = placedb.ClosureConfig(min_group=3, anchor_robot="b", robot_drift={"a": (0.002, 0.02)})
    a, b = two_robots(client, map_name, closures=cfg)
    stored = client.get_map(map_name).closures
    assert stored is not None
    assert (stored.min_group, stored.anchor_robot, stored.robot_drift) == (3, "b", {"a": (0.002, 0.02)})
    assert client.create_map(map_name + "_plain", channels={"g": (DIM, "l2")}).closures is None
    # With b the anchor, a's alignment is the inverse: -5 m in x.
    client.add_closures(map_name, [same_spot(a, b, i) for i in (0, 5, 10)])
    al = client.alignment(map_name, "a")
    assert (al.anchor_robot, al.state) == ("b", "aligned") and al.transform is not None
    np.testing.assert_allclose(al.transform[:3, 3], [-B_SHIFT, 0.0, 0.0], atol=1e-3)


def recording_scene(client: placedb.Client, map_name: str) -> Tuple[np.ndarray, Tuple[Any, Any], int, int]:
    """A map where a query verifies one hit: (its descriptor, its LiDAR features, the
    target's id, the stored place the query describes). Seeded, so two maps built by it
    hold the same places under the same ids."""
    rng = np.random.default_rng(31)
    client.create_map(map_name, channels={"g": (DIM, "l2")}, lidar=(16, 3))
    s = scene(rng)
    g = rng.normal(size=DIM)
    target = placedb.Place(robot="a", session="a1", stamp_ns=1, pose=(0.0, 0.0, 0.0), globals={"g": g},
                           lidar=(s.place_lidar.keypoints, s.place_lidar.descriptors))  # fmt: skip
    decoys = []
    for i in range(5):
        v = unrelated_view(rng, 40, 3, 16)
        decoys.append(placedb.Place(robot="a", session="a1", stamp_ns=i + 2, pose=(10.0 * (i + 1), 0.0, 0.0),
                                    globals={"g": rng.normal(size=DIM)},
                                    lidar=(v.keypoints, v.descriptors)))  # fmt: skip
    [target_id, *_] = client.add_places(map_name, [target] + decoys)
    lidar = (s.query_lidar.keypoints, s.query_lidar.descriptors)
    [query_place] = client.add_places(map_name, [
        placedb.Place(robot="b", session="b1", stamp_ns=100, pose=(0.0, 0.0, 0.0), globals={"g": g}, lidar=lidar)
    ])  # fmt: skip
    return g, lidar, target_id, query_place


def test_a_query_records_its_verified_hits_as_closures(client: placedb.Client, map_name: str) -> None:
    g, lidar, target_id, query_place = recording_scene(client, map_name)

    # Without record_closures nothing is recorded.
    client.query(map_name, g, k=3, rerank="ransac", lidar=lidar, robots=["a"], seed=5, from_place=query_place)
    assert client.closures(map_name) == []

    hits = client.query(map_name, g, k=3, rerank="ransac", lidar=lidar, robots=["a"], seed=5, threshold=10.0,
                        record_closures=True, from_place=query_place)  # fmt: skip
    assert hits[0].place_id == target_id and hits[0].rigid_transform is not None
    assert hits[0].is_match, (hits[0].score, hits[0].inliers_lidar)
    recorded = client.closures(map_name)
    mine = [c for c in recorded if (c.from_place, c.to_place) == (query_place, target_id)]
    assert len(mine) == 1, recorded
    c = mine[0]
    assert c.source == "query" and c.state in ("pending", "accepted") and c.inliers > 0
    np.testing.assert_allclose(c.transform, hits[0].rigid_transform, atol=1e-9)
    np.testing.assert_allclose(c.transform[:3, 3], T_TRUE[:3, 3], atol=3e-2)


def test_both_faces_record_the_same_closures_and_refuse_one_without_from_place(
    server: Any, client: placedb.Client, map_name: str
) -> None:
    from google.protobuf import json_format

    # Refused before anything runs: the map does not even exist, yet the answer names
    # from_place (gRPC INVALID_ARGUMENT, REST 400), not the map.
    ghost = map_name + "_none"
    raw = pb.QueryRequest(map=ghost, global_descriptor=[1.0] * DIM, record_closures=True)
    with pytest.raises(grpc.RpcError) as e:
        client.stub.Query(raw, metadata=client.metadata)
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and e.value.details().startswith("from_place: ")
    status, body = server.rest("POST", f"/v1/maps/{ghost}/query", json_format.MessageToDict(raw))
    assert status == 400 and body["error"]["message"].startswith("from_place: "), body

    # With from_place, one query over each face on two maps built alike records the same closure.
    g, lidar, target_id, query_place = recording_scene(client, map_name)
    rest_map = map_name + "_rest"
    assert recording_scene(client, rest_map)[2:] == (target_id, query_place)
    kw: Dict[str, Any] = dict(k=3, rerank="ransac", lidar=lidar, robots=["a"], seed=5, threshold=10.0,
                              record_closures=True, from_place=query_place)  # fmt: skip
    client.query(map_name, g, **kw)
    # The client's own request, sent to REST as proto3 JSON.
    sent: List[Any] = []
    offline = placedb.Client("127.0.0.1:1")
    offline._t.call = lambda method, req: (sent.append(req), pb.QueryResponse())[1]  # type: ignore[method-assign]
    offline.query(rest_map, g, **kw)
    status, body = server.rest("POST", f"/v1/maps/{rest_map}/query", json_format.MessageToDict(sent[0]))
    assert status == 200, body

    def recorded(m: str) -> List[Tuple[Any, ...]]:
        cs = client.closures(m)
        return sorted((c.from_place, c.to_place, c.source, c.inliers, tuple(np.round(c.transform.ravel(), 6))) for c in cs)

    assert len(recorded(map_name)) == 1 and recorded(map_name)[0][:2] == (query_place, target_id)
    assert recorded(rest_map) == recorded(map_name)
