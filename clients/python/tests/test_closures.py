"""Loop closures without a server: the values (``Closure``, ``Alignment``,
``ClosureConfig``), their conversion to and from the wire messages, the client-side
checks naming the field, and the client's closure calls and streams over a fake
transport. The same calls against the real server are in test_closures_server.py.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Dict, List, Tuple

import grpc
import numpy as np
import pytest

import placedb
from placedb import _closures as k
from placedb import _convert as t
from placedb import ClosureWatch, pb
from placedb._requests import query_request

DIM = 4


def rigid_values(m: np.ndarray) -> List[float]:
    return [float(v) for v in np.asarray(m).reshape(-1)]


# -- values and conversions (no server) -------------------------------------------------


def test_a_closure_takes_a_matrix_or_its_values() -> None:
    m = np.arange(16.0).reshape(4, 4)
    c = placedb.Closure(from_place=1, to_place=2, transform=list(range(16)))
    assert c.transform.shape == (4, 4) and c.transform.dtype == np.float64
    np.testing.assert_array_equal(c.transform, m)
    assert c == placedb.Closure(1, 2, m)
    assert (c.covariance, c.inliers, c.source, c.id, c.state, c.reason, c.seq) == (None, 0, "", 0, "unspecified", "", 0)
    cov = placedb.Closure(1, 2, np.eye(4), covariance=np.arange(36)).covariance
    assert cov is not None and cov.shape == (6, 6) and cov[1, 0] == 6
    assert placedb.Closure(1, 2, np.eye(4), covariance=np.eye(6)) != c
    src = np.eye(4)
    copied = placedb.Closure(1, 2, src)
    src[0, 3] = 9.0
    assert copied.transform[0, 3] == 0.0, "the closure keeps a copy"
    with pytest.raises(dataclasses.FrozenInstanceError):
        copied.from_place = 3  # type: ignore[misc]
    assert placedb.Closure(1, 2, np.eye(4), state="CLOSURE_ACCEPTED").state == "accepted"


@pytest.mark.parametrize(
    "kwargs, field, says",
    [
        ({"transform": np.eye(3)}, "transform", "4x4 matrix or 16 values, got shape (3, 3)"),
        ({"transform": [1.0] * 15}, "transform", "got shape (15,)"),
        ({"transform": "identity"}, "transform", "not a numeric array"),
        ({"covariance": np.eye(3)}, "covariance", "6x6 matrix or 36 values, got shape (3, 3)"),
        ({"covariance": [0.1] * 6}, "covariance", "got shape (6,)"),
        ({"from_place": -1}, "from_place", "non-negative integer"),
        ({"to_place": 1.5}, "to_place", "non-negative integer"),
        ({"inliers": 2**32}, "inliers", "non-negative integer"),
        ({"state": "maybe"}, "state", "'pending'"),
        ({"source": 7}, "source", "string"),
    ],
)
def test_a_malformed_closure_names_its_field(kwargs: Dict[str, Any], field: str, says: str) -> None:
    args: Dict[str, Any] = {"from_place": 1, "to_place": 2, "transform": np.eye(4), **kwargs}
    with pytest.raises(placedb.Error) as e:
        placedb.Closure(**args)
    assert e.value.code == "INVALID_ARGUMENT"
    assert e.value.message.startswith(f"{field}: ") and says in e.value.message, e.value.message


def test_closure_to_the_wire_sends_the_input_fields_row_major() -> None:
    m = np.arange(16.0).reshape(4, 4)
    cov = np.diag([1e-4] * 3 + [2.5e-3] * 3)
    c = placedb.Closure(3, 4, m, covariance=cov, inliers=42, source="pnp", state="accepted", reason="x", seq=9)
    msg = k.closure_in(c, "closures[0]")
    assert list(msg.transform) == list(range(16)) and msg.transform[3] == 3.0  # row 0, column 3
    assert list(msg.covariance) == rigid_values(cov)
    assert (msg.from_place, msg.to_place, msg.inliers, msg.source) == (3, 4, 42, "pnp")
    # state, reason and seq are the server's: not sent.
    assert (msg.state, msg.reason, msg.seq) == (pb.CLOSURE_STATE_UNSPECIFIED, "", 0)
    assert not k.closure_in(placedb.Closure(3, 4, m), "c").covariance
    # A dict of the fields works too; the message itself goes as it is.
    d = k.closure_in({"from_place": 3, "to_place": 4, "transform": m, "inliers": 42, "source": "pnp"}, "c")
    assert d.transform == msg.transform and (d.inliers, d.source) == (42, "pnp")
    raw = pb.Closure(from_place=1, to_place=2, transform=[1.0])
    assert k.closure_in(raw, "c") is raw


@pytest.mark.parametrize(
    "value, says",
    [
        ({"from_place": 1, "to_place": 2, "transform": [1.0] * 15}, "closures[0].transform: expected a 4x4"),
        ({"from_place": 1, "to_place": 2, "transform": np.eye(4), "covariance": [1.0]}, "closures[0].covariance: "),
        ({"from_place": 1, "transform": np.eye(4)}, "closures[0]: to_place is missing"),
        ({"from_place": 1, "to_place": 2, "transform": np.eye(4), "tf": 1}, "closures[0]: unknown field(s) tf"),
        ((1, 2, np.eye(4)), "closures[0]: expected placedb.Closure or a dict"),
    ],
)
def test_closure_in_names_the_field(value: Any, says: str) -> None:
    with pytest.raises(placedb.Error) as e:
        k.closure_in(value, "closures[0]")
    assert e.value.code == "INVALID_ARGUMENT" and e.value.message.startswith(says), e.value.message


def test_closure_from_the_wire() -> None:
    msg = pb.Closure(
        id=7, from_place=3, to_place=4, transform=list(range(16)), covariance=[0.5] * 36, inliers=12,
        state=pb.CLOSURE_REVOKED, reason="outvoted", seq=99, source="localize",
    )  # fmt: skip
    c = k.closure_out(msg)
    assert (c.id, c.from_place, c.to_place, c.inliers, c.state, c.reason, c.seq, c.source) == (
        7, 3, 4, 12, "revoked", "outvoted", 99, "localize",
    )  # fmt: skip
    assert c.transform.shape == (4, 4) and c.transform[1, 0] == 4.0
    assert c.covariance is not None and c.covariance.shape == (6, 6)
    assert k.closure_out(pb.Closure(transform=[0.0] * 16)).covariance is None
    # Round trip of the input fields.
    back = k.closure_in(c, "c")
    assert (back.id, back.from_place, back.to_place, list(back.transform), list(back.covariance)) == (
        7, 3, 4, list(msg.transform), list(msg.covariance),
    )  # fmt: skip
    for state, name in [(pb.CLOSURE_PENDING, "pending"), (pb.CLOSURE_ACCEPTED, "accepted"),
                        (pb.CLOSURE_REJECTED, "rejected"), (pb.CLOSURE_STATE_UNSPECIFIED, "unspecified")]:  # fmt: skip
        assert k.closure_out(pb.Closure(transform=[0.0] * 16, state=state)).state == name


def test_alignment_from_the_wire() -> None:
    m = np.eye(4)
    m[0, 3] = 5.0
    a = k.alignment_out(
        pb.Alignment(
            robot_id="b", session_id="b1", anchor_robot_id="a", anchor_session_id="a1", transform=rigid_values(m),
            covariance=list(np.eye(6).reshape(-1)), closures=3, state=pb.ALIGNMENT_ALIGNED, seq=40,
        )  # fmt: skip
    )
    assert (a.robot, a.session, a.anchor_robot, a.anchor_session, a.closures, a.state, a.seq) == (
        "b", "b1", "a", "a1", 3, "aligned", 40,
    )  # fmt: skip
    assert a.transform is not None and a.transform.shape == (4, 4)
    np.testing.assert_array_equal(a.transform, m)
    assert a.covariance is not None and a.covariance.shape == (6, 6)
    none = k.alignment_out(pb.Alignment(robot_id="c", state=pb.ALIGNMENT_UNALIGNED))
    assert (none.state, none.transform, none.covariance) == ("unaligned", None, None)
    assert k.alignment_out(pb.Alignment(state=pb.ALIGNMENT_AMBIGUOUS)).state == "ambiguous"


def test_closure_config_round_trips() -> None:
    cfg = placedb.ClosureConfig(
        rotation_drift_rad=0.002, translation_drift_m=0.02, confidence=0.95, min_group=4, temporal_k=2,
        ambiguity_ratio=0.6, anchor_robot="a", anchor_session="a1", closure_rotation_sigma_rad=0.02,
        closure_translation_sigma_m=0.1, fixed_drift=True, robot_drift={"b": (0.003, 0.03)},
    )  # fmt: skip
    msg = k.closure_config_in(cfg, "schema.closures")
    assert (msg.anchor_robot_id, msg.anchor_session_id, msg.min_group, msg.temporal_k, msg.fixed_drift) == (
        "a", "a1", 4, 2, True,
    )  # fmt: skip
    assert [(d.robot_id, d.rotation_drift_rad, d.translation_drift_m) for d in msg.robot_drift] == [("b", 0.003, 0.03)]
    assert k.closure_config_out(msg) == cfg
    # Zero and None mean the server's defaults; a dict of the fields works too.
    assert k.closure_config_in(placedb.ClosureConfig(), "c") == pb.ClosureConfig()
    assert k.closure_config_in({"min_group": 5, "confidence": None}, "c") == pb.ClosureConfig(min_group=5)
    # MapInfo shows the stored config, or None when the schema has none.
    info = pb.MapInfo(name="m", schema=pb.MapSchema(closures=msg))
    assert t.map_info_out(info).closures == cfg
    assert t.map_info_out(pb.MapInfo(name="m")).closures is None


@pytest.mark.parametrize(
    "value, says",
    [
        ({"min_grup": 3}, "schema.closures: unknown field(s) min_grup"),
        ({"min_group": -1}, "schema.closures.min_group: "),
        ({"confidence": "high"}, "schema.closures.confidence: "),
        ({"translation_drift_m": float("nan")}, "schema.closures.translation_drift_m: "),
        ({"robot_drift": {"b": 0.1}}, "schema.closures.robot_drift[0]: robot 'b'"),
        ({"robot_drift": [("b", 0.1, 0.2)]}, "schema.closures.robot_drift: expected a dict"),
        ({"anchor_robot": 3}, "schema.closures.anchor_robot_id: "),
        (3, "schema.closures: expected placedb.ClosureConfig"),
    ],
)
def test_closure_config_names_the_field(value: Any, says: str) -> None:
    with pytest.raises(placedb.Error) as e:
        k.closure_config_in(value, "schema.closures")
    assert e.value.code == "INVALID_ARGUMENT" and e.value.message.startswith(says), e.value.message


def _query(**options: Any) -> pb.QueryRequest:
    return query_request(
        "m", [1.0, 0.0], k=3, channel="", rerank="ransac", vision=None, lidar=None, robots=None,
        exclude_robots=None, sessions=None, near=None, stamp_min_ns=0, stamp_max_ns=0, exclude_recent=None,
        candidates=0, modality=None, stamp_ns=0, options=options,
    )  # fmt: skip


def test_query_request_carries_record_closures_and_from_place() -> None:
    plain = _query()
    assert not plain.HasField("record_closures") and plain.from_place == 0
    req = _query(record_closures=True, from_place=17)
    assert req.HasField("record_closures") and req.record_closures and req.from_place == 17
    off = _query(record_closures=False)
    assert off.HasField("record_closures") and not off.record_closures
    with pytest.raises(placedb.Error) as e:
        _query(from_place=-3)
    assert e.value.code == "INVALID_ARGUMENT" and e.value.message.startswith("from_place: ")


# -- the client's calls over a fake transport (no server) -------------------------------


class _Recorder:
    """Stands in for the transport's ``call``: records each request, answers from ``answer``."""

    def __init__(self, answer: Any) -> None:
        self.requests: List[Any] = []
        self.answer = answer

    def __call__(self, method: Any, request: Any) -> Any:
        self.requests.append(request)
        return self.answer(request)


