"""Loop closures: the values (``Closure``, ``Alignment``, ``ClosureConfig``,
``ClosureEvent``) and their conversion to and from the ``placedb.v1`` messages, with the
checks that name the field a bad value came in.

Transforms are 4 × 4 ``float64`` arrays (row-major 16 values on the wire), covariances
6 × 6 over (rotation, translation). A :class:`Closure`'s transform maps the from-place's
frame to the to-place's, as ``Hit.rigid_transform`` does (query frame → place frame);
an :class:`Alignment`'s maps a robot's trajectory frame to the map frame.
"""

from __future__ import annotations

import math
import operator
from dataclasses import dataclass, field, fields
from typing import Any, Dict, Mapping, NamedTuple, Optional, Tuple

import numpy as np
import numpy.typing as npt

from ._checks import _bad
from ._proto import placedb_pb2 as pb
from ._errors import Error

__all__ = ["Closure", "Alignment", "ClosureConfig", "ClosureEvent"]

_STATES = {
    "unspecified": pb.CLOSURE_STATE_UNSPECIFIED,
    "pending": pb.CLOSURE_PENDING,
    "accepted": pb.CLOSURE_ACCEPTED,
    "rejected": pb.CLOSURE_REJECTED,
    "revoked": pb.CLOSURE_REVOKED,
}
_STATE_NAMES: Dict[int, str] = {v: k for k, v in _STATES.items()}
_ALIGNMENT_NAMES: Dict[int, str] = {
    pb.ALIGNMENT_STATE_UNSPECIFIED: "unspecified",
    pb.ALIGNMENT_UNALIGNED: "unaligned",
    pb.ALIGNMENT_ALIGNED: "aligned",
    pb.ALIGNMENT_AMBIGUOUS: "ambiguous",
}


def uint_of(value: Any, field_name: str, bits: int = 64) -> int:
    """A non-negative integer below ``2**bits`` (bools refused)."""
    try:
        n = operator.index(value) if not isinstance(value, bool) else -1
    except TypeError:
        n = -1
    if not 0 <= n < 2**bits:
        raise _bad(field_name, f"is {value!r}; expected a non-negative integer")
    return n


def _number(value: Any, field_name: str) -> float:
    """A finite float; None is 0 (the server's default)."""
    try:
        x = float(0.0 if value is None else value)
    except (TypeError, ValueError):
        raise _bad(field_name, f"is {value!r}; expected a number (0: the server's default)") from None
    if not math.isfinite(x):
        raise _bad(field_name, f"is {value!r}; expected a finite number")
    return x


def matrix(value: Any, n: int, field_name: str) -> npt.NDArray[np.float64]:
    """An ``n`` × ``n`` float64 copy of ``value``, given as that matrix or its ``n * n``
    values row-major."""
    try:
        a = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise _bad(field_name, f"is not a numeric array ({e})") from None
    if a.shape == (n * n,):
        a = a.reshape(n, n)
    if a.shape != (n, n):
        raise _bad(field_name, f"expected a {n}x{n} matrix or {n * n} values, got shape {a.shape}")
    return a


def state_of(value: Any, field_name: str = "state") -> Any:
    """The ``ClosureState`` of a name (``"pending"``, ``"CLOSURE_ACCEPTED"``, ...), or the
    enum value itself."""
    if isinstance(value, int) and not isinstance(value, bool) and value in _STATE_NAMES:
        return value
    key = value.lower() if isinstance(value, str) else value
    if isinstance(key, str) and key.startswith("closure_"):
        key = key[len("closure_") :]
    if key == "state_unspecified":
        key = "unspecified"
    if key not in _STATES:
        raise _bad(field_name, f"is {value!r}; expected one of {', '.join(repr(k) for k in _STATES)}")
    return _STATES[key]


def state_name(value: int) -> str:
    return _STATE_NAMES.get(value, str(value))


