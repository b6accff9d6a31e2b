"""The Python client against the real server: maps, places, retrieval, re-ranking,
errors, watch, localize and delete."""

from __future__ import annotations

import threading

import numpy as np
import pytest
from conftest import place_ids
from scenes import H_TRUE, T_TRUE, apply_homography, scene, unit_rows, unrelated_view

import placedb

DIM = 16


def random_places(rng: np.random.Generator, n: int, robot: str = "rover_a", dim: int = DIM) -> list:
    return [
        placedb.Place(
            robot=robot,
            session=f"{robot}-s1",
            stamp_ns=1_000_000_000 * (i + 1),
            pose=tuple(rng.uniform(-50.0, 50.0, size=3)),
            globals={"g": rng.normal(size=dim)},
        )
        for i in range(n)
    ]


# -- maps ---------------------------------------------------------------------------


def test_map_lifecycle(client: placedb.Client, map_name: str) -> None:
    info = client.create_map(
        map_name, channels={"g": (DIM, "cosine"), "aux": (4, "l2")}, vision=(32, 2, 32, 8), lidar=(16, 3)
    )
    assert info.name == map_name and info.place_count == 0 and info.uid != 0
    assert info.channels == {"g": (DIM, "cosine"), "aux": (4, "l2")}
    assert info.vision == placedb.LocalSchema(32, 2, 32, 8)
    assert info.lidar == placedb.LocalSchema(16, 3, 0, 0)
    assert map_name in [m.name for m in client.list_maps()]
    assert client.get_map(map_name).uid == info.uid

    with pytest.raises(placedb.Error) as e:
        client.create_map(map_name, channels={"g": (DIM, "cosine")})
    assert e.value.code == "ALREADY_EXISTS"

    assert client.delete_map(map_name) is True
    assert map_name not in [m.name for m in client.list_maps()]
    with pytest.raises(placedb.Error) as e:
        client.get_map(map_name)
    assert e.value.code == "NOT_FOUND"
    again = client.create_map(map_name, channels={"g": (DIM, "l2")})
    assert again.uid != info.uid, "a map created again under the same name is a new incarnation"


# -- places and retrieval -------------------------------------------------------------


def test_a_keyed_batch_is_stored_once(client: placedb.Client, map_name: str) -> None:
    client.create_map(map_name, channels={"g": (4, "l2")})
    batch = [placedb.Place(robot="r", globals={"g": [1.0, 0.0, 0.0, float(i)]}) for i in range(3)]
    first = client.add_places(map_name, batch, idempotency_key="batch-1")
    assert client.add_places(map_name, batch, idempotency_key="batch-1") == first, "a retry gets the first ids"
    assert client.get_map(map_name).place_count == 3
    with pytest.raises(placedb.Error) as e:
        client.add_places(map_name, batch[:1], idempotency_key="batch-1")
    assert e.value.code == "FAILED_PRECONDITION" and "batch-1" in e.value.message
    ids = client.add_places_retrying(map_name, batch)
    assert len(ids) == 3 and not set(ids) & set(first)
    assert client.get_map(map_name).place_count == 6