def _offline(answer: Any) -> Tuple[placedb.Client, _Recorder]:
    c = placedb.Client("127.0.0.1:1")
    rec = _Recorder(answer)
    c._t.call = rec  # type: ignore[method-assign]
    return c, rec


def test_add_closures_sends_and_answers_ids_and_states() -> None:
    answer = pb.AddClosuresResponse(ids=[11, 12], states=[pb.CLOSURE_PENDING, pb.CLOSURE_ACCEPTED])
    c, rec = _offline(lambda req: answer)
    as_dict = {"from_place": 3, "to_place": 4, "transform": np.eye(4)}
    got = c.add_closures("m", [placedb.Closure(1, 2, np.eye(4), inliers=30), as_dict])
    assert got == [(11, "pending"), (12, "accepted")]
    [req] = rec.requests
    assert req.map == "m" and [(x.from_place, x.to_place, x.inliers) for x in req.closures] == [(1, 2, 30), (3, 4, 0)]
    # A malformed closure is refused before anything is sent, naming its index.
    with pytest.raises(placedb.Error) as e:
        c.add_closures("m", [placedb.Closure(1, 2, np.eye(4)), {"from_place": 1, "to_place": 2, "transform": [1] * 15}])
    assert e.value.code == "INVALID_ARGUMENT" and e.value.message.startswith("closures[1].transform: ")
    assert len(rec.requests) == 1
    c.close()