def _arrays_equal(a: Optional[npt.NDArray[Any]], b: Optional[npt.NDArray[Any]]) -> bool:
    if a is None or b is None:
        return a is b
    return bool(np.array_equal(a, b))


@dataclass(frozen=True, eq=False)
class Closure:
    """A relative-pose constraint between two stored places: ``transform`` (4 × 4, or 16
    values row-major) maps ``from_place``'s frame to ``to_place``'s, as
    ``Hit.rigid_transform`` does (query frame → place frame). ``covariance`` (6 × 6 over
    rotation then translation, in the to-place frame's tangent; or 36 values) may be None:
    the server then derives it from ``inliers`` and the map's :class:`ClosureConfig`.
    ``source`` names who made it (``"query"``, ``"localize"``, or the back end's own name).

    ``id``, ``state`` (``"pending"``, ``"accepted"``, ``"rejected"``, ``"revoked"`` or
    ``"unspecified"``), ``reason`` and ``seq`` (the map seq of its latest change) are set
    by the server; leave them out to build one for :meth:`Client.add_closures`.
    Arrays come out as ``float64`` copies; a malformed shape raises
    :class:`placedb.Error` (``INVALID_ARGUMENT``) naming the field.
    """

    from_place: int
    to_place: int
    transform: npt.NDArray[np.float64]
    covariance: Optional[npt.NDArray[np.float64]] = None
    inliers: int = 0
    source: str = ""
    id: int = 0
    state: str = "unspecified"
    reason: str = ""
    seq: int = 0

    def __post_init__(self) -> None:
        put = object.__setattr__
        put(self, "transform", matrix(self.transform, 4, "transform"))
        if self.covariance is not None:
            put(self, "covariance", matrix(self.covariance, 6, "covariance"))
        for name in ("from_place", "to_place", "id", "seq"):
            put(self, name, uint_of(getattr(self, name), name))
        put(self, "inliers", uint_of(self.inliers, "inliers", 32))
        put(self, "state", state_name(state_of(self.state)))
        if not isinstance(self.source, str):
            raise _bad("source", f"is {self.source!r}; expected a string")
        if not isinstance(self.reason, str):
            raise _bad("reason", f"is {self.reason!r}; expected a string")

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Closure):
            return NotImplemented
        return all(
            _arrays_equal(getattr(self, f.name), getattr(other, f.name))
            if f.name in ("transform", "covariance")
            else getattr(self, f.name) == getattr(other, f.name)
            for f in fields(self)
        )

    __hash__ = None  # type: ignore[assignment]


@dataclass(frozen=True, eq=False)
class Alignment:
    """How a robot's trajectory (``robot``, ``session``) sits in the map frame, the frame
    of the anchor trajectory (``anchor_robot``, ``anchor_session``), from its accepted
    closures: ``transform`` (4 × 4) maps a point in the trajectory's frame to the map
    frame, ``covariance`` (6 × 6, rotation then translation) is its uncertainty; either
    is None when the server sent none (e.g. ``"unaligned"``). ``closures`` counts the
    accepted closures it rests on; ``state`` is ``"unaligned"``, ``"aligned"`` or
    ``"ambiguous"`` (two disjoint consistent groups disagree); ``seq`` is the map seq of
    the latest closure change it reflects."""

    robot: str
    session: str
    anchor_robot: str
    anchor_session: str
    transform: Optional[npt.NDArray[np.float64]]
    covariance: Optional[npt.NDArray[np.float64]]
    closures: int
    state: str
    seq: int

    def __post_init__(self) -> None:
        if self.transform is not None:
            object.__setattr__(self, "transform", matrix(self.transform, 4, "transform"))
        if self.covariance is not None:
            object.__setattr__(self, "covariance", matrix(self.covariance, 6, "covariance"))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Alignment):
            return NotImplemented
        return all(
            _arrays_equal(getattr(self, f.name), getattr(other, f.name))
            if f.name in ("transform", "covariance")
            else getattr(self, f.name) == getattr(other, f.name)
            for f in fields(self)
        )

    __hash__ = None  # type: ignore[assignment]


