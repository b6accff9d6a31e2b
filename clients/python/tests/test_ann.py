"""HNSW channels through the Python client against the real server: the index echoed in
the schema, the plan of ann and exact queries, recall of ann against the exact scan, and
the refused declarations and query options."""

from __future__ import annotations

import time

import numpy as np
import pytest

import placedb

DIM = 16
N = 3000
CLUSTERS = 30
K = 10
# A bound on the background linking, not a timing assertion.
LINK_DEADLINE_S = 60.0


def unit(a: np.ndarray) -> np.ndarray:
    return (a / np.linalg.norm(a, axis=-1, keepdims=True)).astype(np.float32)


def clustered(rng: np.random.Generator, n: int) -> np.ndarray:
    """``n`` unit vectors around CLUSTERS random centres."""
    centres = unit(rng.normal(size=(CLUSTERS, DIM)))
    which = rng.integers(0, CLUSTERS, size=n)
    return unit(centres[which] + 0.25 * rng.normal(size=(n, DIM)))


def wait_linked(client: placedb.Client, map_name: str, q: np.ndarray) -> str:
    """Polls the plan until the graph covers every row; returns that plan."""
    deadline = time.monotonic() + LINK_DEADLINE_S
    plan = ""
    while time.monotonic() < deadline:
        plan = client.query(map_name, q, k=K).plan
        if "+ 0 unlinked" in plan:
            return plan
        time.sleep(0.1)
    pytest.fail(f"the HNSW graph did not cover every row within {LINK_DEADLINE_S} s; last plan: {plan!r}")


def test_hnsw_channel(client: placedb.Client, map_name: str) -> None:
    rng = np.random.default_rng(1313)
    info = client.create_map(map_name, channels={"g": (DIM, "cosine")}, index={"g": "hnsw"})
    assert info.indexes == {"g": {"kind": "hnsw", "m": 16, "ef_construction": 100, "ef_search": 128}}
    idx = info.raw.schema.channels[0].index
    assert (idx.kind, idx.m, idx.ef_construction, idx.ef_search) == (placedb.pb.INDEX_HNSW, 16, 100, 128)
    assert client.get_map(map_name).indexes == info.indexes

    vecs = clustered(rng, N)
    ids = list(range(1, N + 1))
    for lo in range(0, N, 500):
        got = client.add_places(
            map_name,
            [
                placedb.Place(robot="rover_a", session="s1", stamp_ns=i, globals={"g": vecs[i - 1]}, id=i)
                for i in ids[lo : lo + 500]
            ],
        )
        assert got == ids[lo : lo + 500]

    queries = clustered(rng, 20)
    plan = wait_linked(client, map_name, queries[0])
    assert plan.startswith("ann:"), plan

    exact = client.query(map_name, queries[0], k=K, exact=True)
    assert exact.plan.startswith("scan:") and "exact requested" in exact.plan, exact.plan

    found = 0
    for q in queries:
        ann = client.query(map_name, q, k=K)
        assert ann.plan.startswith("ann:"), ann.plan
        truth = client.query(map_name, q, k=K, exact=True)
        assert len(ann) == len(truth) == K
        found += len({h.place_id for h in ann} & {h.place_id for h in truth})
    recall = found / (K * len(queries))
    assert recall >= 0.9, f"recall@{K} of ann vs exact is {recall:.3f}"

    # A wider search per query is accepted, shows in the plan and still answers k hits.
    wide = client.query(map_name, queries[1], k=K, ef_search=256)
    assert len(wide) == K and wide.plan.startswith("ann: HNSW ef_search 256 "), wide.plan

    for bad in (0, 5000):
        with pytest.raises(placedb.Error) as e:
            client.query(map_name, queries[0], k=K, ef_search=bad)
        assert e.value.code == "INVALID_ARGUMENT" and "ef_search" in e.value.message, e.value


def test_hnsw_declarations_refused(client: placedb.Client, map_name: str) -> None:
    with pytest.raises(placedb.Error) as e:
        client.create_map(map_name, channels={"g": (DIM, "cosine")}, index={"g": {"kind": "hnsw", "m": 100}})
    assert e.value.code == "INVALID_ARGUMENT" and "index.m" in e.value.message, e.value

    with pytest.raises(placedb.Error) as e:
        client.create_map(map_name, channels={"g": (DIM, "cosine")}, index={"nope": "hnsw"})
    assert e.value.code == "INVALID_ARGUMENT" and "nope" in e.value.message and "'g'" in e.value.message, e.value

    with pytest.raises(placedb.Error) as e:
        client.create_map(map_name, channels={"g": (DIM, "cosine")}, index={"g": "ivf"})
    assert e.value.code == "INVALID_ARGUMENT" and "index.kind" in e.value.message, e.value

    with pytest.raises(placedb.Error) as e:
        client.create_map(map_name, channels={"g": (DIM, "cosine")}, index={"g": {"kind": "hnsw", "mm": 8}})
    assert e.value.code == "INVALID_ARGUMENT" and "mm" in e.value.message, e.value

    # The exact index takes no parameters (the server's check).
    with pytest.raises(placedb.Error) as e:
        client.create_map(map_name, channels={"g": (DIM, "cosine")}, index={"g": {"kind": "exact", "m": 8}})
    assert e.value.code == "INVALID_ARGUMENT" and "index.m" in e.value.message, e.value

    # None of the refused declarations made the map; an exact one does, with zeros echoed.
    info = client.create_map(map_name, channels={"g": (DIM, "cosine"), "aux": (4, "l2")}, index={"aux": "exact"})
    assert info.indexes == {
        "g": {"kind": "exact", "m": 0, "ef_construction": 0, "ef_search": 0},
        "aux": {"kind": "exact", "m": 0, "ef_construction": 0, "ef_search": 0},
    }
    client.add_places(map_name, [placedb.Place(robot="r", globals={"g": np.ones(DIM), "aux": np.ones(4)})])
    assert client.query(map_name, np.ones(DIM), k=1).plan.startswith("scan:")
