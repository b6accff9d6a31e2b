"""The plain Python values the client takes and returns, and their conversion to and
from the generated ``placedb.v1`` messages.

Arrays go in as anything :func:`numpy.asarray` accepts and come out as ``float32``
(descriptors, keypoints) or ``float64`` (poses, homographies, rigid transforms) NumPy
arrays. Local features travel flattened row-major on the wire (``LocalFeatures``); here
they are 2-D arrays with one row per keypoint. Images (``Place.image``, ``query(image=...)``)
are PNG or JPEG file contents: ``bytes`` (or a path, which is read).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Any, Dict, List, Mapping, NamedTuple, Optional, Sequence, Tuple, Union

import numpy as np
import numpy.typing as npt

from ._proto import placedb_pb2 as pb

__all__ = [
    "Error",
    "Pose",
    "Features",
    "LocalSchema",
    "Encoder",
    "Place",
    "StoredPlace",
    "Hit",
    "Hits",
    "Timing",
    "MapInfo",
    "Event",
    "LocalizeResult",
]


class Error(Exception):
    """Every failure of a placedb call.

    ``code`` is the gRPC status name (``"INVALID_ARGUMENT"``, ``"NOT_FOUND"``,
    ``"UNAUTHENTICATED"``, ``"PERMISSION_DENIED"``, ``"ALREADY_EXISTS"``,
    ``"UNAVAILABLE"``, ...) and ``message`` the server's text, which names the offending
    field (``places[0].global_descriptors["g"]: has 3 values, channel "g" has dim 8``).
    Inputs the client itself can tell are malformed (an array of the wrong rank) raise
    it too, with code ``"INVALID_ARGUMENT"``, before anything is sent.
    """

    def __init__(self, code: str, message: str) -> None:
        super().__init__(f"{code}: {message}")
        self.code: str = code
        self.message: str = message

    @classmethod
    def _from_rpc(cls, e: Any) -> "Error":
        """From a ``grpc.RpcError`` (which is also a ``grpc.Call``)."""
        try:
            code = e.code().name
            details = e.details() or ""
        except Exception:  # pragma: no cover - not a Call
            return cls("UNKNOWN", str(e))
        return cls(code, details)


# Values a caller may pass where an array is expected.
ArrayLike = npt.ArrayLike


class Pose(NamedTuple):
    """Position (metres) and orientation (unit quaternion, w first) of a place."""

    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    qw: float = 1.0
    qx: float = 0.0
    qy: float = 0.0
    qz: float = 0.0
    frame: str = ""

    @property
    def position(self) -> npt.NDArray[np.float64]:
        """``[x, y, z]``."""
        return np.array([self.x, self.y, self.z], dtype=np.float64)

    @property
    def quaternion(self) -> npt.NDArray[np.float64]:
        """``[qw, qx, qy, qz]``."""
        return np.array([self.qw, self.qx, self.qy, self.qz], dtype=np.float64)


#: A pose as a caller may give it: a :class:`Pose`, ``(x, y, z)`` (identity rotation) or
#: ``(x, y, z, qw, qx, qy, qz)``.
PoseLike = Union[Pose, Sequence[float], npt.NDArray[Any]]


class Features(NamedTuple):
    """One modality's local features of a place or query.

    ``keypoints`` is ``(N, 2)`` pixel positions for vision, ``(N, 3)`` points (metres, in
    the sensor frame) for LiDAR; ``descriptors`` is ``(N, D)``; ``scores`` ``(N,)`` or
    None; ``superfeatures`` ``(S, D')`` or None, row i having Super-feature ID i.
    A plain tuple ``(keypoints, descriptors)`` is accepted wherever this is.
    """

    keypoints: npt.NDArray[Any]
    descriptors: npt.NDArray[Any]
    scores: Optional[npt.NDArray[Any]] = None
    superfeatures: Optional[npt.NDArray[Any]] = None


#: Local features as a caller may give them: a :class:`Features`, or a tuple
#: ``(keypoints, descriptors)`` (optionally followed by scores and Super-features).
FeaturesLike = Union[Features, Tuple[ArrayLike, ...]]


class LocalSchema(NamedTuple):
    """Shape of a map's local part of one modality (see ``create_map``)."""

    descriptor_dim: int
    keypoint_dim: int
    superfeature_dim: int = 0
    superfeature_count: int = 0


class Encoder(NamedTuple):
    """An ONNX model the server runs on images (``MapSchema.encoders``; see ``create_map``).

    ``model`` is a file in the server's model directory (``--model-dir``); ``input`` and
    ``output`` the model's tensor names; the image is decoded to RGB, resized to ``width``
    x ``height`` (bilinear), scaled to ``(x/255 - mean) / std`` per RGB channel (empty: 0
    and 1) and fed as NCHW float32. ``pooling`` turns the output into the global
    descriptor: ``"none"`` (the output is the descriptor), ``"cls"`` (token 0 of
    ``[1, T, C]``), ``"mean"`` or ``"gem"`` (of the patch tokens 1..T); ``normalize``
    L2-normalises it; ``local_features`` makes the patch tokens the place's vision local
    features (keypoints at the patch centres in the image's pixels).
    """

    name: str
    model: str
    input: str
    output: str
    width: int
    height: int
    mean: Tuple[float, ...] = ()
    std: Tuple[float, ...] = ()
    pooling: str = "none"
    normalize: bool = False
    local_features: bool = False


#: An image as a caller may give it: the PNG/JPEG file's bytes, or its path.
ImageLike = Union[bytes, bytearray, memoryview, str, "os.PathLike[str]"]


class Timing(NamedTuple):
    """Server-side time spent on a query, in milliseconds; ``encode_ms`` (part of
    ``total_ms``) is the time spent encoding the query's image, 0 without one."""

    retrieve_ms: float
    rerank_ms: float
    total_ms: float
    encode_ms: float = 0.0


@dataclass
class Place:
    """A keyframe: who recorded it, when, where, and what it looked like.

    ``globals`` maps a channel name to its global descriptor (1-D); ``vision`` and
    ``lidar`` are local features (``(keypoints, descriptors)`` or :class:`Features`).
    ``image`` (PNG or JPEG bytes, or a path) has the server run the map's encoders: it
    fills every channel that has an encoder (and ``vision`` if one has local_features),
    so leave those out; the image itself is not stored.
    ``id`` 0 asks the server to assign one on add; ``seq`` is set by the server.
    Places read back (``get_place``, ``watch``) are :class:`StoredPlace`.
    """

    robot: str
    session: str = ""
    stamp_ns: int = 0
    pose: Optional[PoseLike] = None
    globals: Mapping[str, ArrayLike] = field(default_factory=dict)
    vision: Optional[FeaturesLike] = None
    lidar: Optional[FeaturesLike] = None
    labels: Mapping[str, str] = field(default_factory=dict)
    id: int = 0
    seq: int = 0
    image: Optional[ImageLike] = None


@dataclass
class StoredPlace(Place):
    """A place as the server returns it (``get_place``, ``watch``): the same fields as
    :class:`Place`, always in their normalised types — a :class:`Pose`, ``float32``
    descriptor arrays, :class:`Features` with 2-D arrays (None for a modality without
    features), and ``id`` and ``seq`` set; ``image`` is always None (the server keeps
    what its encoders made of an image, not the image)."""

    pose: Optional[Pose] = None
    globals: Dict[str, npt.NDArray[np.float32]] = field(default_factory=dict)
    vision: Optional[Features] = None
    lidar: Optional[Features] = None
    labels: Dict[str, str] = field(default_factory=dict)


@dataclass
class Hit:
    """One answer of a query, best first.

    ``global_distance`` is the retrieval distance (smaller is closer); ``score`` the
    re-ranking score (higher is better; with no re-ranking it is minus the distance)
    and ``is_match`` whether it exceeds the threshold (the query's or the map's
    default; always False when neither is set). ``homography`` (3 × 3,
    query pixels → place pixels) and ``rigid_transform`` (4 × 4, query frame → place
    frame) are set when RANSAC verified that modality, else None. ``note`` says why a
    part scored 0.
    """

    place_id: int
    robot_id: str
    global_distance: float
    score: float
    is_match: bool
    homography: Optional[npt.NDArray[np.float64]] = None
    rigid_transform: Optional[npt.NDArray[np.float64]] = None
    session_id: str = ""
    stamp_ns: int = 0
    pose: Optional[Pose] = None
    inliers_vision: int = 0
    inliers_lidar: int = 0
    superfeature_matches: int = 0
    note: str = ""


class Hits(List[Hit]):
    """The hits of one query (a ``list``), with the server's :class:`Timing` and
    ``plan``, the server's account of how it searched: it starts with the plan's kind
    (``"ann: HNSW ef_search 128 over N rows + T unlinked ..."``, ``"scan: ..."``,
    ``"filtered scan: ..."``, ``"spatial: ..."``)."""

    timing: Optional[Timing] = None
    plan: str = ""


@dataclass
class MapInfo:
    """A map: its name, schema and counters.

    ``channels`` maps each global-descriptor channel to ``(dim, metric)`` with metric
    one of ``"l2"``, ``"cosine"``, ``"inner_product"``; ``vision``/``lidar`` are None
    when the map keeps no such local part. ``encoders`` maps each encoder's name to its
    :class:`Encoder` and ``channel_encoders`` each channel filled by one to the encoder's
    name. ``indexes`` maps each channel to its retrieval index as the server echoes
    it, ``{"kind": "exact" | "hnsw", "m": ..., "ef_construction": ..., "ef_search":
    ...}`` (the HNSW defaults filled in; all 0 for ``"exact"``), the form
    ``create_map(index=...)`` takes. ``raw`` is the ``placedb.v1.MapInfo`` message.
    """

    name: str
    uid: int
    place_count: int
    last_seq: int
    created_ns: int
    channels: Dict[str, Tuple[int, str]]
    vision: Optional[LocalSchema]
    lidar: Optional[LocalSchema]
    raw: pb.MapInfo = field(repr=False, compare=False)
    encoders: Dict[str, Encoder] = field(default_factory=dict)
    channel_encoders: Dict[str, str] = field(default_factory=dict)
    indexes: Dict[str, Dict[str, Any]] = field(default_factory=dict)


@dataclass
class Event:
    """One change of a map, from ``watch``: ``kind`` is ``"added"`` or ``"deleted"``."""

    seq: int
    kind: str
    place: Optional[StoredPlace]


@dataclass
class LocalizeResult:
    """The answer to one keyframe of a ``localize`` session; ``place_id`` is the id the
    keyframe was stored under (0 unless it was sent with ``add=True``)."""

    hits: Hits
    place_id: int
    timing: Optional[Timing] = None


# ---------------------------------------------------------------------------
# Conversion helpers (private).

_METRICS = {
    "l2": pb.METRIC_L2,
    "euclidean": pb.METRIC_L2,
    "cosine": pb.METRIC_COSINE,
    "inner_product": pb.METRIC_INNER_PRODUCT,
    "ip": pb.METRIC_INNER_PRODUCT,
    "dot": pb.METRIC_INNER_PRODUCT,
}
_METRIC_NAMES = {pb.METRIC_L2: "l2", pb.METRIC_COSINE: "cosine", pb.METRIC_INNER_PRODUCT: "inner_product"}
_RERANK = {None: pb.RERANK_NONE, "none": pb.RERANK_NONE, "ransac": pb.RERANK_RANSAC, "superfeatures": pb.RERANK_SUPERFEATURES}
_MODALITY = {None: pb.MODALITY_BOTH, "both": pb.MODALITY_BOTH, "vision": pb.MODALITY_VISION, "lidar": pb.MODALITY_LIDAR}
_POOLING = {"none": pb.POOLING_NONE, "cls": pb.POOLING_CLS, "mean": pb.POOLING_MEAN, "gem": pb.POOLING_GEM}
_POOLING_NAMES = {v: k for k, v in _POOLING.items()}
_INDEX_KINDS = {"exact": pb.INDEX_EXACT, "hnsw": pb.INDEX_HNSW}
_INDEX_KIND_NAMES = {v: k for k, v in _INDEX_KINDS.items()}
_INDEX_PARAMS = ("m", "ef_construction", "ef_search")
_SCORING = {None: pb.SCORING_DEFAULT, "default": pb.SCORING_DEFAULT, "fused": pb.SCORING_FUSED, "normalized": pb.SCORING_NORMALIZED}
# Keypoint dimensions the server accepts (schema validation): 2-D pixels, 3-D points.
_KEYPOINT_DIM = {"vision": 2, "lidar": 3}


def _bad(field_name: str, message: str) -> Error:
    return Error("INVALID_ARGUMENT", f"{field_name}: {message}")


def _choice(table: Mapping[Any, int], value: Any, field_name: str) -> Any:
    key = value.lower() if isinstance(value, str) else value
    if key not in table:
        names = ", ".join(repr(k) for k in table if k is not None)
        raise _bad(field_name, f"is {value!r}; expected one of {names}")
    return table[key]


def metric_of(value: Any, field_name: str) -> Any:
    if isinstance(value, str) and value.upper().startswith("METRIC_"):
        value = value[len("METRIC_") :]
    return _choice(_METRICS, value, field_name)


def pooling_of(value: Any, field_name: str) -> Any:
    if isinstance(value, int) and not isinstance(value, bool) and value in _POOLING_NAMES:
        return value
    if isinstance(value, str) and value.upper().startswith("POOLING_"):
        value = value[len("POOLING_") :]
    return _choice(_POOLING, value, field_name)


def image_in(value: Any, field_name: str) -> bytes:
    """The bytes of an image given as bytes-like or a path (read here)."""
    if isinstance(value, (bytes, bytearray, memoryview)):
        data = bytes(value)
    elif isinstance(value, (str, os.PathLike)):
        try:
            with open(value, "rb") as f:
                data = f.read()
        except OSError as e:
            raise _bad(field_name, f"cannot read {os.fspath(value)!r} ({e.strerror or e})") from None
    else:
        raise _bad(field_name, f"expected PNG/JPEG bytes or a path, got {type(value).__name__}")
    if not data:
        raise _bad(field_name, "is empty")
    return data


def encoder_in(value: Any, field_name: str) -> pb.Encoder:
    """A ``placedb.v1.Encoder`` from an :class:`Encoder`, a mapping of its fields or the
    message itself."""
    if isinstance(value, pb.Encoder):
        return value
    if isinstance(value, Encoder):
        fields: Dict[str, Any] = value._asdict()
    elif isinstance(value, Mapping):
        fields = dict(value)
    else:
        raise _bad(field_name, f"expected placedb.Encoder or a dict of its fields, got {type(value).__name__}")
    unknown = sorted(set(fields) - set(Encoder._fields))
    if unknown:
        raise _bad(field_name, f"unknown field(s) {', '.join(unknown)}; expected {', '.join(Encoder._fields)}")
    for req in ("name", "model", "input", "output", "width", "height"):
        if req not in fields:
            raise _bad(field_name, f"{req} is missing")
    msg = pb.Encoder(
        name=str(fields["name"]),
        model=str(fields["model"]),
        input=str(fields["input"]),
        output=str(fields["output"]),
        width=int(fields["width"]),
        height=int(fields["height"]),
        mean=[float(v) for v in fields.get("mean") or ()],
        std=[float(v) for v in fields.get("std") or ()],
        pooling=pooling_of(fields.get("pooling", "none"), f"{field_name}.pooling"),
        normalize=bool(fields.get("normalize", False)),
        local_features=bool(fields.get("local_features", False)),
    )
    return msg


def encoder_out(e: pb.Encoder) -> Encoder:
    return Encoder(
        name=e.name,
        model=e.model,
        input=e.input,
        output=e.output,
        width=e.width,
        height=e.height,
        mean=tuple(e.mean),
        std=tuple(e.std),
        pooling=_POOLING_NAMES.get(e.pooling, str(e.pooling)),
        normalize=e.normalize,
        local_features=e.local_features,
    )


def index_kind_of(value: Any, field_name: str) -> Any:
    if isinstance(value, int) and not isinstance(value, bool) and value in _INDEX_KIND_NAMES:
        return value
    if isinstance(value, str) and value.upper().startswith("INDEX_"):
        value = value[len("INDEX_") :]
    return _choice(_INDEX_KINDS, value, field_name)


def index_in(value: Any, field_name: str) -> pb.Index:
    """A ``placedb.v1.Index`` from ``"hnsw"`` / ``"exact"``, a dict ``{"kind": ..., "m":
    ..., "ef_construction": ..., "ef_search": ...}`` (kind defaults to ``"hnsw"``, the
    numbers to 0, which the server fills with its HNSW defaults) or the message itself."""
    if isinstance(value, pb.Index):
        return value
    if isinstance(value, str) or (isinstance(value, int) and not isinstance(value, bool)):
        return pb.Index(kind=index_kind_of(value, f"{field_name}.kind"))
    if not isinstance(value, Mapping):
        raise _bad(field_name, f'expected "hnsw", "exact" or a dict of Index fields, got {type(value).__name__}')
    fields = dict(value)
    unknown = sorted(set(fields) - {"kind", *_INDEX_PARAMS})
    if unknown:
        raise _bad(field_name, f"unknown field(s) {', '.join(unknown)}; expected kind, {', '.join(_INDEX_PARAMS)}")
    msg = pb.Index(kind=index_kind_of(fields.get("kind", "hnsw"), f"{field_name}.kind"))
    for name in _INDEX_PARAMS:
        v = fields.get(name)
        if v is None:
            continue
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not 0 <= v < 2**32:
            raise _bad(f"{field_name}.{name}", f"is {v!r}; expected a non-negative integer")
        setattr(msg, name, int(v))
    return msg


def index_out(i: pb.Index) -> Dict[str, Any]:
    return {
        "kind": _INDEX_KIND_NAMES.get(i.kind, str(i.kind)),
        "m": i.m,
        "ef_construction": i.ef_construction,
        "ef_search": i.ef_search,
    }


def rerank_of(value: Optional[str]) -> Any:
    return _choice(_RERANK, value, "rerank")


def modality_of(value: Optional[str]) -> Any:
    return _choice(_MODALITY, value, "modality")


def scoring_of(value: Optional[str]) -> Any:
    return _choice(_SCORING, value, "scoring")


def vector(value: ArrayLike, field_name: str) -> List[float]:
    """A 1-D float32 vector as the list protobuf wants."""
    try:
        a = np.asarray(value, dtype=np.float32)
    except (TypeError, ValueError) as e:
        raise _bad(field_name, f"is not a numeric array ({e})") from None
    if a.ndim != 1:
        raise _bad(field_name, f"must be a 1-D vector, got shape {a.shape}")
    out: List[float] = a.tolist()
    return out


def _rows(value: ArrayLike, field_name: str) -> Tuple[int, List[float]]:
    """(row count or -1 if 1-D, flattened values) of a 2-D (or already flat) array."""
    try:
        a = np.asarray(value, dtype=np.float32)
    except (TypeError, ValueError) as e:
        raise _bad(field_name, f"is not a numeric array ({e})") from None
    if a.ndim == 2:
        return a.shape[0], a.reshape(-1).tolist()
    if a.ndim == 1:
        return -1, a.tolist()
    raise _bad(field_name, f"must be a 2-D array (one row per keypoint), got shape {a.shape}")


def features_in(value: Optional[FeaturesLike], field_name: str) -> Optional[pb.LocalFeatures]:
    if value is None:
        return None
    if isinstance(value, pb.LocalFeatures):
        return value
    if not isinstance(value, tuple) or not 2 <= len(value) <= 4:
        raise _bad(field_name, "expected (keypoints, descriptors) or placedb.Features(...)")
    f = Features(*value)
    n_kp, kp = _rows(f.keypoints, f"{field_name}.keypoints")
    n_desc, desc = _rows(f.descriptors, f"{field_name}.descriptors")
    if n_kp >= 0 and n_desc >= 0 and n_kp != n_desc:
        raise _bad(f"{field_name}.descriptors", f"has {n_desc} rows for {n_kp} keypoints")
    msg = pb.LocalFeatures(keypoints=kp, descriptors=desc)
    if f.scores is not None:
        msg.scores.extend(vector(f.scores, f"{field_name}.scores"))
    if f.superfeatures is not None:
        msg.superfeatures.extend(_rows(f.superfeatures, f"{field_name}.superfeatures")[1])
    return msg


def pose_in(value: Optional[PoseLike], field_name: str) -> Optional[pb.Pose]:
    if value is None:
        return None
    if isinstance(value, pb.Pose):
        return value
    frame = value.frame if isinstance(value, Pose) else ""
    try:
        nums = tuple(value[:7]) if isinstance(value, Pose) else tuple(np.asarray(value, dtype=np.float64).ravel())
    except (TypeError, ValueError) as e:
        raise _bad(field_name, f"is not a sequence of numbers ({e})") from None
    if len(nums) == 3:
        nums = nums + (1.0, 0.0, 0.0, 0.0)
    if len(nums) != 7:
        raise _bad(field_name, f"expected (x, y, z) or (x, y, z, qw, qx, qy, qz), got {len(nums)} values")
    x, y, z, qw, qx, qy, qz = (float(v) for v in nums)
    return pb.Pose(x=x, y=y, z=z, qw=qw, qx=qx, qy=qy, qz=qz, frame=frame)


def pose_out(p: pb.Pose) -> Pose:
    return Pose(p.x, p.y, p.z, p.qw, p.qx, p.qy, p.qz, p.frame)


def place_in(p: Place, field_name: str) -> pb.Place:
    if isinstance(p, pb.Place):
        return p
    if not isinstance(p, Place):
        raise _bad(field_name, f"expected placedb.Place, got {type(p).__name__}")
    msg = pb.Place(
        id=int(p.id),
        robot_id=p.robot,
        session_id=p.session,
        stamp_ns=int(p.stamp_ns),
        labels=dict(p.labels),
    )
    pose = pose_in(p.pose, f"{field_name}.pose")
    if pose is not None:
        msg.pose.CopyFrom(pose)
    for name, v in p.globals.items():
        msg.global_descriptors[name].values.extend(vector(v, f'{field_name}.global_descriptors["{name}"]'))
    for mod in ("vision", "lidar"):
        f = features_in(getattr(p, mod), f"{field_name}.{mod}")
        if f is not None:
            getattr(msg, mod).CopyFrom(f)
    if p.image is not None:
        msg.image = image_in(p.image, f"{field_name}.image")
    return msg


def _f32(values: Any) -> npt.NDArray[np.float32]:
    return np.array(values, dtype=np.float32)


def features_out(f: pb.LocalFeatures, modality: str, schema: Optional[LocalSchema]) -> Optional[Features]:
    """2-D arrays from a flattened ``LocalFeatures``; None when it is empty."""
    if not (f.keypoints or f.descriptors or f.scores or f.superfeatures):
        return None
    kd = schema.keypoint_dim if schema and schema.keypoint_dim else _KEYPOINT_DIM[modality]
    kp, desc = _f32(f.keypoints), _f32(f.descriptors)
    if len(kp) % kd == 0:
        n = len(kp) // kd
        dd = len(desc) // n if n else (schema.descriptor_dim if schema else 0)
        if n * dd == len(desc):
            kp, desc = kp.reshape(n, kd), desc.reshape(n, dd)
    sf: Optional[npt.NDArray[np.float32]] = None
    if f.superfeatures:
        sf = _f32(f.superfeatures)
        if schema and schema.superfeature_count and len(sf) % schema.superfeature_count == 0:
            sf = sf.reshape(schema.superfeature_count, -1)
    scores = _f32(f.scores) if f.scores else None
    return Features(kp, desc, scores, sf)


def place_out(
    p: pb.Place, vision: Optional[LocalSchema] = None, lidar: Optional[LocalSchema] = None
) -> StoredPlace:
    return StoredPlace(
        robot=p.robot_id,
        session=p.session_id,
        stamp_ns=p.stamp_ns,
        pose=pose_out(p.pose) if p.HasField("pose") else None,
        globals={name: _f32(v.values) for name, v in p.global_descriptors.items()},
        vision=features_out(p.vision, "vision", vision) if p.HasField("vision") else None,
        lidar=features_out(p.lidar, "lidar", lidar) if p.HasField("lidar") else None,
        labels=dict(p.labels),
        id=p.id,
        seq=p.seq,
    )


def timing_out(t: pb.Timing) -> Timing:
    return Timing(t.retrieve_ms, t.rerank_ms, t.total_ms, t.encode_ms)


def hit_out(h: pb.Hit) -> Hit:
    return Hit(
        place_id=h.place_id,
        robot_id=h.robot_id,
        global_distance=h.global_distance,
        score=h.score,
        is_match=h.is_match,
        homography=np.array(h.homography, dtype=np.float64).reshape(3, 3) if len(h.homography) == 9 else None,
        rigid_transform=(
            np.array(h.rigid_transform, dtype=np.float64).reshape(4, 4) if len(h.rigid_transform) == 16 else None
        ),
        session_id=h.session_id,
        stamp_ns=h.stamp_ns,
        pose=pose_out(h.pose) if h.HasField("pose") else None,
        inliers_vision=h.inliers_vision,
        inliers_lidar=h.inliers_lidar,
        superfeature_matches=h.superfeature_matches,
        note=h.note,
    )


def hits_out(hits: Sequence[pb.Hit], timing: Optional[pb.Timing], plan: str = "") -> Hits:
    out = Hits(hit_out(h) for h in hits)
    out.timing = timing_out(timing) if timing is not None else None
    out.plan = plan
    return out


def local_schema_in(value: Any, field_name: str) -> Optional[pb.LocalSchema]:
    if value is None:
        return None
    if isinstance(value, pb.LocalSchema):
        return value
    try:
        s = LocalSchema(*value)
    except TypeError:
        raise _bad(
            field_name,
            "expected (descriptor_dim, keypoint_dim) or "
            "(descriptor_dim, keypoint_dim, superfeature_dim, superfeature_count)",
        ) from None
    return pb.LocalSchema(
        descriptor_dim=int(s.descriptor_dim),
        keypoint_dim=int(s.keypoint_dim),
        superfeature_dim=int(s.superfeature_dim),
        superfeature_count=int(s.superfeature_count),
    )


def local_schema_out(s: pb.LocalSchema) -> Optional[LocalSchema]:
    if not (s.descriptor_dim or s.keypoint_dim or s.superfeature_dim or s.superfeature_count):
        return None
    return LocalSchema(s.descriptor_dim, s.keypoint_dim, s.superfeature_dim, s.superfeature_count)


def map_info_out(m: pb.MapInfo) -> MapInfo:
    return MapInfo(
        name=m.name,
        uid=m.uid,
        place_count=m.place_count,
        last_seq=m.last_seq,
        created_ns=m.created_ns,
        channels={c.name: (c.dim, _METRIC_NAMES.get(c.metric, str(c.metric))) for c in m.schema.channels},
        vision=local_schema_out(m.schema.vision),
        lidar=local_schema_out(m.schema.lidar),
        raw=m,
        encoders={e.name: encoder_out(e) for e in m.schema.encoders},
        channel_encoders={c.name: c.encoder for c in m.schema.channels if c.encoder},
        indexes={c.name: index_out(c.index) for c in m.schema.channels},
    )
