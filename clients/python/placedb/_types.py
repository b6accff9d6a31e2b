"""The plain Python values the client takes and returns (their conversion to and from the
generated ``placedb.v1`` messages is in ``_convert``).

Arrays go in as anything :func:`numpy.asarray` accepts and come out as ``float32``
(descriptors, keypoints) or ``float64`` (poses, homographies, rigid transforms) NumPy
arrays. Local features travel flattened row-major on the wire (``LocalFeatures``); here
they are 2-D arrays with one row per keypoint. Images (``Place.image``, ``query(image=...)``)
are PNG or JPEG file contents: ``bytes`` (or a path, which is read). LiDAR clouds
(``Place.cloud``, ``query(cloud=...)``) are anything :func:`placedb.read_cloud` reads: an
``(N, 3)`` / ``(N, 4)`` array or a ``.npy``, ``.pcd``, ``.ply``, ``.las`` or ``.laz`` path.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Dict, List, Mapping, NamedTuple, Optional, Sequence, Tuple, Union

import numpy as np
import numpy.typing as npt

from ._errors import Error
from ._proto import placedb_pb2 as pb

if TYPE_CHECKING:
    from ._bandwidth import BandwidthBudget
    from ._closures import Closure, ClosureConfig

__all__ = [
    "Error",
    "Pose",
    "Features",
    "LocalSchema",
    "Encoder",
    "LidarEncoder",
    "Place",
    "StoredPlace",
    "Hit",
    "Hits",
    "Timing",
    "MapInfo",
    "Event",
    "LocalizeResult",
]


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


class LidarEncoder(NamedTuple):
    """A weight-free encoder the server runs on point clouds (``MapSchema.lidar_encoders``;
    see ``create_map``). ``kind`` is ``"scan_context"`` (Scan Context, Kim & Kim 2018: a
    ``rings`` x ``sectors`` matrix of the highest point's z + ``sensor_height_m`` per
    polar cell out to ``max_range_m``; its channel is metric ``"l2"`` and may declare dim
    0 for ``rings * sectors``). ``local_features`` also fills the place's LiDAR local
    features with FPFH (33-d) at keypoints, what ``rerank="ransac"`` verifies; the
    map's ``lidar`` schema may then be left out (the server fills ``(33, 3)``).
    ``voxel_m``, ``keypoint_voxel_m``, ``normal_radius_m``, ``feature_radius_m`` and
    ``max_keypoints`` tune FPFH. Zero fields get the server's defaults (20 rings, 60
    sectors, 80 m, 2 m sensor height; voxel 1 m, keypoint cell 2 m, radii 2 m and 3 m,
    512 keypoints), which ``MapInfo.lidar_encoders`` shows.
    """

    name: str
    kind: str = "scan_context"
    rings: int = 0
    sectors: int = 0
    max_range_m: float = 0.0
    local_features: bool = False
    sensor_height_m: float = 0.0
    voxel_m: float = 0.0
    keypoint_voxel_m: float = 0.0
    normal_radius_m: float = 0.0
    feature_radius_m: float = 0.0
    max_keypoints: int = 0


#: A point cloud as a caller may give it: an ``(N, 3)`` array of x, y, z (metres, sensor
#: frame), ``(N, 4)`` with intensity, a ``(points, intensity)`` pair as
#: :func:`placedb.read_cloud` returns, or the path of a ``.npy``, ``.pcd``, ``.ply``,
#: ``.las`` or ``.laz`` file.
CloudLike = Union[ArrayLike, Tuple[ArrayLike, Optional[ArrayLike]], str, "os.PathLike[str]"]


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
    so leave those out; the image itself is not stored. ``cloud`` (a LiDAR scan in the
    sensor frame, anything :func:`placedb.read_cloud` accepts) does the same with the
    map's LiDAR encoders: it fills their channels (and ``lidar`` if one has
    local_features); it is not stored either.
    ``id`` 0 asks the server to assign one on add; ``seq`` is set by the server.
    ``locals_deferred`` marks a place stored without its local features, which its robot
    keeps on board and uploads when the server asks (a map with a ``budget``; see
    :class:`placedb.BudgetSession`); the server clears it once they arrive.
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
    cloud: Optional[CloudLike] = None
    locals_deferred: bool = False


@dataclass
class StoredPlace(Place):
    """A place as the server returns it (``get_place``, ``watch``): the same fields as
    :class:`Place`, always in their normalised types — a :class:`Pose`, ``float32``
    descriptor arrays, :class:`Features` with 2-D arrays (None for a modality without
    features), and ``id`` and ``seq`` set; ``image`` and ``cloud`` are always None (the
    server keeps what its encoders made of an image or a cloud, not the input)."""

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
    default; when neither is set, 0.5 for a geometric LiDAR score and never
    otherwise). ``homography`` (3 × 3, query pixels → place pixels) and
    ``rigid_transform`` (4 × 4, query frame → place frame) are set when RANSAC verified that modality, else None. ``yaw_rad`` is set on
    a Scan Context channel: the yaw (radians, about +z, query frame → place frame) of
    the column shift that best aligns the two matrices: a whole number of sectors (6° at
    60), so within about a sector of the truth; None elsewhere. ``overlap`` (0 to 1) is
    set when RANSAC found a LiDAR transform: the share of the place's keypoints that lie
    on the query's surface once aligned. ``note`` says why a part scored 0.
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
    yaw_rad: Optional[float] = None
    overlap: Optional[float] = None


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
    :class:`Encoder`, ``lidar_encoders`` each LiDAR encoder's to its :class:`LidarEncoder`
    (with the defaults the server filled in), and ``channel_encoders`` each channel
    filled by one (of either kind) to the encoder's name. ``indexes`` maps each channel
    to its retrieval index as the server echoes it, ``{"kind": "exact" | "hnsw", "m":
    ..., "ef_construction": ..., "ef_search": ...}`` (the HNSW defaults filled in; all 0
    for ``"exact"``), the form ``create_map(index=...)`` takes. ``closures`` is the
    map's :class:`ClosureConfig` as stored (None when its schema sets none), ``budget``
    its :class:`BandwidthBudget` (None without one). ``raw`` is
    the ``placedb.v1.MapInfo`` message.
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
    lidar_encoders: Dict[str, LidarEncoder] = field(default_factory=dict)
    closures: Optional[ClosureConfig] = None
    budget: Optional[BandwidthBudget] = None


@dataclass
class Event:
    """One change of a map, from ``watch``: ``kind`` is ``"added"`` or ``"deleted"``."""

    seq: int
    kind: str
    place: Optional[StoredPlace]


@dataclass
class LocalizeResult:
    """The answer to one keyframe of a ``localize`` session; ``place_id`` is the id the
    keyframe was stored under (0 unless it was sent with ``add=True``); ``closures`` lists
    the :class:`Closure` objects its verified hits became, with their states now (a new
    one is usually ``"pending"``). ``for_place`` is the keyframe (place id) the answer is
    about: under a budget (:class:`placedb.BudgetSession`) a keyframe's direct answer has
    ``place_id == for_place`` and unverified global hits, and its verified hits come later
    in a result of their own with ``place_id`` 0 and ``for_place`` set. ``replayed``: the
    keyframe's ``idempotency_key`` was stored already, so nothing was queried or added."""

    hits: Hits
    place_id: int
    timing: Optional[Timing] = None
    closures: List[Closure] = field(default_factory=list)
    for_place: int = 0
    replayed: bool = False
