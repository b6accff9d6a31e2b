"""Conversion of the LiDAR parts (``LidarEncoder``, point clouds) to and from the
``placedb.v1`` messages, with the checks that name the field; ``_convert`` re-exports them.
"""

from __future__ import annotations

from typing import Any, Dict, Mapping

import numpy as np

from . import _clouds
from ._checks import _bad, _choice
from ._proto import placedb_pb2 as pb
from ._types import CloudLike, LidarEncoder

_LIDAR_KINDS = {"scan_context": pb.LIDAR_SCAN_CONTEXT}
_LIDAR_KIND_NAMES = {v: k for k, v in _LIDAR_KINDS.items()}
_LIDAR_METRES = ("max_range_m", "sensor_height_m", "voxel_m", "keypoint_voxel_m", "normal_radius_m", "feature_radius_m")


def lidar_kind_of(value: Any, field_name: str) -> Any:
    if isinstance(value, int) and not isinstance(value, bool) and value in _LIDAR_KIND_NAMES:
        return value
    if isinstance(value, str) and value.upper().startswith("LIDAR_"):
        value = value[len("LIDAR_") :]
    return _choice(_LIDAR_KINDS, value, field_name)


def lidar_encoder_in(value: Any, field_name: str) -> pb.LidarEncoder:
    """A ``placedb.v1.LidarEncoder`` from a :class:`LidarEncoder`, a mapping of its fields
    or the message itself (``kind`` defaults to ``"scan_context"``, the rest to 0: the
    server's defaults)."""
    if isinstance(value, pb.LidarEncoder):
        return value
    if isinstance(value, LidarEncoder):
        fields: Dict[str, Any] = value._asdict()
    elif isinstance(value, Mapping):
        fields = dict(value)
    else:
        raise _bad(field_name, f"expected placedb.LidarEncoder or a dict of its fields, got {type(value).__name__}")
    unknown = sorted(set(fields) - set(LidarEncoder._fields))
    if unknown:
        raise _bad(field_name, f"unknown field(s) {', '.join(unknown)}; expected {', '.join(LidarEncoder._fields)}")
    if "name" not in fields:
        raise _bad(field_name, "name is missing")
    e = LidarEncoder(**fields)
    msg = pb.LidarEncoder(
        name=str(e.name), kind=lidar_kind_of(e.kind, f"{field_name}.kind"), local_features=bool(e.local_features)
    )
    for name in ("rings", "sectors", "max_keypoints"):
        v = getattr(e, name)
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not 0 <= v < 2**32:
            raise _bad(f"{field_name}.{name}", f"is {v!r}; expected a non-negative integer (0: the default)")
        setattr(msg, name, int(v))
    for name in _LIDAR_METRES:
        try:
            setattr(msg, name, float(getattr(e, name)))
        except (TypeError, ValueError):
            raise _bad(f"{field_name}.{name}", f"is {getattr(e, name)!r}; expected metres (0: the default)") from None
    return msg


def lidar_encoder_out(e: pb.LidarEncoder) -> LidarEncoder:
    return LidarEncoder(
        name=e.name,
        kind=_LIDAR_KIND_NAMES.get(e.kind, str(e.kind)),
        rings=e.rings,
        sectors=e.sectors,
        max_range_m=e.max_range_m,
        local_features=e.local_features,
        sensor_height_m=e.sensor_height_m,
        voxel_m=e.voxel_m,
        keypoint_voxel_m=e.keypoint_voxel_m,
        normal_radius_m=e.normal_radius_m,
        feature_radius_m=e.feature_radius_m,
        max_keypoints=e.max_keypoints,
    )


def cloud_in(value: CloudLike, field_name: str) -> pb.PointCloud:
    """A ``placedb.v1.PointCloud`` from anything :func:`placedb.read_cloud` reads (or the
    message itself, sent as it is)."""
    if isinstance(value, pb.PointCloud):
        return value
    points, intensity = _clouds.load(value, field_name)
    if not len(points):
        raise _bad(f"{field_name}.points", "is empty (no points)")
    msg = pb.PointCloud(points=points.reshape(-1).tolist())
    if intensity is not None:
        msg.intensity.extend(intensity.tolist())
    return msg