def test_closures_pages_and_filters() -> None:
    stored = [pb.Closure(id=i, from_place=i, to_place=i + 1, transform=[0.0] * 16, seq=10 * i) for i in range(1, 6)]

    def page(req: pb.ListClosuresRequest) -> pb.ListClosuresResponse:
        later = [x for x in stored if x.seq > req.after_seq]
        return pb.ListClosuresResponse(closures=later[: req.limit or 1000])

    c, rec = _offline(page)
    first = c.closures("m", robot="a", state="accepted", after_seq=10, limit=2)
    assert [x.id for x in first] == [2, 3] and all(isinstance(x, placedb.Closure) for x in first)
    req = rec.requests[-1]
    assert (req.map, req.robot_id, req.state, req.after_seq, req.limit) == ("m", "a", pb.CLOSURE_ACCEPTED, 10, 2)
    c.closures("m")
    assert (rec.requests[-1].robot_id, rec.requests[-1].state, rec.requests[-1].limit) == ("", 0, 0)
    rec.requests.clear()
    assert [x.id for x in c.all_closures("m", state="pending", page_size=2)] == [1, 2, 3, 4, 5]
    assert [r.after_seq for r in rec.requests] == [0, 20, 40, 50], "each page after the last one's seq, to an empty one"
    assert {r.state for r in rec.requests} == {pb.CLOSURE_PENDING}
    with pytest.raises(placedb.Error) as e:
        c.closures("m", state="approved")
    assert e.value.code == "INVALID_ARGUMENT" and e.value.message.startswith("state: ")
    c.close()


