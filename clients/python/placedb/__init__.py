"""Python client for placedb, the place-recognition database.

A thin, typed layer over the generated ``placedb.v1`` gRPC stubs that takes and
returns NumPy arrays::

    import numpy as np
    import placedb

    c = placedb.Client("127.0.0.1:50051", token=None)
    c.create_map("m", channels={"g": (256, "cosine")}, vision=(128, 2), lidar=(32, 3))
    ids = c.add_places("m", [placedb.Place(robot="r", session="s", stamp_ns=1,
                                           pose=(0.0, 0.0, 0.0),
                                           globals={"g": np.random.rand(256)})])
    hits = c.query("m", np.random.rand(256), k=5)

Every failure raises :class:`placedb.Error` (``.code`` is the gRPC status name,
``.message`` the server's text naming the field). ``placedb.pb`` is the generated
message module, ``Client.stub`` the raw stub, for what this layer does not cover.
LiDAR scans go in as ``Place(cloud=...)`` / ``query(cloud=...)`` on maps with
``lidar_encoders``; :func:`read_cloud` reads ``.npy``, ``.pcd``, ``.ply`` and ``.las``.
Loop closures (:class:`Closure`) go in with ``add_closures`` and come back from
``closures`` / ``watch_closures``; ``alignment`` says where a robot's trajectory sits in
the map frame. On a map with a ``budget`` (:class:`BandwidthBudget`), robots on thin
links open a :class:`BudgetSession` (``budget_session``): keyframes go up without their
local features, which the session uploads when the server asks. See docs/python.md in
the repository.
"""

from ._bandwidth import BandwidthBudget
from ._budget import BudgetSession, BudgetStats
from ._client import MAX_MESSAGE_BYTES, Client, LocalizeSession, Watch
from ._closures import Alignment, Closure, ClosureConfig, ClosureEvent
from ._clouds import read_cloud
from ._proto import placedb_pb2 as pb
from ._streams import ClosureWatch
from ._types import (
    Encoder,
    Error,
    Event,
    Features,
    Hit,
    Hits,
    LidarEncoder,
    LocalizeResult,
    LocalSchema,
    MapInfo,
    Place,
    Pose,
    StoredPlace,
    Timing,
)

__version__ = "0.1.0"

__all__ = [
    "Alignment",
    "BandwidthBudget",
    "BudgetSession",
    "BudgetStats",
    "Client",
    "Closure",
    "ClosureConfig",
    "ClosureEvent",
    "ClosureWatch",
    "Encoder",
    "Error",
    "Event",
    "Features",
    "Hit",
    "Hits",
    "LidarEncoder",
    "LocalizeResult",
    "LocalizeSession",
    "LocalSchema",
    "MapInfo",
    "MAX_MESSAGE_BYTES",
    "Place",
    "Pose",
    "read_cloud",
    "StoredPlace",
    "Timing",
    "Watch",
    "pb",
    "__version__",
]