def test_place_round_trips_with_arrays(client: placedb.Client, map_name: str) -> None:
    rng = np.random.default_rng(11)
    client.create_map(map_name, channels={"g": (DIM, "l2")}, vision=(8, 2, 4, 3), lidar=(4, 3))
    kp, desc = rng.uniform(0, 224, (5, 2)), rng.normal(size=(5, 8))
    scores, sf = rng.uniform(size=5), rng.normal(size=(3, 4))
    pts, ldesc = rng.normal(size=(7, 3)), rng.normal(size=(7, 4))
    g = rng.normal(size=DIM)
    place = placedb.Place(
        robot="rover_a",
        session="s1",
        stamp_ns=42,
        pose=(1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 1.0),
        globals={"g": g},
        vision=placedb.Features(kp, desc, scores=scores, superfeatures=sf),
        lidar=(pts, ldesc),
        labels={"terrain": "lava"},
    )
    [pid] = client.add_places(map_name, [place])
    got = client.get_place(map_name, pid)
    assert got.id == pid and got.seq > 0
    assert (got.robot, got.session, got.stamp_ns, got.labels) == ("rover_a", "s1", 42, {"terrain": "lava"})
    assert got.pose == placedb.Pose(1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 1.0)
    np.testing.assert_array_equal(got.globals["g"], g.astype(np.float32))
    assert got.vision is not None and got.lidar is not None
    np.testing.assert_array_equal(got.vision.keypoints, kp.astype(np.float32))
    np.testing.assert_array_equal(got.vision.descriptors, desc.astype(np.float32))
    np.testing.assert_array_equal(got.vision.scores, scores.astype(np.float32))
    np.testing.assert_array_equal(got.vision.superfeatures, sf.astype(np.float32))
    np.testing.assert_array_equal(got.lidar.keypoints, pts.astype(np.float32))
    np.testing.assert_array_equal(got.lidar.descriptors, ldesc.astype(np.float32))
    assert got.lidar.scores is None and got.lidar.superfeatures is None
    # A 3-vector pose has the identity rotation.
    [pid2] = client.add_places(map_name, [placedb.Place(robot="rover_a", pose=(4, 5, 6), globals={"g": g})])
    assert client.get_place(map_name, pid2).pose == placedb.Pose(4.0, 5.0, 6.0, 1.0, 0.0, 0.0, 0.0)


def test_query_finds_the_nearest(client: placedb.Client, map_name: str) -> None:
    rng = np.random.default_rng(7)
    client.create_map(map_name, channels={"g": (DIM, "l2")})
    places = random_places(rng, 300)
    ids = client.add_places(map_name, places[:150]) + client.add_places(map_name, places[150:])
    assert len(set(ids)) == 300
    assert client.get_map(map_name).place_count == 300
    db = np.stack([p.globals["g"] for p in places]).astype(np.float32)
    for i in rng.choice(300, size=20, replace=False):
        q = db[i] + rng.normal(scale=0.05, size=DIM)
        hits = client.query(map_name, q, k=5)
        dist = np.linalg.norm(db - q.astype(np.float32), axis=1)
        want = np.argsort(dist, kind="stable")[:5]
        assert place_ids(hits) == [ids[j] for j in want]
        assert hits[0].place_id == ids[i]
        np.testing.assert_allclose([h.global_distance for h in hits], dist[want], rtol=1e-4, atol=1e-5)
        assert hits[0].robot_id == "rover_a" and hits[0].session_id == "rover_a-s1"
        assert hits[0].pose is not None and hits[0].homography is None and hits[0].rigid_transform is None
    assert hits.timing is not None and hits.timing.total_ms >= 0


def test_query_filters(client: placedb.Client, map_name: str) -> None:
    rng = np.random.default_rng(8)
    client.create_map(map_name, channels={"g": (DIM, "cosine")})
    a, b = random_places(rng, 60, "rover_a"), random_places(rng, 60, "rover_b")
    ids = client.add_places(map_name, a + b)
    by_id = dict(zip(ids, a + b))
    q = rng.normal(size=DIM)
    hits = client.query(map_name, q, k=20, robots=["rover_b"])
    assert len(hits) == 20 and all(h.robot_id == "rover_b" for h in hits)
    hits = client.query(map_name, q, k=20, exclude_robots=["rover_b"])
    assert len(hits) == 20 and all(h.robot_id == "rover_a" for h in hits)
    center = np.array([10.0, -5.0, 0.0])
    hits = client.query(map_name, q, k=200, near=(tuple(center), 25.0))
    inside = [i for i, p in by_id.items() if np.linalg.norm(np.array(p.pose) - center) <= 25.0]
    assert inside and sorted(place_ids(hits)) == sorted(inside)