def test_create_map_alignment_and_query_send_the_new_fields() -> None:
    def answer(req: Any) -> Any:
        if isinstance(req, pb.CreateMapRequest):
            return pb.MapInfo(name=req.name, schema=req.schema)
        if isinstance(req, pb.GetAlignmentRequest):
            return pb.Alignment(robot_id=req.robot_id, transform=rigid_values(np.eye(4)), state=pb.ALIGNMENT_ALIGNED)
        return pb.QueryResponse()

    c, rec = _offline(answer)
    info = c.create_map("m", channels={"g": (DIM, "l2")}, closures=placedb.ClosureConfig(min_group=4))
    assert rec.requests[-1].schema.HasField("closures") and rec.requests[-1].schema.closures.min_group == 4
    assert info.closures == placedb.ClosureConfig(min_group=4)
    # An all-default config still sets the field (it turns Localize's recording on).
    assert c.create_map("m2", channels={"g": (DIM, "l2")}, closures={}).closures == placedb.ClosureConfig()
    assert rec.requests[-1].schema.HasField("closures")
    assert not c.create_map("m3", channels={"g": (DIM, "l2")}).raw.schema.HasField("closures")

    a = c.alignment("m", "b", session="b1", near_place=7)
    req = rec.requests[-1]
    assert (req.map, req.robot_id, req.session_id, req.near_place) == ("m", "b", "b1", 7)
    assert a.state == "aligned" and a.transform is not None

    c.query("m", np.ones(DIM), record_closures=True, from_place=5)
    assert rec.requests[-1].record_closures and rec.requests[-1].from_place == 5
    c.query("m", np.ones(DIM))
    assert not rec.requests[-1].HasField("record_closures") and rec.requests[-1].from_place == 0
    c.close()


