"""The streams of ``placedb.Client``: ``Watch`` (a map's change feed), ``ClosureWatch``
(its closure changes) and ``LocalizeSession`` (one keyframe in, its answer out, on one
``Localize`` call)."""

from __future__ import annotations

import queue
from typing import TYPE_CHECKING, Any, Iterator, Optional, TypeVar

import grpc

from . import _convert as t
from ._closures import ClosureEvent, closure_out
from ._proto import placedb_pb2 as pb
from ._types import Error, Event, FeaturesLike, LocalizeResult, Place

if TYPE_CHECKING:
    from ._transport import Transport

__all__ = ["Watch", "ClosureWatch", "LocalizeSession", "is_push", "localize_result_out"]

_T = TypeVar("_T")
_S = TypeVar("_S", bound="_Feed[Any]")


class _Feed(Iterator[_T]):
    """A server stream read as an iterator that ``cancel()`` (or leaving ``with``) ends."""

    def __init__(self, call: Any) -> None:
        self._call = call
        self._cancelled = False

    def __iter__(self: _S) -> _S:
        return self

    def _message(self) -> Any:
        """The next message; ``StopIteration`` at the end or after ``cancel()``."""
        try:
            return next(self._call)
        except StopIteration:
            raise
        except grpc.RpcError as e:
            if self._cancelled and e.code() == grpc.StatusCode.CANCELLED:
                raise StopIteration from None
            raise Error._from_rpc(e) from None

    def cancel(self) -> None:
        """Stops the stream; a blocked ``next()`` returns with ``StopIteration``."""
        self._cancelled = True
        self._call.cancel()

    def __enter__(self: _S) -> _S:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.cancel()


class Watch(_Feed[Event]):
    """The iterator ``Client.watch`` returns. Iteration ends (``StopIteration``) after
    ``cancel()``; the server ending the stream raises :class:`placedb.Error` (for
    example ``NOT_FOUND`` when the map is deleted, ``OUT_OF_RANGE`` for an
    ``after_seq`` beyond the map's last seq)."""

    def __init__(self, transport: Transport, map: str, call: Any) -> None:
        super().__init__(call)
        self._t, self._map = transport, map

    def __next__(self) -> Event:
        ev = self._message()
        kind = {pb.EVENT_ADDED: "added", pb.EVENT_DELETED: "deleted"}.get(ev.kind, "unspecified")
        place = self._t.place_out(self._map, ev.place) if ev.HasField("place") else None
        return Event(seq=ev.seq, kind=kind, place=place)


class ClosureWatch(_Feed[ClosureEvent]):
    """The iterator ``Client.watch_closures`` returns: :class:`ClosureEvent` ``(seq,
    closure)`` in seq order. Ends and fails as :class:`Watch` does."""

    def __next__(self) -> ClosureEvent:
        ev = self._message()
        return ClosureEvent(seq=ev.seq, closure=closure_out(ev.closure))


_CLOSE = object()


def queued_requests(requests: "queue.Queue[Any]") -> Iterator[pb.LocalizeRequest]:
    """The request side of a Localize stream fed from a queue: gRPC's thread takes each
    message as it is put; ``_CLOSE`` half-closes the stream."""
    while True:
        item = requests.get()
        if item is _CLOSE:
            return
        yield item


def is_push(resp: pb.LocalizeResponse) -> bool:
    """Whether a ``Localize`` response is a server push rather than the direct answer to
    a message: a request for local features (``wanted``) or a verified result
    (``for_place`` set, ``place_id`` 0), per docs/budget.md."""
    return bool(resp.wanted) or (resp.for_place != 0 and resp.place_id == 0)


def localize_result_out(resp: pb.LocalizeResponse) -> LocalizeResult:
    timing = t.timing_out(resp.timing) if resp.HasField("timing") else None
    hits = t.hits_out(resp.hits, resp.timing, resp.plan)
    closures = [closure_out(c) for c in resp.closures]
    return LocalizeResult(hits=hits, place_id=resp.place_id, timing=timing, closures=closures, for_place=resp.for_place,
                          replayed=resp.replayed)  # fmt: skip


class LocalizeSession:
    """A ``Localize`` stream (from ``Client.localize``): :meth:`send` one keyframe,
    get its :class:`LocalizeResult`. A keyframe the server refuses raises
    :class:`placedb.Error` and ends the session (open a new one), except an overloaded
    server's ``RESOURCE_EXHAUSTED``: that keyframe was skipped and the session goes on."""

    def __init__(self, transport: Transport, map: str, template: pb.QueryRequest) -> None:
        self._t, self._map, self._template = transport, map, template
        self._requests: "queue.Queue[Any]" = queue.Queue()
        self._closed = False
        self._error: Optional[Error] = None
        self._responses = transport.stub.Localize(queued_requests(self._requests), metadata=transport.metadata)


    def send(
        self,
        keyframe: Place,
        add: bool = False,
        *,
        vision: Optional[FeaturesLike] = None,
        lidar: Optional[FeaturesLike] = None,
        idempotency_key: str = "",
    ) -> LocalizeResult:
        """Queries with ``keyframe`` (its global descriptor of the session's channel,
        its local features unless ``vision``/``lidar`` replace them, its stamp), then
        stores it if ``add``. A keyframe with an ``image`` or a ``cloud`` (a LiDAR scan,
        anything :func:`placedb.read_cloud` accepts) is encoded by the server once, for
        both the query and the add: the channel it fills is the query's, and a LiDAR
        encoder's local features its ``lidar``. With ``add`` and an ``idempotency_key``
        (1..128 bytes) a keyframe the map already holds under that key is neither queried
        nor added again: the result has its first ``place_id`` and ``replayed`` True.
        Blocks until the answer arrives."""
        if self._error is not None:
            raise self._error
        if self._closed:
            raise Error("FAILED_PRECONDITION", "the localize session is closed")
        query = pb.QueryRequest()
        query.CopyFrom(self._template)
        for mod, value in (("vision", vision), ("lidar", lidar)):
            f = t.features_in(value, f"query.{mod}")
            if f is not None:
                getattr(query, mod).CopyFrom(f)
        req = pb.LocalizeRequest(keyframe=t.place_in(keyframe, "keyframe"), query=query, add=add,
                                 idempotency_key=idempotency_key)  # fmt: skip
        self._requests.put(req)
        while True:
            try:
                resp = next(self._responses)
            except StopIteration:
                self._error = Error("UNAVAILABLE", "the server ended the localize session")
                raise self._error from None
            except grpc.RpcError as e:
                self._error = Error._from_rpc(e)
                raise self._error from None
            # A budget map's pushes (docs/budget.md) are not this keyframe's answer: this
            # session defers nothing, so it has nothing to upload (BudgetSession does).
            if not is_push(resp):
                break
        if resp.HasField("refused"):
            raise Error(grpc.StatusCode.RESOURCE_EXHAUSTED.name if resp.refused.code == 8 else str(resp.refused.code), resp.refused.message)
        return localize_result_out(resp)

    def close(self) -> None:
        """Ends the session (the request stream is half-closed and the answer stream
        drained)."""
        if self._closed:
            return
        self._closed = True
        self._requests.put(_CLOSE)
        try:
            for _ in self._responses:
                pass
        except grpc.RpcError:
            pass

    def __enter__(self) -> "LocalizeSession":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