def test_ransac_rerank_recovers_the_geometry(client: placedb.Client, map_name: str) -> None:
    rng = np.random.default_rng(2024)
    client.create_map(map_name, channels={"g": (DIM, "l2")}, vision=(32, 2), lidar=(16, 3))
    s = scene(rng)
    # The global descriptor alone prefers a decoy: re-ranking must fix that.
    decoy_g = rng.normal(size=DIM)
    query_g = decoy_g + rng.normal(scale=0.01, size=DIM)
    target = placedb.Place(
        robot="rover_a",
        stamp_ns=1,
        globals={"g": query_g + rng.normal(scale=0.5, size=DIM)},
        vision=(s.place_vision.keypoints, s.place_vision.descriptors),
        lidar=(s.place_lidar.keypoints, s.place_lidar.descriptors),
    )
    decoys = []
    for i in range(12):
        v, l = unrelated_view(rng, 60, 2, 32), unrelated_view(rng, 40, 3, 16)
        g = decoy_g if i == 0 else rng.normal(size=DIM)
        decoys.append(
            placedb.Place(robot="rover_b", stamp_ns=i + 2, globals={"g": g},
                          vision=(v.keypoints, v.descriptors), lidar=(l.keypoints, l.descriptors))
        )  # fmt: skip
    [target_id, decoy_id, *_] = client.add_places(map_name, [target] + decoys)
    vision = (s.query_vision.keypoints, s.query_vision.descriptors)
    lidar = (s.query_lidar.keypoints, s.query_lidar.descriptors)

    plain = client.query(map_name, query_g, k=3, vision=vision, lidar=lidar)
    assert plain[0].place_id == decoy_id and target_id in place_ids(plain)

    hits = client.query(map_name, query_g, k=3, rerank="ransac", vision=vision, lidar=lidar, seed=5,
                        threshold=20.0)
    best = hits[0]
    assert best.place_id == target_id and best.is_match
    assert best.score > hits[1].score
    inliers_v = len(s.query_vision.keypoints) - s.outliers_vision
    inliers_l = len(s.query_lidar.keypoints) - s.outliers_lidar
    assert best.inliers_vision >= 0.9 * inliers_v and best.inliers_vision <= inliers_v + 2
    assert best.inliers_lidar >= 0.9 * inliers_l and best.inliers_lidar <= inliers_l + 2

    assert best.homography is not None and best.homography.shape == (3, 3)
    h = best.homography / best.homography[2, 2]
    grid = np.stack(np.meshgrid(np.linspace(16, 208, 9), np.linspace(16, 208, 9)), -1).reshape(-1, 2)
    err = np.linalg.norm(apply_homography(h, grid) - apply_homography(H_TRUE, grid), axis=1)
    assert err.max() < 1.0, f"homography reprojects up to {err.max():.2f} px from the ground truth"
    np.testing.assert_allclose(h, H_TRUE, rtol=0.05, atol=1e-3)

    assert best.rigid_transform is not None and best.rigid_transform.shape == (4, 4)
    np.testing.assert_allclose(best.rigid_transform[:3, :3], T_TRUE[:3, :3], atol=5e-3)
    np.testing.assert_allclose(best.rigid_transform[:3, 3], T_TRUE[:3, 3], atol=3e-2)
    np.testing.assert_allclose(best.rigid_transform[3], [0, 0, 0, 1], atol=1e-9)

    for other in hits[1:]:
        assert not other.is_match and other.homography is None


def test_superfeature_rerank(client: placedb.Client, map_name: str) -> None:
    rng = np.random.default_rng(99)
    client.create_map(map_name, channels={"g": (DIM, "l2")}, vision=(32, 2, 32, 8))
    sf = unit_rows(rng.normal(size=(8, 32)))
    query_g = rng.normal(size=DIM)

    def place(g: np.ndarray, superfeatures: np.ndarray) -> placedb.Place:
        v = unrelated_view(rng, 5, 2, 32)
        return placedb.Place(
            robot="rover_a", globals={"g": g},
            vision=placedb.Features(v.keypoints, v.descriptors, superfeatures=superfeatures),
        )  # fmt: skip

    target = place(query_g + rng.normal(scale=0.5, size=DIM), unit_rows(sf + 0.02 * rng.normal(size=sf.shape)))
    decoys = [place(query_g + rng.normal(scale=0.05, size=DIM), unit_rows(rng.normal(size=(8, 32)))) for _ in range(6)]
    [target_id, *decoy_ids] = client.add_places(map_name, [target] + decoys)
    assert client.query(map_name, query_g, k=1)[0].place_id in decoy_ids
    kp = np.zeros((0, 2))
    hits = client.query(
        map_name, query_g, k=3, rerank="superfeatures",
        vision=placedb.Features(kp, np.zeros((0, 32)), superfeatures=sf),
    )  # fmt: skip
    assert hits[0].place_id == target_id
    assert hits[0].superfeature_matches >= 7 > hits[1].superfeature_matches


