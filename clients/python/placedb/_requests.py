"""A ``QueryRequest`` from :meth:`Client.query`'s arguments (shared with
``LocalizeSession``'s template), each value checked and named in errors."""

from __future__ import annotations

import operator
from typing import Any, Mapping, Optional, Sequence, Tuple

from . import _convert as t
from . import _lidar
from ._closures import uint_of
from ._proto import placedb_pb2 as pb
from ._types import ArrayLike, CloudLike, Error, FeaturesLike, ImageLike, PoseLike

#: ``near=((x, y, z), radius_m)``
Near = Tuple[PoseLike, float]

_QUERY_OPTIONS = {
    "threshold",
    "seed",
    "min_matches_vision",
    "min_matches_lidar",
    "inlier_threshold_vision",
    "inlier_threshold_lidar",
    "ratio_test",
    "superfeature_ratio",
}


def query_request(
    map: str,
    v: Optional[ArrayLike],
    *,
    image: Optional[ImageLike] = None,
    cloud: Optional[CloudLike] = None,
    k: int,
    channel: str,
    rerank: Optional[str],
    vision: Optional[FeaturesLike],
    lidar: Optional[FeaturesLike],
    robots: Optional[Sequence[str]],
    exclude_robots: Optional[Sequence[str]],
    sessions: Optional[Sequence[str]],
    near: Optional[Near],
    stamp_min_ns: int,
    stamp_max_ns: int,
    exclude_recent: Optional[Tuple[str, int]],
    candidates: int,
    modality: Optional[str],
    stamp_ns: int,
    options: Mapping[str, Any],
) -> pb.QueryRequest:
    req = pb.QueryRequest(
        map=map,
        channel=channel,
        k=int(k),
        candidates=int(candidates),
        rerank=t.rerank_of(rerank),
        modality=t.modality_of(modality),
        stamp_ns=int(stamp_ns),
    )
    if v is not None:
        req.global_descriptor.extend(t.vector(v, "global_descriptor"))
    if image is not None:
        req.image = t.image_in(image, "image")
    if cloud is not None:
        req.cloud.CopyFrom(_lidar.cloud_in(cloud, "cloud"))
    for mod, value in (("vision", vision), ("lidar", lidar)):
        f = t.features_in(value, mod)
        if f is not None:
            getattr(req, mod).CopyFrom(f)
    flt = t.filter_in(robots, exclude_robots, sessions, near, stamp_min_ns, stamp_max_ns, exclude_recent)
    if flt.ByteSize():
        req.filter.CopyFrom(flt)
    for name, value in options.items():
        if value is None:
            continue
        if name == "scoring":
            req.scoring = t.scoring_of(value)
        elif name == "exact":
            req.exact = bool(value)
        elif name == "record_closures":
            req.record_closures = bool(value)
        elif name == "from_place":
            req.from_place = uint_of(value, "from_place")
        elif name == "ef_search":
            try:
                n = operator.index(value) if not isinstance(value, bool) else -1
            except TypeError:
                n = -1
            if not 0 <= n < 2**32:  # the range itself (1..4096) is the server's to check
                raise Error("INVALID_ARGUMENT", f"ef_search: is {value!r}; expected an integer in 1..4096")
            req.ef_search = n
        elif name in _QUERY_OPTIONS:
            setattr(req, name, value)
        else:
            raise TypeError(f"query() got an unexpected keyword argument {name!r}")
    return req