class ClosureEvent(NamedTuple):
    """One closure change, from :meth:`Client.watch_closures`: the map seq of the change
    and the closure as it is after it (unpacks as ``seq, closure``)."""

    seq: int
    closure: Closure


@dataclass(frozen=True)
class ClosureConfig:
    """How a map checks its closures (``MapSchema.closures``; see ``create_map``). Zero
    fields (and None) take the server's defaults: odometry drift ``rotation_drift_rad``
    (rad/√m, 0.0014) and ``translation_drift_m`` (m/√m, 0.014) as a random walk over the
    distance travelled; ``confidence`` of the pairwise chi-square test (0.99);
    ``min_group`` consistent closures a trajectory pair needs before any is accepted (3);
    ``temporal_k`` later consistent keyframes a Localize closure waits for (3);
    ``ambiguity_ratio`` (0.5); the anchor trajectory whose frame is the map frame
    (``anchor_robot``, ``anchor_session``; empty: the map's first); a closure's own
    sigmas when it comes without a covariance (``closure_rotation_sigma_rad`` 0.01,
    ``closure_translation_sigma_m`` 0.05 at 30 inliers); ``fixed_drift`` keeps the drift
    model as given; ``robot_drift`` maps a robot to its own ``(rotation_drift_rad,
    translation_drift_m)``. A map whose schema has one records Localize's verified LiDAR
    hits as closures by default."""

    rotation_drift_rad: float = 0.0
    translation_drift_m: float = 0.0
    confidence: float = 0.0
    min_group: int = 0
    temporal_k: int = 0
    ambiguity_ratio: float = 0.0
    anchor_robot: str = ""
    anchor_session: str = ""
    closure_rotation_sigma_rad: float = 0.0
    closure_translation_sigma_m: float = 0.0
    fixed_drift: bool = False
    robot_drift: Mapping[str, Tuple[float, float]] = field(default_factory=dict)


_CONFIG_FLOATS = (
    "rotation_drift_rad",
    "translation_drift_m",
    "confidence",
    "ambiguity_ratio",
    "closure_rotation_sigma_rad",
    "closure_translation_sigma_m",
)
_CONFIG_FIELDS = tuple(f.name for f in fields(ClosureConfig))


# -- to and from the messages ----------------------------------------------------------


def closure_in(value: Any, field_name: str) -> pb.Closure:
    """A ``placedb.v1.Closure`` from a :class:`Closure`, a mapping of its fields, or the
    message itself (sent as it is). Only the input fields go out (``id`` included);
    ``state``, ``reason`` and ``seq`` are the server's."""
    if isinstance(value, pb.Closure):
        return value
    if isinstance(value, Mapping):
        given = dict(value)
        unknown = sorted(set(given) - {f.name for f in fields(Closure)})
        if unknown:
            names = ", ".join(f.name for f in fields(Closure))
            raise _bad(field_name, f"unknown field(s) {', '.join(unknown)}; expected {names}")
        for req in ("from_place", "to_place", "transform"):
            if req not in given:
                raise _bad(field_name, f"{req} is missing")
        try:
            value = Closure(**given)
        except Error as e:
            raise Error(e.code, f"{field_name}.{e.message}") from None
    elif not isinstance(value, Closure):
        raise _bad(field_name, f"expected placedb.Closure or a dict of its fields, got {type(value).__name__}")
    msg = pb.Closure(
        id=value.id,
        from_place=value.from_place,
        to_place=value.to_place,
        transform=value.transform.reshape(-1).tolist(),
        inliers=value.inliers,
        source=value.source,
    )
    if value.covariance is not None:
        msg.covariance.extend(value.covariance.reshape(-1).tolist())
    return msg