# -- errors ---------------------------------------------------------------------------


def test_bad_input_is_invalid_argument_naming_the_field(client: placedb.Client, map_name: str) -> None:
    client.create_map(map_name, channels={"g": (DIM, "l2")}, vision=(8, 2))
    good = placedb.Place(robot="rover_a", globals={"g": np.zeros(DIM) + 1})
    bad = placedb.Place(robot="rover_a", globals={"g": np.ones(3)})
    with pytest.raises(placedb.Error) as e:
        client.add_places(map_name, [good, bad])
    assert e.value.code == "INVALID_ARGUMENT"
    assert 'places[1].global_descriptors["g"]' in e.value.message and "dim 16" in e.value.message
    assert client.get_map(map_name).place_count == 0, "a refused batch adds nothing"

    with pytest.raises(placedb.Error) as e:
        client.query(map_name, np.ones(DIM), channel="nope")
    assert e.value.code == "INVALID_ARGUMENT" and "channel" in e.value.message

    with pytest.raises(placedb.Error) as e:
        client.add_places(map_name, [placedb.Place(robot="rover_a", globals={"g": np.ones(DIM)},
                                                   vision=(np.zeros((4, 2)), np.zeros((4, 5))))])  # fmt: skip
    assert e.value.code == "INVALID_ARGUMENT" and "places[0].vision.descriptors" in e.value.message

    # Caught by the client before sending: same type, same code, the field named.
    with pytest.raises(placedb.Error) as e:
        client.add_places(map_name, [placedb.Place(robot="r", globals={"g": np.ones((2, DIM))})])
    assert e.value.code == "INVALID_ARGUMENT" and 'places[0].global_descriptors["g"]' in e.value.message
    with pytest.raises(placedb.Error) as e:
        client.query(map_name, np.ones(DIM), rerank="magic")
    assert e.value.code == "INVALID_ARGUMENT" and "rerank" in e.value.message

    with pytest.raises(placedb.Error) as e:
        client.get_place(map_name, 123456)
    assert e.value.code == "NOT_FOUND"
    with pytest.raises(placedb.Error) as e:
        client.query("no_such_map", np.ones(DIM))
    assert e.value.code == "NOT_FOUND" and "no_such_map" in e.value.message
    assert isinstance(e.value, Exception) and str(e.value).startswith("NOT_FOUND: ")


def test_unreachable_server_is_unavailable() -> None:
    import socket

    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with placedb.Client(f"127.0.0.1:{port}", timeout=10) as c:
        with pytest.raises(placedb.Error) as e:
            c.list_maps()
    assert e.value.code == "UNAVAILABLE"


# -- watch ----------------------------------------------------------------------------


