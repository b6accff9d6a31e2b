"""The connection every part of the client talks through: the channel and its stub, the
call metadata and timeout, gRPC errors turned into :class:`placedb.Error`, and stored
places read back in the shapes of their map's local features (cached per map).
``Client``, its streams and sessions hold one of these, never each other."""

from __future__ import annotations

import threading
from typing import Any, Dict, Optional, Sequence, Tuple

import grpc

from . import _convert as t
from ._errors import Error
from ._proto import placedb_pb2 as pb
from ._proto import placedb_pb2_grpc as pb_grpc
from ._types import LocalSchema, StoredPlace

__all__ = ["MAX_MESSAGE_BYTES", "Transport"]

#: Largest message sent or accepted (a place with many local features can exceed
#: gRPC's 4 MiB default); the same bound as the Rust client's.
MAX_MESSAGE_BYTES = 256 * 1024 * 1024


class Transport:
    """One channel to a server: see :class:`placedb.Client` for ``address``, ``token``,
    ``timeout``, ``credentials`` and ``options``."""

    def __init__(
        self,
        address: str,
        token: Optional[str],
        timeout: Optional[float],
        credentials: Optional[grpc.ChannelCredentials],
        options: Sequence[Tuple[str, Any]],
    ) -> None:
        target, secure = address, credentials is not None
        if address.startswith("http://"):
            target = address[len("http://") :]
        elif address.startswith("https://"):
            target, secure = address[len("https://") :], True
        target = target.rstrip("/")
        if not target or "://" in target:
            raise Error("INVALID_ARGUMENT", f"address: {address!r}; expected HOST:PORT or http(s)://HOST:PORT")
        if token is not None and (not token or not token.isascii() or not token.isprintable()):
            raise Error("INVALID_ARGUMENT", "token: must be non-empty printable ASCII")
        opts = [
            ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
            ("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
            *options,
        ]
        if secure:
            self.channel = grpc.secure_channel(target, credentials or grpc.ssl_channel_credentials(), options=opts)
        else:
            self.channel = grpc.insecure_channel(target, options=opts)
        self.address = address
        self.stub = pb_grpc.PlaceDbStub(self.channel)  # type: ignore[no-untyped-call]
        self.metadata: Tuple[Tuple[str, str], ...] = (("authorization", f"Bearer {token}"),) if token else ()
        self.timeout = timeout
        self._schemas: Dict[str, Tuple[Optional[LocalSchema], Optional[LocalSchema]]] = {}
        self._lock = threading.Lock()

    def call(self, method: Any, request: Any) -> Any:
        """One unary call with the metadata and timeout; failures as :class:`Error`."""
        try:
            return method(request, metadata=self.metadata, timeout=self.timeout)
        except grpc.RpcError as e:
            raise Error._from_rpc(e) from None

    def forget(self, map: str) -> None:
        """Drops the cached shapes of ``map`` (created or deleted again)."""
        with self._lock:
            self._schemas.pop(map, None)

    def local_schemas(self, map: str, refresh: bool = False) -> Tuple[Optional[LocalSchema], Optional[LocalSchema]]:
        """The map's vision and LiDAR local-feature shapes, fetched once per map."""
        with self._lock:
            cached = self._schemas.get(map)
        if cached is None or refresh:
            info = t.map_info_out(self.call(self.stub.GetMap, pb.GetMapRequest(name=map)))
            cached = (info.vision, info.lidar)
            with self._lock:
                self._schemas[map] = cached
        return cached

    def place_out(self, map: str, p: pb.Place) -> StoredPlace:
        """A stored place as the client returns it."""
        # Local features reshape by the keypoint dims the server enforces; the schema
        # (cached per map) is only fetched when Super-features need their row count.
        if p.vision.superfeatures or p.lidar.superfeatures:
            try:
                vision, lidar = self.local_schemas(map)
            except Error:
                vision = lidar = None
            return t.place_out(p, vision, lidar)
        return t.place_out(p)
