"""The one exception every placedb call raises; below every other module of the client."""

from __future__ import annotations

from typing import Any

__all__ = ["Error"]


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