def closure_out(c: pb.Closure) -> Closure:
    return Closure(
        from_place=c.from_place,
        to_place=c.to_place,
        transform=np.array(c.transform, dtype=np.float64),
        covariance=np.array(c.covariance, dtype=np.float64) if c.covariance else None,
        inliers=c.inliers,
        source=c.source,
        id=c.id,
        state=state_name(c.state),
        reason=c.reason,
        seq=c.seq,
    )


def alignment_out(a: pb.Alignment) -> Alignment:
    return Alignment(
        robot=a.robot_id,
        session=a.session_id,
        anchor_robot=a.anchor_robot_id,
        anchor_session=a.anchor_session_id,
        transform=np.array(a.transform, dtype=np.float64) if a.transform else None,
        covariance=np.array(a.covariance, dtype=np.float64) if a.covariance else None,
        closures=a.closures,
        state=_ALIGNMENT_NAMES.get(a.state, str(a.state)),
        seq=a.seq,
    )


def closure_config_in(value: Any, field_name: str) -> pb.ClosureConfig:
    """A ``placedb.v1.ClosureConfig`` from a :class:`ClosureConfig`, a mapping of its
    fields, or the message itself."""
    if isinstance(value, pb.ClosureConfig):
        return value
    if isinstance(value, ClosureConfig):
        given: Dict[str, Any] = {name: getattr(value, name) for name in _CONFIG_FIELDS}
    elif isinstance(value, Mapping):
        given = dict(value)
        unknown = sorted(set(given) - set(_CONFIG_FIELDS))
        if unknown:
            raise _bad(field_name, f"unknown field(s) {', '.join(unknown)}; expected {', '.join(_CONFIG_FIELDS)}")
    else:
        raise _bad(field_name, f"expected placedb.ClosureConfig or a dict of its fields, got {type(value).__name__}")
    msg = pb.ClosureConfig()
    for name in _CONFIG_FLOATS:
        setattr(msg, name, _number(given.get(name), f"{field_name}.{name}"))
    for name in ("min_group", "temporal_k"):
        setattr(msg, name, uint_of(given.get(name) or 0, f"{field_name}.{name}", 32))
    for name, wire in (("anchor_robot", "anchor_robot_id"), ("anchor_session", "anchor_session_id")):
        v = given.get(name) or ""
        if not isinstance(v, str):
            raise _bad(f"{field_name}.{wire}", f"is {v!r}; expected a string")
        setattr(msg, wire, v)
    msg.fixed_drift = bool(given.get("fixed_drift") or False)
    drift = given.get("robot_drift") or {}
    if not isinstance(drift, Mapping):
        raise _bad(f"{field_name}.robot_drift", "expected a dict robot -> (rotation_drift_rad, translation_drift_m)")
    for i, (robot, pair) in enumerate(drift.items()):
        where = f"{field_name}.robot_drift[{i}]"
        try:
            rot, trans = pair
        except (TypeError, ValueError):
            expected = "expected (rotation_drift_rad, translation_drift_m)"
            raise _bad(where, f"robot {robot!r}: {expected}, got {pair!r}") from None
        msg.robot_drift.add(
            robot_id=str(robot),
            rotation_drift_rad=_number(rot, f"{where}.rotation_drift_rad"),
            translation_drift_m=_number(trans, f"{where}.translation_drift_m"),
        )
    return msg


def closure_config_out(c: pb.ClosureConfig) -> ClosureConfig:
    return ClosureConfig(
        rotation_drift_rad=c.rotation_drift_rad,
        translation_drift_m=c.translation_drift_m,
        confidence=c.confidence,
        min_group=c.min_group,
        temporal_k=c.temporal_k,
        ambiguity_ratio=c.ambiguity_ratio,
        anchor_robot=c.anchor_robot_id,
        anchor_session=c.anchor_session_id,
        closure_rotation_sigma_rad=c.closure_rotation_sigma_rad,
        closure_translation_sigma_m=c.closure_translation_sigma_m,
        fixed_drift=c.fixed_drift,
        robot_drift={d.robot_id: (d.rotation_drift_rad, d.translation_drift_m) for d in c.robot_drift},
    )

