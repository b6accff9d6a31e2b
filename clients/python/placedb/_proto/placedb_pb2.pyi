from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Metric(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    METRIC_UNSPECIFIED: _ClassVar[Metric]
    METRIC_L2: _ClassVar[Metric]
    METRIC_COSINE: _ClassVar[Metric]
    METRIC_INNER_PRODUCT: _ClassVar[Metric]

class IndexKind(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    INDEX_EXACT: _ClassVar[IndexKind]
    INDEX_HNSW: _ClassVar[IndexKind]

class Pooling(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    POOLING_NONE: _ClassVar[Pooling]
    POOLING_CLS: _ClassVar[Pooling]
    POOLING_MEAN: _ClassVar[Pooling]
    POOLING_GEM: _ClassVar[Pooling]

class LidarEncoderKind(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    LIDAR_ENCODER_KIND_UNSPECIFIED: _ClassVar[LidarEncoderKind]
    LIDAR_SCAN_CONTEXT: _ClassVar[LidarEncoderKind]

class Scoring(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    SCORING_DEFAULT: _ClassVar[Scoring]
    SCORING_FUSED: _ClassVar[Scoring]
    SCORING_NORMALIZED: _ClassVar[Scoring]
    SCORING_COUNT: _ClassVar[Scoring]
    SCORING_GEOMETRIC: _ClassVar[Scoring]

class Rerank(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    RERANK_NONE: _ClassVar[Rerank]
    RERANK_RANSAC: _ClassVar[Rerank]
    RERANK_SUPERFEATURES: _ClassVar[Rerank]

class Modality(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    MODALITY_BOTH: _ClassVar[Modality]
    MODALITY_VISION: _ClassVar[Modality]
    MODALITY_LIDAR: _ClassVar[Modality]

class EventKind(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    EVENT_UNSPECIFIED: _ClassVar[EventKind]
    EVENT_ADDED: _ClassVar[EventKind]
    EVENT_DELETED: _ClassVar[EventKind]

class ClosureState(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    CLOSURE_STATE_UNSPECIFIED: _ClassVar[ClosureState]
    CLOSURE_PENDING: _ClassVar[ClosureState]
    CLOSURE_ACCEPTED: _ClassVar[ClosureState]
    CLOSURE_REJECTED: _ClassVar[ClosureState]
    CLOSURE_REVOKED: _ClassVar[ClosureState]

class AlignmentState(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    ALIGNMENT_STATE_UNSPECIFIED: _ClassVar[AlignmentState]
    ALIGNMENT_UNALIGNED: _ClassVar[AlignmentState]
    ALIGNMENT_ALIGNED: _ClassVar[AlignmentState]
    ALIGNMENT_AMBIGUOUS: _ClassVar[AlignmentState]
METRIC_UNSPECIFIED: Metric
METRIC_L2: Metric
METRIC_COSINE: Metric
METRIC_INNER_PRODUCT: Metric
INDEX_EXACT: IndexKind
INDEX_HNSW: IndexKind
POOLING_NONE: Pooling
POOLING_CLS: Pooling
POOLING_MEAN: Pooling
POOLING_GEM: Pooling
LIDAR_ENCODER_KIND_UNSPECIFIED: LidarEncoderKind
LIDAR_SCAN_CONTEXT: LidarEncoderKind
SCORING_DEFAULT: Scoring
SCORING_FUSED: Scoring
SCORING_NORMALIZED: Scoring
SCORING_COUNT: Scoring
SCORING_GEOMETRIC: Scoring
RERANK_NONE: Rerank
RERANK_RANSAC: Rerank
RERANK_SUPERFEATURES: Rerank
MODALITY_BOTH: Modality
MODALITY_VISION: Modality
MODALITY_LIDAR: Modality
EVENT_UNSPECIFIED: EventKind
EVENT_ADDED: EventKind
EVENT_DELETED: EventKind
CLOSURE_STATE_UNSPECIFIED: ClosureState
CLOSURE_PENDING: ClosureState
CLOSURE_ACCEPTED: ClosureState
CLOSURE_REJECTED: ClosureState
CLOSURE_REVOKED: ClosureState
ALIGNMENT_STATE_UNSPECIFIED: AlignmentState
ALIGNMENT_UNALIGNED: AlignmentState
ALIGNMENT_ALIGNED: AlignmentState
ALIGNMENT_AMBIGUOUS: AlignmentState

class DescriptorChannel(_message.Message):
    __slots__ = ("name", "dim", "metric", "encoder", "index")
    NAME_FIELD_NUMBER: _ClassVar[int]
    DIM_FIELD_NUMBER: _ClassVar[int]
    METRIC_FIELD_NUMBER: _ClassVar[int]
    ENCODER_FIELD_NUMBER: _ClassVar[int]
    INDEX_FIELD_NUMBER: _ClassVar[int]
    name: str
    dim: int
    metric: Metric
    encoder: str
    index: Index
    def __init__(self, name: _Optional[str] = ..., dim: _Optional[int] = ..., metric: _Optional[_Union[Metric, str]] = ..., encoder: _Optional[str] = ..., index: _Optional[_Union[Index, _Mapping]] = ...) -> None: ...

class Index(_message.Message):
    __slots__ = ("kind", "m", "ef_construction", "ef_search")
    KIND_FIELD_NUMBER: _ClassVar[int]
    M_FIELD_NUMBER: _ClassVar[int]
    EF_CONSTRUCTION_FIELD_NUMBER: _ClassVar[int]
    EF_SEARCH_FIELD_NUMBER: _ClassVar[int]
    kind: IndexKind
    m: int
    ef_construction: int
    ef_search: int
    def __init__(self, kind: _Optional[_Union[IndexKind, str]] = ..., m: _Optional[int] = ..., ef_construction: _Optional[int] = ..., ef_search: _Optional[int] = ...) -> None: ...

class Encoder(_message.Message):
    __slots__ = ("name", "model", "input", "output", "width", "height", "mean", "std", "pooling", "normalize", "local_features")
    NAME_FIELD_NUMBER: _ClassVar[int]
    MODEL_FIELD_NUMBER: _ClassVar[int]
    INPUT_FIELD_NUMBER: _ClassVar[int]
    OUTPUT_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    MEAN_FIELD_NUMBER: _ClassVar[int]
    STD_FIELD_NUMBER: _ClassVar[int]
    POOLING_FIELD_NUMBER: _ClassVar[int]
    NORMALIZE_FIELD_NUMBER: _ClassVar[int]
    LOCAL_FEATURES_FIELD_NUMBER: _ClassVar[int]
    name: str
    model: str
    input: str
    output: str
    width: int
    height: int
    mean: _containers.RepeatedScalarFieldContainer[float]
    std: _containers.RepeatedScalarFieldContainer[float]
    pooling: Pooling
    normalize: bool
    local_features: bool
    def __init__(self, name: _Optional[str] = ..., model: _Optional[str] = ..., input: _Optional[str] = ..., output: _Optional[str] = ..., width: _Optional[int] = ..., height: _Optional[int] = ..., mean: _Optional[_Iterable[float]] = ..., std: _Optional[_Iterable[float]] = ..., pooling: _Optional[_Union[Pooling, str]] = ..., normalize: _Optional[bool] = ..., local_features: _Optional[bool] = ...) -> None: ...

class LidarEncoder(_message.Message):
    __slots__ = ("name", "kind", "rings", "sectors", "max_range_m", "local_features", "sensor_height_m", "voxel_m", "keypoint_voxel_m", "normal_radius_m", "feature_radius_m", "max_keypoints")
    NAME_FIELD_NUMBER: _ClassVar[int]
    KIND_FIELD_NUMBER: _ClassVar[int]
    RINGS_FIELD_NUMBER: _ClassVar[int]
    SECTORS_FIELD_NUMBER: _ClassVar[int]
    MAX_RANGE_M_FIELD_NUMBER: _ClassVar[int]
    LOCAL_FEATURES_FIELD_NUMBER: _ClassVar[int]
    SENSOR_HEIGHT_M_FIELD_NUMBER: _ClassVar[int]
    VOXEL_M_FIELD_NUMBER: _ClassVar[int]
    KEYPOINT_VOXEL_M_FIELD_NUMBER: _ClassVar[int]
    NORMAL_RADIUS_M_FIELD_NUMBER: _ClassVar[int]
    FEATURE_RADIUS_M_FIELD_NUMBER: _ClassVar[int]
    MAX_KEYPOINTS_FIELD_NUMBER: _ClassVar[int]
    name: str
    kind: LidarEncoderKind
    rings: int
    sectors: int
    max_range_m: float
    local_features: bool
    sensor_height_m: float
    voxel_m: float
    keypoint_voxel_m: float
    normal_radius_m: float
    feature_radius_m: float
    max_keypoints: int
    def __init__(self, name: _Optional[str] = ..., kind: _Optional[_Union[LidarEncoderKind, str]] = ..., rings: _Optional[int] = ..., sectors: _Optional[int] = ..., max_range_m: _Optional[float] = ..., local_features: _Optional[bool] = ..., sensor_height_m: _Optional[float] = ..., voxel_m: _Optional[float] = ..., keypoint_voxel_m: _Optional[float] = ..., normal_radius_m: _Optional[float] = ..., feature_radius_m: _Optional[float] = ..., max_keypoints: _Optional[int] = ...) -> None: ...

class PointCloud(_message.Message):
    __slots__ = ("points", "intensity")
    POINTS_FIELD_NUMBER: _ClassVar[int]
    INTENSITY_FIELD_NUMBER: _ClassVar[int]
    points: _containers.RepeatedScalarFieldContainer[float]
    intensity: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, points: _Optional[_Iterable[float]] = ..., intensity: _Optional[_Iterable[float]] = ...) -> None: ...

class LocalSchema(_message.Message):
    __slots__ = ("descriptor_dim", "keypoint_dim", "superfeature_dim", "superfeature_count")
    DESCRIPTOR_DIM_FIELD_NUMBER: _ClassVar[int]
    KEYPOINT_DIM_FIELD_NUMBER: _ClassVar[int]
    SUPERFEATURE_DIM_FIELD_NUMBER: _ClassVar[int]
    SUPERFEATURE_COUNT_FIELD_NUMBER: _ClassVar[int]
    descriptor_dim: int
    keypoint_dim: int
    superfeature_dim: int
    superfeature_count: int
    def __init__(self, descriptor_dim: _Optional[int] = ..., keypoint_dim: _Optional[int] = ..., superfeature_dim: _Optional[int] = ..., superfeature_count: _Optional[int] = ...) -> None: ...

class RerankDefaults(_message.Message):
    __slots__ = ("threshold", "min_matches_vision", "min_matches_lidar", "inlier_threshold_vision", "inlier_threshold_lidar", "ratio_test", "superfeature_ratio", "scoring", "scoring_ransac", "scoring_superfeatures")
    THRESHOLD_FIELD_NUMBER: _ClassVar[int]
    MIN_MATCHES_VISION_FIELD_NUMBER: _ClassVar[int]
    MIN_MATCHES_LIDAR_FIELD_NUMBER: _ClassVar[int]
    INLIER_THRESHOLD_VISION_FIELD_NUMBER: _ClassVar[int]
    INLIER_THRESHOLD_LIDAR_FIELD_NUMBER: _ClassVar[int]
    RATIO_TEST_FIELD_NUMBER: _ClassVar[int]
    SUPERFEATURE_RATIO_FIELD_NUMBER: _ClassVar[int]
    SCORING_FIELD_NUMBER: _ClassVar[int]
    SCORING_RANSAC_FIELD_NUMBER: _ClassVar[int]
    SCORING_SUPERFEATURES_FIELD_NUMBER: _ClassVar[int]
    threshold: float
    min_matches_vision: int
    min_matches_lidar: int
    inlier_threshold_vision: float
    inlier_threshold_lidar: float
    ratio_test: float
    superfeature_ratio: float
    scoring: Scoring
    scoring_ransac: Scoring
    scoring_superfeatures: Scoring
    def __init__(self, threshold: _Optional[float] = ..., min_matches_vision: _Optional[int] = ..., min_matches_lidar: _Optional[int] = ..., inlier_threshold_vision: _Optional[float] = ..., inlier_threshold_lidar: _Optional[float] = ..., ratio_test: _Optional[float] = ..., superfeature_ratio: _Optional[float] = ..., scoring: _Optional[_Union[Scoring, str]] = ..., scoring_ransac: _Optional[_Union[Scoring, str]] = ..., scoring_superfeatures: _Optional[_Union[Scoring, str]] = ...) -> None: ...

class MapSchema(_message.Message):
    __slots__ = ("channels", "vision", "lidar", "defaults", "encoders", "lidar_encoders", "closures", "budget")
    CHANNELS_FIELD_NUMBER: _ClassVar[int]
    VISION_FIELD_NUMBER: _ClassVar[int]
    LIDAR_FIELD_NUMBER: _ClassVar[int]
    DEFAULTS_FIELD_NUMBER: _ClassVar[int]
    ENCODERS_FIELD_NUMBER: _ClassVar[int]
    LIDAR_ENCODERS_FIELD_NUMBER: _ClassVar[int]
    CLOSURES_FIELD_NUMBER: _ClassVar[int]
    BUDGET_FIELD_NUMBER: _ClassVar[int]
    channels: _containers.RepeatedCompositeFieldContainer[DescriptorChannel]
    vision: LocalSchema
    lidar: LocalSchema
    defaults: RerankDefaults
    encoders: _containers.RepeatedCompositeFieldContainer[Encoder]
    lidar_encoders: _containers.RepeatedCompositeFieldContainer[LidarEncoder]
    closures: ClosureConfig
    budget: BandwidthBudget
    def __init__(self, channels: _Optional[_Iterable[_Union[DescriptorChannel, _Mapping]]] = ..., vision: _Optional[_Union[LocalSchema, _Mapping]] = ..., lidar: _Optional[_Union[LocalSchema, _Mapping]] = ..., defaults: _Optional[_Union[RerankDefaults, _Mapping]] = ..., encoders: _Optional[_Iterable[_Union[Encoder, _Mapping]]] = ..., lidar_encoders: _Optional[_Iterable[_Union[LidarEncoder, _Mapping]]] = ..., closures: _Optional[_Union[ClosureConfig, _Mapping]] = ..., budget: _Optional[_Union[BandwidthBudget, _Mapping]] = ...) -> None: ...

class BandwidthBudget(_message.Message):
    __slots__ = ("verifications_per_period", "period_s", "uplink_bytes_per_s")
    VERIFICATIONS_PER_PERIOD_FIELD_NUMBER: _ClassVar[int]
    PERIOD_S_FIELD_NUMBER: _ClassVar[int]
    UPLINK_BYTES_PER_S_FIELD_NUMBER: _ClassVar[int]
    verifications_per_period: int
    period_s: float
    uplink_bytes_per_s: int
    def __init__(self, verifications_per_period: _Optional[int] = ..., period_s: _Optional[float] = ..., uplink_bytes_per_s: _Optional[int] = ...) -> None: ...

class MapInfo(_message.Message):
    __slots__ = ("name", "schema", "place_count", "last_seq", "created_ns", "uid")
    NAME_FIELD_NUMBER: _ClassVar[int]
    SCHEMA_FIELD_NUMBER: _ClassVar[int]
    PLACE_COUNT_FIELD_NUMBER: _ClassVar[int]
    LAST_SEQ_FIELD_NUMBER: _ClassVar[int]
    CREATED_NS_FIELD_NUMBER: _ClassVar[int]
    UID_FIELD_NUMBER: _ClassVar[int]
    name: str
    schema: MapSchema
    place_count: int
    last_seq: int
    created_ns: int
    uid: int
    def __init__(self, name: _Optional[str] = ..., schema: _Optional[_Union[MapSchema, _Mapping]] = ..., place_count: _Optional[int] = ..., last_seq: _Optional[int] = ..., created_ns: _Optional[int] = ..., uid: _Optional[int] = ...) -> None: ...

class CreateMapRequest(_message.Message):
    __slots__ = ("name", "schema")
    NAME_FIELD_NUMBER: _ClassVar[int]
    SCHEMA_FIELD_NUMBER: _ClassVar[int]
    name: str
    schema: MapSchema
    def __init__(self, name: _Optional[str] = ..., schema: _Optional[_Union[MapSchema, _Mapping]] = ...) -> None: ...

class GetMapRequest(_message.Message):
    __slots__ = ("name",)
    NAME_FIELD_NUMBER: _ClassVar[int]
    name: str
    def __init__(self, name: _Optional[str] = ...) -> None: ...

class ListMapsRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class ListMapsResponse(_message.Message):
    __slots__ = ("maps",)
    MAPS_FIELD_NUMBER: _ClassVar[int]
    maps: _containers.RepeatedCompositeFieldContainer[MapInfo]
    def __init__(self, maps: _Optional[_Iterable[_Union[MapInfo, _Mapping]]] = ...) -> None: ...

class DeleteMapRequest(_message.Message):
    __slots__ = ("name",)
    NAME_FIELD_NUMBER: _ClassVar[int]
    name: str
    def __init__(self, name: _Optional[str] = ...) -> None: ...

class DeleteMapResponse(_message.Message):
    __slots__ = ("deleted",)
    DELETED_FIELD_NUMBER: _ClassVar[int]
    deleted: bool
    def __init__(self, deleted: _Optional[bool] = ...) -> None: ...

class Vector(_message.Message):
    __slots__ = ("values",)
    VALUES_FIELD_NUMBER: _ClassVar[int]
    values: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, values: _Optional[_Iterable[float]] = ...) -> None: ...

class Pose(_message.Message):
    __slots__ = ("x", "y", "z", "qw", "qx", "qy", "qz", "frame")
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    Z_FIELD_NUMBER: _ClassVar[int]
    QW_FIELD_NUMBER: _ClassVar[int]
    QX_FIELD_NUMBER: _ClassVar[int]
    QY_FIELD_NUMBER: _ClassVar[int]
    QZ_FIELD_NUMBER: _ClassVar[int]
    FRAME_FIELD_NUMBER: _ClassVar[int]
    x: float
    y: float
    z: float
    qw: float
    qx: float
    qy: float
    qz: float
    frame: str
    def __init__(self, x: _Optional[float] = ..., y: _Optional[float] = ..., z: _Optional[float] = ..., qw: _Optional[float] = ..., qx: _Optional[float] = ..., qy: _Optional[float] = ..., qz: _Optional[float] = ..., frame: _Optional[str] = ...) -> None: ...

class LocalFeatures(_message.Message):
    __slots__ = ("keypoints", "descriptors", "scores", "superfeatures")
    KEYPOINTS_FIELD_NUMBER: _ClassVar[int]
    DESCRIPTORS_FIELD_NUMBER: _ClassVar[int]
    SCORES_FIELD_NUMBER: _ClassVar[int]
    SUPERFEATURES_FIELD_NUMBER: _ClassVar[int]
    keypoints: _containers.RepeatedScalarFieldContainer[float]
    descriptors: _containers.RepeatedScalarFieldContainer[float]
    scores: _containers.RepeatedScalarFieldContainer[float]
    superfeatures: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, keypoints: _Optional[_Iterable[float]] = ..., descriptors: _Optional[_Iterable[float]] = ..., scores: _Optional[_Iterable[float]] = ..., superfeatures: _Optional[_Iterable[float]] = ...) -> None: ...

class Place(_message.Message):
    __slots__ = ("id", "robot_id", "session_id", "stamp_ns", "pose", "global_descriptors", "vision", "lidar", "labels", "seq", "image", "cloud", "locals_deferred")
    class GlobalDescriptorsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: Vector
        def __init__(self, key: _Optional[str] = ..., value: _Optional[_Union[Vector, _Mapping]] = ...) -> None: ...
    class LabelsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: str
        def __init__(self, key: _Optional[str] = ..., value: _Optional[str] = ...) -> None: ...
    ID_FIELD_NUMBER: _ClassVar[int]
    ROBOT_ID_FIELD_NUMBER: _ClassVar[int]
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    STAMP_NS_FIELD_NUMBER: _ClassVar[int]
    POSE_FIELD_NUMBER: _ClassVar[int]
    GLOBAL_DESCRIPTORS_FIELD_NUMBER: _ClassVar[int]
    VISION_FIELD_NUMBER: _ClassVar[int]
    LIDAR_FIELD_NUMBER: _ClassVar[int]
    LABELS_FIELD_NUMBER: _ClassVar[int]
    SEQ_FIELD_NUMBER: _ClassVar[int]
    IMAGE_FIELD_NUMBER: _ClassVar[int]
    CLOUD_FIELD_NUMBER: _ClassVar[int]
    LOCALS_DEFERRED_FIELD_NUMBER: _ClassVar[int]
    id: int
    robot_id: str
    session_id: str
    stamp_ns: int
    pose: Pose
    global_descriptors: _containers.MessageMap[str, Vector]
    vision: LocalFeatures
    lidar: LocalFeatures
    labels: _containers.ScalarMap[str, str]
    seq: int
    image: bytes
    cloud: PointCloud
    locals_deferred: bool
    def __init__(self, id: _Optional[int] = ..., robot_id: _Optional[str] = ..., session_id: _Optional[str] = ..., stamp_ns: _Optional[int] = ..., pose: _Optional[_Union[Pose, _Mapping]] = ..., global_descriptors: _Optional[_Mapping[str, Vector]] = ..., vision: _Optional[_Union[LocalFeatures, _Mapping]] = ..., lidar: _Optional[_Union[LocalFeatures, _Mapping]] = ..., labels: _Optional[_Mapping[str, str]] = ..., seq: _Optional[int] = ..., image: _Optional[bytes] = ..., cloud: _Optional[_Union[PointCloud, _Mapping]] = ..., locals_deferred: _Optional[bool] = ...) -> None: ...

class AddPlacesRequest(_message.Message):
    __slots__ = ("map", "places", "idempotency_key")
    MAP_FIELD_NUMBER: _ClassVar[int]
    PLACES_FIELD_NUMBER: _ClassVar[int]
    IDEMPOTENCY_KEY_FIELD_NUMBER: _ClassVar[int]
    map: str
    places: _containers.RepeatedCompositeFieldContainer[Place]
    idempotency_key: str
    def __init__(self, map: _Optional[str] = ..., places: _Optional[_Iterable[_Union[Place, _Mapping]]] = ..., idempotency_key: _Optional[str] = ...) -> None: ...

class AddPlacesResponse(_message.Message):
    __slots__ = ("ids", "last_seq")
    IDS_FIELD_NUMBER: _ClassVar[int]
    LAST_SEQ_FIELD_NUMBER: _ClassVar[int]
    ids: _containers.RepeatedScalarFieldContainer[int]
    last_seq: int
    def __init__(self, ids: _Optional[_Iterable[int]] = ..., last_seq: _Optional[int] = ...) -> None: ...

class GetPlaceRequest(_message.Message):
    __slots__ = ("map", "id")
    MAP_FIELD_NUMBER: _ClassVar[int]
    ID_FIELD_NUMBER: _ClassVar[int]
    map: str
    id: int
    def __init__(self, map: _Optional[str] = ..., id: _Optional[int] = ...) -> None: ...

class DeletePlacesRequest(_message.Message):
    __slots__ = ("map", "ids")
    MAP_FIELD_NUMBER: _ClassVar[int]
    IDS_FIELD_NUMBER: _ClassVar[int]
    map: str
    ids: _containers.RepeatedScalarFieldContainer[int]
    def __init__(self, map: _Optional[str] = ..., ids: _Optional[_Iterable[int]] = ...) -> None: ...

class DeletePlacesResponse(_message.Message):
    __slots__ = ("deleted", "last_seq")
    DELETED_FIELD_NUMBER: _ClassVar[int]
    LAST_SEQ_FIELD_NUMBER: _ClassVar[int]
    deleted: int
    last_seq: int
    def __init__(self, deleted: _Optional[int] = ..., last_seq: _Optional[int] = ...) -> None: ...

class ExcludeRecent(_message.Message):
    __slots__ = ("robot_id", "window_ns")
    ROBOT_ID_FIELD_NUMBER: _ClassVar[int]
    WINDOW_NS_FIELD_NUMBER: _ClassVar[int]
    robot_id: str
    window_ns: int
    def __init__(self, robot_id: _Optional[str] = ..., window_ns: _Optional[int] = ...) -> None: ...

class Near(_message.Message):
    __slots__ = ("center", "radius_m")
    CENTER_FIELD_NUMBER: _ClassVar[int]
    RADIUS_M_FIELD_NUMBER: _ClassVar[int]
    center: Pose
    radius_m: float
    def __init__(self, center: _Optional[_Union[Pose, _Mapping]] = ..., radius_m: _Optional[float] = ...) -> None: ...

class Filter(_message.Message):
    __slots__ = ("robots", "exclude_robots", "sessions", "stamp_min_ns", "stamp_max_ns", "exclude_recent", "near")
    ROBOTS_FIELD_NUMBER: _ClassVar[int]
    EXCLUDE_ROBOTS_FIELD_NUMBER: _ClassVar[int]
    SESSIONS_FIELD_NUMBER: _ClassVar[int]
    STAMP_MIN_NS_FIELD_NUMBER: _ClassVar[int]
    STAMP_MAX_NS_FIELD_NUMBER: _ClassVar[int]
    EXCLUDE_RECENT_FIELD_NUMBER: _ClassVar[int]
    NEAR_FIELD_NUMBER: _ClassVar[int]
    robots: _containers.RepeatedScalarFieldContainer[str]
    exclude_robots: _containers.RepeatedScalarFieldContainer[str]
    sessions: _containers.RepeatedScalarFieldContainer[str]
    stamp_min_ns: int
    stamp_max_ns: int
    exclude_recent: ExcludeRecent
    near: Near
    def __init__(self, robots: _Optional[_Iterable[str]] = ..., exclude_robots: _Optional[_Iterable[str]] = ..., sessions: _Optional[_Iterable[str]] = ..., stamp_min_ns: _Optional[int] = ..., stamp_max_ns: _Optional[int] = ..., exclude_recent: _Optional[_Union[ExcludeRecent, _Mapping]] = ..., near: _Optional[_Union[Near, _Mapping]] = ...) -> None: ...

class QueryRequest(_message.Message):
    __slots__ = ("map", "channel", "global_descriptor", "vision", "lidar", "k", "candidates", "rerank", "modality", "filter", "threshold", "stamp_ns", "seed", "min_matches_vision", "min_matches_lidar", "inlier_threshold_vision", "inlier_threshold_lidar", "ratio_test", "superfeature_ratio", "scoring", "image", "min_seq", "exact", "ef_search", "cloud", "record_closures", "from_place")
    MAP_FIELD_NUMBER: _ClassVar[int]
    CHANNEL_FIELD_NUMBER: _ClassVar[int]
    GLOBAL_DESCRIPTOR_FIELD_NUMBER: _ClassVar[int]
    VISION_FIELD_NUMBER: _ClassVar[int]
    LIDAR_FIELD_NUMBER: _ClassVar[int]
    K_FIELD_NUMBER: _ClassVar[int]
    CANDIDATES_FIELD_NUMBER: _ClassVar[int]
    RERANK_FIELD_NUMBER: _ClassVar[int]
    MODALITY_FIELD_NUMBER: _ClassVar[int]
    FILTER_FIELD_NUMBER: _ClassVar[int]
    THRESHOLD_FIELD_NUMBER: _ClassVar[int]
    STAMP_NS_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    MIN_MATCHES_VISION_FIELD_NUMBER: _ClassVar[int]
    MIN_MATCHES_LIDAR_FIELD_NUMBER: _ClassVar[int]
    INLIER_THRESHOLD_VISION_FIELD_NUMBER: _ClassVar[int]
    INLIER_THRESHOLD_LIDAR_FIELD_NUMBER: _ClassVar[int]
    RATIO_TEST_FIELD_NUMBER: _ClassVar[int]
    SUPERFEATURE_RATIO_FIELD_NUMBER: _ClassVar[int]
    SCORING_FIELD_NUMBER: _ClassVar[int]
    IMAGE_FIELD_NUMBER: _ClassVar[int]
    MIN_SEQ_FIELD_NUMBER: _ClassVar[int]
    EXACT_FIELD_NUMBER: _ClassVar[int]
    EF_SEARCH_FIELD_NUMBER: _ClassVar[int]
    CLOUD_FIELD_NUMBER: _ClassVar[int]
    RECORD_CLOSURES_FIELD_NUMBER: _ClassVar[int]
    FROM_PLACE_FIELD_NUMBER: _ClassVar[int]
    map: str
    channel: str
    global_descriptor: _containers.RepeatedScalarFieldContainer[float]
    vision: LocalFeatures
    lidar: LocalFeatures
    k: int
    candidates: int
    rerank: Rerank
    modality: Modality
    filter: Filter
    threshold: float
    stamp_ns: int
    seed: int
    min_matches_vision: int
    min_matches_lidar: int
    inlier_threshold_vision: float
    inlier_threshold_lidar: float
    ratio_test: float
    superfeature_ratio: float
    scoring: Scoring
    image: bytes
    min_seq: int
    exact: bool
    ef_search: int
    cloud: PointCloud
    record_closures: bool
    from_place: int
    def __init__(self, map: _Optional[str] = ..., channel: _Optional[str] = ..., global_descriptor: _Optional[_Iterable[float]] = ..., vision: _Optional[_Union[LocalFeatures, _Mapping]] = ..., lidar: _Optional[_Union[LocalFeatures, _Mapping]] = ..., k: _Optional[int] = ..., candidates: _Optional[int] = ..., rerank: _Optional[_Union[Rerank, str]] = ..., modality: _Optional[_Union[Modality, str]] = ..., filter: _Optional[_Union[Filter, _Mapping]] = ..., threshold: _Optional[float] = ..., stamp_ns: _Optional[int] = ..., seed: _Optional[int] = ..., min_matches_vision: _Optional[int] = ..., min_matches_lidar: _Optional[int] = ..., inlier_threshold_vision: _Optional[float] = ..., inlier_threshold_lidar: _Optional[float] = ..., ratio_test: _Optional[float] = ..., superfeature_ratio: _Optional[float] = ..., scoring: _Optional[_Union[Scoring, str]] = ..., image: _Optional[bytes] = ..., min_seq: _Optional[int] = ..., exact: _Optional[bool] = ..., ef_search: _Optional[int] = ..., cloud: _Optional[_Union[PointCloud, _Mapping]] = ..., record_closures: _Optional[bool] = ..., from_place: _Optional[int] = ...) -> None: ...

class Hit(_message.Message):
    __slots__ = ("place_id", "robot_id", "stamp_ns", "pose", "global_distance", "score", "inliers_vision", "inliers_lidar", "superfeature_matches", "homography", "rigid_transform", "is_match", "session_id", "note", "yaw_rad", "overlap")
    PLACE_ID_FIELD_NUMBER: _ClassVar[int]
    ROBOT_ID_FIELD_NUMBER: _ClassVar[int]
    STAMP_NS_FIELD_NUMBER: _ClassVar[int]
    POSE_FIELD_NUMBER: _ClassVar[int]
    GLOBAL_DISTANCE_FIELD_NUMBER: _ClassVar[int]
    SCORE_FIELD_NUMBER: _ClassVar[int]
    INLIERS_VISION_FIELD_NUMBER: _ClassVar[int]
    INLIERS_LIDAR_FIELD_NUMBER: _ClassVar[int]
    SUPERFEATURE_MATCHES_FIELD_NUMBER: _ClassVar[int]
    HOMOGRAPHY_FIELD_NUMBER: _ClassVar[int]
    RIGID_TRANSFORM_FIELD_NUMBER: _ClassVar[int]
    IS_MATCH_FIELD_NUMBER: _ClassVar[int]
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    NOTE_FIELD_NUMBER: _ClassVar[int]
    YAW_RAD_FIELD_NUMBER: _ClassVar[int]
    OVERLAP_FIELD_NUMBER: _ClassVar[int]
    place_id: int
    robot_id: str
    stamp_ns: int
    pose: Pose
    global_distance: float
    score: float
    inliers_vision: int
    inliers_lidar: int
    superfeature_matches: int
    homography: _containers.RepeatedScalarFieldContainer[float]
    rigid_transform: _containers.RepeatedScalarFieldContainer[float]
    is_match: bool
    session_id: str
    note: str
    yaw_rad: float
    overlap: float
    def __init__(self, place_id: _Optional[int] = ..., robot_id: _Optional[str] = ..., stamp_ns: _Optional[int] = ..., pose: _Optional[_Union[Pose, _Mapping]] = ..., global_distance: _Optional[float] = ..., score: _Optional[float] = ..., inliers_vision: _Optional[int] = ..., inliers_lidar: _Optional[int] = ..., superfeature_matches: _Optional[int] = ..., homography: _Optional[_Iterable[float]] = ..., rigid_transform: _Optional[_Iterable[float]] = ..., is_match: _Optional[bool] = ..., session_id: _Optional[str] = ..., note: _Optional[str] = ..., yaw_rad: _Optional[float] = ..., overlap: _Optional[float] = ...) -> None: ...

class Timing(_message.Message):
    __slots__ = ("retrieve_ms", "rerank_ms", "total_ms", "encode_ms")
    RETRIEVE_MS_FIELD_NUMBER: _ClassVar[int]
    RERANK_MS_FIELD_NUMBER: _ClassVar[int]
    TOTAL_MS_FIELD_NUMBER: _ClassVar[int]
    ENCODE_MS_FIELD_NUMBER: _ClassVar[int]
    retrieve_ms: float
    rerank_ms: float
    total_ms: float
    encode_ms: float
    def __init__(self, retrieve_ms: _Optional[float] = ..., rerank_ms: _Optional[float] = ..., total_ms: _Optional[float] = ..., encode_ms: _Optional[float] = ...) -> None: ...

class QueryResponse(_message.Message):
    __slots__ = ("hits", "timing", "plan")
    HITS_FIELD_NUMBER: _ClassVar[int]
    TIMING_FIELD_NUMBER: _ClassVar[int]
    PLAN_FIELD_NUMBER: _ClassVar[int]
    hits: _containers.RepeatedCompositeFieldContainer[Hit]
    timing: Timing
    plan: str
    def __init__(self, hits: _Optional[_Iterable[_Union[Hit, _Mapping]]] = ..., timing: _Optional[_Union[Timing, _Mapping]] = ..., plan: _Optional[str] = ...) -> None: ...

class WatchRequest(_message.Message):
    __slots__ = ("map", "after_seq", "omit_local_features", "robots", "uid")
    MAP_FIELD_NUMBER: _ClassVar[int]
    AFTER_SEQ_FIELD_NUMBER: _ClassVar[int]
    OMIT_LOCAL_FEATURES_FIELD_NUMBER: _ClassVar[int]
    ROBOTS_FIELD_NUMBER: _ClassVar[int]
    UID_FIELD_NUMBER: _ClassVar[int]
    map: str
    after_seq: int
    omit_local_features: bool
    robots: _containers.RepeatedScalarFieldContainer[str]
    uid: int
    def __init__(self, map: _Optional[str] = ..., after_seq: _Optional[int] = ..., omit_local_features: _Optional[bool] = ..., robots: _Optional[_Iterable[str]] = ..., uid: _Optional[int] = ...) -> None: ...

class MapEvent(_message.Message):
    __slots__ = ("seq", "kind", "place")
    SEQ_FIELD_NUMBER: _ClassVar[int]
    KIND_FIELD_NUMBER: _ClassVar[int]
    PLACE_FIELD_NUMBER: _ClassVar[int]
    seq: int
    kind: EventKind
    place: Place
    def __init__(self, seq: _Optional[int] = ..., kind: _Optional[_Union[EventKind, str]] = ..., place: _Optional[_Union[Place, _Mapping]] = ...) -> None: ...

class LocalizeRequest(_message.Message):
    __slots__ = ("keyframe", "query", "add", "locals", "idempotency_key")
    KEYFRAME_FIELD_NUMBER: _ClassVar[int]
    QUERY_FIELD_NUMBER: _ClassVar[int]
    ADD_FIELD_NUMBER: _ClassVar[int]
    LOCALS_FIELD_NUMBER: _ClassVar[int]
    IDEMPOTENCY_KEY_FIELD_NUMBER: _ClassVar[int]
    keyframe: Place
    query: QueryRequest
    add: bool
    locals: _containers.RepeatedCompositeFieldContainer[PlaceLocals]
    idempotency_key: str
    def __init__(self, keyframe: _Optional[_Union[Place, _Mapping]] = ..., query: _Optional[_Union[QueryRequest, _Mapping]] = ..., add: _Optional[bool] = ..., locals: _Optional[_Iterable[_Union[PlaceLocals, _Mapping]]] = ..., idempotency_key: _Optional[str] = ...) -> None: ...

class LocalsWanted(_message.Message):
    __slots__ = ("place_id", "modality")
    PLACE_ID_FIELD_NUMBER: _ClassVar[int]
    MODALITY_FIELD_NUMBER: _ClassVar[int]
    place_id: int
    modality: Modality
    def __init__(self, place_id: _Optional[int] = ..., modality: _Optional[_Union[Modality, str]] = ...) -> None: ...

class PlaceLocals(_message.Message):
    __slots__ = ("place_id", "vision", "lidar")
    PLACE_ID_FIELD_NUMBER: _ClassVar[int]
    VISION_FIELD_NUMBER: _ClassVar[int]
    LIDAR_FIELD_NUMBER: _ClassVar[int]
    place_id: int
    vision: LocalFeatures
    lidar: LocalFeatures
    def __init__(self, place_id: _Optional[int] = ..., vision: _Optional[_Union[LocalFeatures, _Mapping]] = ..., lidar: _Optional[_Union[LocalFeatures, _Mapping]] = ...) -> None: ...

class LocalizeResponse(_message.Message):
    __slots__ = ("hits", "place_id", "timing", "plan", "refused", "closures", "wanted", "for_place", "replayed")
    HITS_FIELD_NUMBER: _ClassVar[int]
    PLACE_ID_FIELD_NUMBER: _ClassVar[int]
    TIMING_FIELD_NUMBER: _ClassVar[int]
    PLAN_FIELD_NUMBER: _ClassVar[int]
    REFUSED_FIELD_NUMBER: _ClassVar[int]
    CLOSURES_FIELD_NUMBER: _ClassVar[int]
    WANTED_FIELD_NUMBER: _ClassVar[int]
    FOR_PLACE_FIELD_NUMBER: _ClassVar[int]
    REPLAYED_FIELD_NUMBER: _ClassVar[int]
    hits: _containers.RepeatedCompositeFieldContainer[Hit]
    place_id: int
    timing: Timing
    plan: str
    refused: KeyframeRefused
    closures: _containers.RepeatedCompositeFieldContainer[Closure]
    wanted: _containers.RepeatedCompositeFieldContainer[LocalsWanted]
    for_place: int
    replayed: bool
    def __init__(self, hits: _Optional[_Iterable[_Union[Hit, _Mapping]]] = ..., place_id: _Optional[int] = ..., timing: _Optional[_Union[Timing, _Mapping]] = ..., plan: _Optional[str] = ..., refused: _Optional[_Union[KeyframeRefused, _Mapping]] = ..., closures: _Optional[_Iterable[_Union[Closure, _Mapping]]] = ..., wanted: _Optional[_Iterable[_Union[LocalsWanted, _Mapping]]] = ..., for_place: _Optional[int] = ..., replayed: _Optional[bool] = ...) -> None: ...

class KeyframeRefused(_message.Message):
    __slots__ = ("code", "message")
    CODE_FIELD_NUMBER: _ClassVar[int]
    MESSAGE_FIELD_NUMBER: _ClassVar[int]
    code: int
    message: str
    def __init__(self, code: _Optional[int] = ..., message: _Optional[str] = ...) -> None: ...

class ExportMapRequest(_message.Message):
    __slots__ = ("map",)
    MAP_FIELD_NUMBER: _ClassVar[int]
    map: str
    def __init__(self, map: _Optional[str] = ...) -> None: ...

class SnapshotChunk(_message.Message):
    __slots__ = ("data",)
    DATA_FIELD_NUMBER: _ClassVar[int]
    data: bytes
    def __init__(self, data: _Optional[bytes] = ...) -> None: ...

class ImportMapRequest(_message.Message):
    __slots__ = ("map", "data")
    MAP_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    map: str
    data: bytes
    def __init__(self, map: _Optional[str] = ..., data: _Optional[bytes] = ...) -> None: ...

class Closure(_message.Message):
    __slots__ = ("id", "from_place", "to_place", "transform", "covariance", "inliers", "state", "reason", "seq", "source")
    ID_FIELD_NUMBER: _ClassVar[int]
    FROM_PLACE_FIELD_NUMBER: _ClassVar[int]
    TO_PLACE_FIELD_NUMBER: _ClassVar[int]
    TRANSFORM_FIELD_NUMBER: _ClassVar[int]
    COVARIANCE_FIELD_NUMBER: _ClassVar[int]
    INLIERS_FIELD_NUMBER: _ClassVar[int]
    STATE_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    SEQ_FIELD_NUMBER: _ClassVar[int]
    SOURCE_FIELD_NUMBER: _ClassVar[int]
    id: int
    from_place: int
    to_place: int
    transform: _containers.RepeatedScalarFieldContainer[float]
    covariance: _containers.RepeatedScalarFieldContainer[float]
    inliers: int
    state: ClosureState
    reason: str
    seq: int
    source: str
    def __init__(self, id: _Optional[int] = ..., from_place: _Optional[int] = ..., to_place: _Optional[int] = ..., transform: _Optional[_Iterable[float]] = ..., covariance: _Optional[_Iterable[float]] = ..., inliers: _Optional[int] = ..., state: _Optional[_Union[ClosureState, str]] = ..., reason: _Optional[str] = ..., seq: _Optional[int] = ..., source: _Optional[str] = ...) -> None: ...

class RobotDrift(_message.Message):
    __slots__ = ("robot_id", "rotation_drift_rad", "translation_drift_m")
    ROBOT_ID_FIELD_NUMBER: _ClassVar[int]
    ROTATION_DRIFT_RAD_FIELD_NUMBER: _ClassVar[int]
    TRANSLATION_DRIFT_M_FIELD_NUMBER: _ClassVar[int]
    robot_id: str
    rotation_drift_rad: float
    translation_drift_m: float
    def __init__(self, robot_id: _Optional[str] = ..., rotation_drift_rad: _Optional[float] = ..., translation_drift_m: _Optional[float] = ...) -> None: ...

class ClosureConfig(_message.Message):
    __slots__ = ("rotation_drift_rad", "translation_drift_m", "confidence", "min_group", "temporal_k", "ambiguity_ratio", "anchor_robot_id", "anchor_session_id", "closure_rotation_sigma_rad", "closure_translation_sigma_m", "fixed_drift", "robot_drift")
    ROTATION_DRIFT_RAD_FIELD_NUMBER: _ClassVar[int]
    TRANSLATION_DRIFT_M_FIELD_NUMBER: _ClassVar[int]
    CONFIDENCE_FIELD_NUMBER: _ClassVar[int]
    MIN_GROUP_FIELD_NUMBER: _ClassVar[int]
    TEMPORAL_K_FIELD_NUMBER: _ClassVar[int]
    AMBIGUITY_RATIO_FIELD_NUMBER: _ClassVar[int]
    ANCHOR_ROBOT_ID_FIELD_NUMBER: _ClassVar[int]
    ANCHOR_SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    CLOSURE_ROTATION_SIGMA_RAD_FIELD_NUMBER: _ClassVar[int]
    CLOSURE_TRANSLATION_SIGMA_M_FIELD_NUMBER: _ClassVar[int]
    FIXED_DRIFT_FIELD_NUMBER: _ClassVar[int]
    ROBOT_DRIFT_FIELD_NUMBER: _ClassVar[int]
    rotation_drift_rad: float
    translation_drift_m: float
    confidence: float
    min_group: int
    temporal_k: int
    ambiguity_ratio: float
    anchor_robot_id: str
    anchor_session_id: str
    closure_rotation_sigma_rad: float
    closure_translation_sigma_m: float
    fixed_drift: bool
    robot_drift: _containers.RepeatedCompositeFieldContainer[RobotDrift]
    def __init__(self, rotation_drift_rad: _Optional[float] = ..., translation_drift_m: _Optional[float] = ..., confidence: _Optional[float] = ..., min_group: _Optional[int] = ..., temporal_k: _Optional[int] = ..., ambiguity_ratio: _Optional[float] = ..., anchor_robot_id: _Optional[str] = ..., anchor_session_id: _Optional[str] = ..., closure_rotation_sigma_rad: _Optional[float] = ..., closure_translation_sigma_m: _Optional[float] = ..., fixed_drift: _Optional[bool] = ..., robot_drift: _Optional[_Iterable[_Union[RobotDrift, _Mapping]]] = ...) -> None: ...

class AddClosuresRequest(_message.Message):
    __slots__ = ("map", "closures")
    MAP_FIELD_NUMBER: _ClassVar[int]
    CLOSURES_FIELD_NUMBER: _ClassVar[int]
    map: str
    closures: _containers.RepeatedCompositeFieldContainer[Closure]
    def __init__(self, map: _Optional[str] = ..., closures: _Optional[_Iterable[_Union[Closure, _Mapping]]] = ...) -> None: ...

class AddClosuresResponse(_message.Message):
    __slots__ = ("ids", "states")
    IDS_FIELD_NUMBER: _ClassVar[int]
    STATES_FIELD_NUMBER: _ClassVar[int]
    ids: _containers.RepeatedScalarFieldContainer[int]
    states: _containers.RepeatedScalarFieldContainer[ClosureState]
    def __init__(self, ids: _Optional[_Iterable[int]] = ..., states: _Optional[_Iterable[_Union[ClosureState, str]]] = ...) -> None: ...

class ListClosuresRequest(_message.Message):
    __slots__ = ("map", "robot_id", "state", "after_seq", "limit")
    MAP_FIELD_NUMBER: _ClassVar[int]
    ROBOT_ID_FIELD_NUMBER: _ClassVar[int]
    STATE_FIELD_NUMBER: _ClassVar[int]
    AFTER_SEQ_FIELD_NUMBER: _ClassVar[int]
    LIMIT_FIELD_NUMBER: _ClassVar[int]
    map: str
    robot_id: str
    state: ClosureState
    after_seq: int
    limit: int
    def __init__(self, map: _Optional[str] = ..., robot_id: _Optional[str] = ..., state: _Optional[_Union[ClosureState, str]] = ..., after_seq: _Optional[int] = ..., limit: _Optional[int] = ...) -> None: ...

class ListClosuresResponse(_message.Message):
    __slots__ = ("closures",)
    CLOSURES_FIELD_NUMBER: _ClassVar[int]
    closures: _containers.RepeatedCompositeFieldContainer[Closure]
    def __init__(self, closures: _Optional[_Iterable[_Union[Closure, _Mapping]]] = ...) -> None: ...

class WatchClosuresRequest(_message.Message):
    __slots__ = ("map", "after_seq")
    MAP_FIELD_NUMBER: _ClassVar[int]
    AFTER_SEQ_FIELD_NUMBER: _ClassVar[int]
    map: str
    after_seq: int
    def __init__(self, map: _Optional[str] = ..., after_seq: _Optional[int] = ...) -> None: ...

class ClosureEvent(_message.Message):
    __slots__ = ("seq", "closure")
    SEQ_FIELD_NUMBER: _ClassVar[int]
    CLOSURE_FIELD_NUMBER: _ClassVar[int]
    seq: int
    closure: Closure
    def __init__(self, seq: _Optional[int] = ..., closure: _Optional[_Union[Closure, _Mapping]] = ...) -> None: ...

class GetAlignmentRequest(_message.Message):
    __slots__ = ("map", "robot_id", "session_id", "near_place")
    MAP_FIELD_NUMBER: _ClassVar[int]
    ROBOT_ID_FIELD_NUMBER: _ClassVar[int]
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    NEAR_PLACE_FIELD_NUMBER: _ClassVar[int]
    map: str
    robot_id: str
    session_id: str
    near_place: int
    def __init__(self, map: _Optional[str] = ..., robot_id: _Optional[str] = ..., session_id: _Optional[str] = ..., near_place: _Optional[int] = ...) -> None: ...

class Alignment(_message.Message):
    __slots__ = ("robot_id", "session_id", "anchor_robot_id", "anchor_session_id", "transform", "covariance", "closures", "state", "seq")
    ROBOT_ID_FIELD_NUMBER: _ClassVar[int]
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    ANCHOR_ROBOT_ID_FIELD_NUMBER: _ClassVar[int]
    ANCHOR_SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    TRANSFORM_FIELD_NUMBER: _ClassVar[int]
    COVARIANCE_FIELD_NUMBER: _ClassVar[int]
    CLOSURES_FIELD_NUMBER: _ClassVar[int]
    STATE_FIELD_NUMBER: _ClassVar[int]
    SEQ_FIELD_NUMBER: _ClassVar[int]
    robot_id: str
    session_id: str
    anchor_robot_id: str
    anchor_session_id: str
    transform: _containers.RepeatedScalarFieldContainer[float]
    covariance: _containers.RepeatedScalarFieldContainer[float]
    closures: int
    state: AlignmentState
    seq: int
    def __init__(self, robot_id: _Optional[str] = ..., session_id: _Optional[str] = ..., anchor_robot_id: _Optional[str] = ..., anchor_session_id: _Optional[str] = ..., transform: _Optional[_Iterable[float]] = ..., covariance: _Optional[_Iterable[float]] = ..., closures: _Optional[int] = ..., state: _Optional[_Union[AlignmentState, str]] = ..., seq: _Optional[int] = ...) -> None: ...
