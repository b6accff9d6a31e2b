"""Conversion of the client's plain values (``_types``) to and from the generated
``placedb.v1`` messages, with the checks that name the field a bad value came in.

Private: the client calls these; users see only the types and :class:`Error`.
"""

from __future__ import annotations

import os
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np
import numpy.typing as npt

from ._bandwidth import budget_out
from ._checks import _bad, _choice
from ._closures import closure_config_out
from ._lidar import cloud_in, lidar_encoder_out
from ._proto import placedb_pb2 as pb
from ._types import (
    ArrayLike,
    Encoder,
    Error,
    Features,
    FeaturesLike,
    Hit,
    Hits,
    LocalSchema,
    MapInfo,
    Place,
    Pose,
    PoseLike,
    StoredPlace,
    Timing,
)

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
_SCORING = {None: pb.SCORING_DEFAULT, "default": pb.SCORING_DEFAULT, "fused": pb.SCORING_FUSED,
            "normalized": pb.SCORING_NORMALIZED, "count": pb.SCORING_COUNT, "geometric": pb.SCORING_GEOMETRIC}
# Keypoint dimensions the server accepts (schema validation): 2-D pixels, 3-D points.
_KEYPOINT_DIM = {"vision": 2, "lidar": 3}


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
        locals_deferred=bool(p.locals_deferred),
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
    if p.cloud is not None:
        msg.cloud.CopyFrom(cloud_in(p.cloud, f"{field_name}.cloud"))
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
        locals_deferred=p.locals_deferred,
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
        yaw_rad=h.yaw_rad if h.HasField("yaw_rad") else None,
        overlap=h.overlap if h.HasField("overlap") else None,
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
        lidar_encoders={e.name: lidar_encoder_out(e) for e in m.schema.lidar_encoders},
        closures=closure_config_out(m.schema.closures) if m.schema.HasField("closures") else None,
        budget=budget_out(m.schema.budget) if m.schema.HasField("budget") else None,
    )


def filter_in(
    robots: Optional[Sequence[str]],
    exclude_robots: Optional[Sequence[str]],
    sessions: Optional[Sequence[str]],
    near: Optional[Tuple[PoseLike, float]],
    stamp_min_ns: int,
    stamp_max_ns: int,
    exclude_recent: Optional[Tuple[str, int]],
) -> pb.Filter:
    """A query's filter from ``Client.query``'s keywords (empty when none is set)."""
    flt = pb.Filter(
        robots=list(robots or ()),
        exclude_robots=list(exclude_robots or ()),
        sessions=list(sessions or ()),
        stamp_min_ns=int(stamp_min_ns),
        stamp_max_ns=int(stamp_max_ns),
    )
    if near is not None:
        try:
            center, radius = near
        except (TypeError, ValueError):
            raise Error("INVALID_ARGUMENT", "filter.near: expected ((x, y, z), radius_m)") from None
        flt.near.center.CopyFrom(pose_in(center, "filter.near.center") or pb.Pose())
        flt.near.radius_m = float(radius)
    if exclude_recent is not None:
        robot, window_ns = exclude_recent
        flt.exclude_recent.robot_id = robot
        flt.exclude_recent.window_ns = int(window_ns)
    return flt