class _FakeCall:
    def __init__(self, messages: List[Any]) -> None:
        self._it = iter(messages)
        self.cancelled = False

    def __iter__(self) -> "_FakeCall":
        return self

    def __next__(self) -> Any:
        return next(self._it)

    def cancel(self) -> None:
        self.cancelled = True


class _FakeStub:
    def __init__(self) -> None:
        self.calls: List[Any] = []

    def WatchClosures(self, req: Any, metadata: Any = None, timeout: Any = None) -> _FakeCall:
        self.calls.append(req)
        return _FakeCall([
            pb.ClosureEvent(seq=s, closure=pb.Closure(id=i, transform=[0.0] * 16, state=pb.CLOSURE_PENDING, seq=s))
            for i, s in ((1, 5), (2, 6))
        ])  # fmt: skip

    def Localize(self, requests: Any, metadata: Any = None) -> _FakeCall:
        closure = pb.Closure(id=3, from_place=9, to_place=1, transform=[0.0] * 16, state=pb.CLOSURE_PENDING)
        return _FakeCall([pb.LocalizeResponse(place_id=9, closures=[closure])])


def test_watch_closures_and_localize_results_carry_closures() -> None:
    c = placedb.Client("127.0.0.1:1")
    stub = _FakeStub()
    c._t.stub = stub  # type: ignore[assignment]
    with c.watch_closures("m", after_seq=4) as w:
        events = list(w)
    assert stub.calls[0] == pb.WatchClosuresRequest(map="m", after_seq=4)
    assert [(seq, ev.id, ev.state) for seq, ev in events] == [(5, 1, "pending"), (6, 2, "pending")]
    assert isinstance(events[0], placedb.ClosureEvent) and events[0].closure.seq == events[0].seq
    with c.localize("m") as session:
        r = session.send(placedb.Place(robot="r", globals={"g": np.ones(DIM)}), add=True)
    assert r.place_id == 9 and [(x.id, x.from_place, x.state) for x in r.closures] == [(3, 9, "pending")]
    c.close()


class _RpcFailure(grpc.RpcError):
    def __init__(self, code: grpc.StatusCode) -> None:
        self._code = code

    def code(self) -> grpc.StatusCode:
        return self._code

    def details(self) -> str:
        return f"the stream ended: {self._code.name}"


class _FailingCall(_FakeCall):
    def __init__(self, messages: List[Any], code: grpc.StatusCode) -> None:
        super().__init__(messages)
        self._code = code

    def __next__(self) -> Any:
        try:
            return super().__next__()
        except StopIteration:
            raise _RpcFailure(self._code) from None


def test_a_cancelled_stream_stops_and_a_failed_one_raises() -> None:
    event = pb.ClosureEvent(seq=1, closure=pb.Closure(id=1, transform=[0.0] * 16, seq=1))
    w = ClosureWatch(_FailingCall([event], grpc.StatusCode.CANCELLED))
    assert next(w).seq == 1
    w.cancel()
    with pytest.raises(StopIteration):
        next(w)
    w = ClosureWatch(_FailingCall([], grpc.StatusCode.NOT_FOUND))
    with pytest.raises(placedb.Error) as e:
        next(w)
    assert e.value.code == "NOT_FOUND"
    # The map watch shares the plumbing.
    c = placedb.Client("127.0.0.1:1")
    added = pb.MapEvent(seq=3, kind=pb.EVENT_ADDED, place=pb.Place(id=4, robot_id="r"))
    with placedb.Watch(c._t, "m", _FailingCall([added], grpc.StatusCode.CANCELLED)) as mw:
        ev = next(mw)
        assert (ev.seq, ev.kind, ev.place.id if ev.place else 0) == (3, "added", 4)
    with pytest.raises(StopIteration):
        next(mw)
    c.close()