def test_watch_replays_then_streams_live_in_seq_order(client: placedb.Client, map_name: str) -> None:
    rng = np.random.default_rng(5)
    client.create_map(map_name, channels={"g": (DIM, "l2")}, vision=(8, 2))
    batches = [random_places(rng, 2), random_places(rng, 3, "rover_b"), random_places(rng, 1)]
    ids = [i for b in batches for i in client.add_places(map_name, b)]
    sent = [p for b in batches for p in b]

    with client.watch(map_name, after_seq=0, timeout=60) as w:
        replay = [next(w) for _ in ids]
        assert [e.kind for e in replay] == ["added"] * len(ids)
        assert [e.place.id for e in replay] == ids
        seqs = [e.seq for e in replay]
        assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
        for e, p in zip(replay, sent):
            assert e.place.robot == p.robot and e.place.seq == e.seq
            np.testing.assert_array_equal(e.place.globals["g"], np.asarray(p.globals["g"], np.float32))
        # Live: a change made now arrives on the open stream, after the replay.
        [live_id] = client.add_places(map_name, random_places(rng, 1, "rover_c"))
        live = next(w)
        assert (live.kind, live.place.id, live.place.robot) == ("added", live_id, "rover_c") and live.seq > seqs[-1]
        assert client.delete_places(map_name, [ids[0]]) == 1
        gone = next(w)
        assert (gone.kind, gone.place.id) == ("deleted", ids[0]) and gone.seq > live.seq
        # cancel() from another thread ends a next() blocked waiting for a change.
        outcome: list = []

        def wait_for_next() -> None:
            try:
                outcome.append(next(w))
            except StopIteration:
                outcome.append("stopped")

        waiter = threading.Thread(target=wait_for_next)
        waiter.start()
        w.cancel()
        waiter.join(timeout=60)
        assert outcome == ["stopped"]
        with pytest.raises(StopIteration):
            next(w)

    # Resume after a seq: only what came later; robots= filters.
    with client.watch(map_name, after_seq=seqs[2], robots=["rover_b"], timeout=60) as w:
        assert [(e.kind, e.place.id) for e in (next(w), next(w))] == [("added", ids[3]), ("added", ids[4])]

    with pytest.raises(placedb.Error) as e:
        next(client.watch(map_name, after_seq=10**9, timeout=60))
    assert e.value.code == "OUT_OF_RANGE"


# -- localize -------------------------------------------------------------------------


def test_localize_session(client: placedb.Client, map_name: str) -> None:
    rng = np.random.default_rng(3)
    client.create_map(map_name, channels={"g": (DIM, "l2")})
    db = random_places(rng, 40, "rover_a")
    ids = client.add_places(map_name, db)
    second = 1_000_000_000
    with client.localize(map_name, k=3) as session:
        # A keyframe of another robot near place 7 finds it; without add nothing is stored.
        kf = placedb.Place(robot="rover_b", stamp_ns=100 * second,
                           globals={"g": np.asarray(db[7].globals["g"]) + 0.01})  # fmt: skip
        r = session.send(kf)
        assert r.place_id == 0 and r.hits[0].place_id == ids[7] and len(r.hits) == 3
        assert client.get_map(map_name).place_count == 40
        # With add, it is stored and its id returned.
        r = session.send(kf, add=True)
        assert r.place_id not in (0, *ids) and r.hits[0].place_id == ids[7]
        assert client.get_place(map_name, r.place_id).robot == "rover_b"
        added = r.place_id
        # The robot's own places of the recent window (30 s by default) are skipped...
        kf2 = placedb.Place(robot="rover_b", stamp_ns=101 * second, globals=kf.globals)
        assert added not in place_ids(session.send(kf2).hits)
        # ... but not older ones, nor another robot's.
        kf3 = placedb.Place(robot="rover_b", stamp_ns=1000 * second, globals=kf.globals)
        assert added in place_ids(session.send(kf3).hits)
        kf4 = placedb.Place(robot="rover_c", stamp_ns=101 * second, globals=kf.globals)
        assert added in place_ids(session.send(kf4).hits)
        # A refused keyframe raises, naming the field, and ends the session.
        with pytest.raises(placedb.Error) as e:
            session.send(placedb.Place(robot="rover_b", stamp_ns=2, globals={"g": np.ones(3)}))
        assert e.value.code == "INVALID_ARGUMENT" and "global_descriptor" in e.value.message
        with pytest.raises(placedb.Error):
            session.send(kf)


# -- delete ---------------------------------------------------------------------------


def test_delete_places(client: placedb.Client, map_name: str) -> None:
    rng = np.random.default_rng(4)
    client.create_map(map_name, channels={"g": (DIM, "l2")})
    places = random_places(rng, 10)
    ids = client.add_places(map_name, places)
    assert client.delete_places(map_name, [ids[0], ids[1], 987654321]) == 2, "unknown ids are ignored"
    assert client.get_map(map_name).place_count == 8
    for gone in ids[:2]:
        with pytest.raises(placedb.Error) as e:
            client.get_place(map_name, gone)
        assert e.value.code == "NOT_FOUND"
    hits = client.query(map_name, places[0].globals["g"], k=10)
    assert sorted(place_ids(hits)) == sorted(ids[2:])
