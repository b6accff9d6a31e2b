"""``BudgetSession``: one robot's ``Localize`` stream on a map with a bandwidth budget
(docs/budget.md). Keyframes go up with their global descriptor and pose only; their
local features stay here until the server asks for them (``wanted`` pushes), which the
session answers by itself, from its own store or a callback; verified results arrive
later, out of keyframe order, as pushes of their own.

Threads: the caller's (``send`` enqueues a message and waits on its future), gRPC's
(drains the request queue into the stream), a reader (reads every response: a direct
answer resolves the oldest unanswered message's future, in order; a push is
dispatched) and a worker (builds uploads and runs ``on_result``, so that neither a slow
callback nor a large upload stalls the reader). One lock guards the store, the FIFO of
unanswered messages and the counters.
"""

from __future__ import annotations

import collections
import concurrent.futures
import queue
import threading
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, Any, Callable, Deque, Dict, Iterator, List, Optional, Sequence, Tuple

import grpc

from . import _convert as t
from ._proto import placedb_pb2 as pb
from ._streams import _CLOSE, localize_result_out, queued_requests
from ._types import Error, FeaturesLike, LocalizeResult, Place

if TYPE_CHECKING:
    from ._transport import Transport

__all__ = ["BudgetSession", "BudgetStats", "FeatureSource"]

#: ``features(place_id, modality) -> (vision, lidar)``: a place's local features when the
#: server asks for them; ``modality`` is ``"vision"``, ``"lidar"`` or ``"both"``; either
#: part may be None, and None for the pair means "unknown here".
FeatureSource = Callable[[int, str], Optional[Tuple[Optional[FeaturesLike], Optional[FeaturesLike]]]]

_MODALITY_NAMES: Dict[int, str] = {pb.MODALITY_BOTH: "both", pb.MODALITY_VISION: "vision", pb.MODALITY_LIDAR: "lidar"}
_STOP = object()  # ends the worker
_END = object()  # ends the results queue


@dataclass(frozen=True)
class BudgetStats:
    """A snapshot of a :class:`BudgetSession`'s counters. Bytes are encoded protobuf, as
    the server counts them (``placedb_robot_bytes_*``): ``bytes_sent`` every message,
    ``local_bytes_sent`` the uploaded features within them, ``local_bytes_deferred`` the
    features the deferred keyframes kept on board when they were sent. ``wanted``
    counts the (place, modality) requests received, ``unanswered`` those this session
    could not answer (a place it does not know, a callback that failed or returned None):
    the server drops them after 3 periods."""

    keyframes: int = 0
    deferred: int = 0
    uploads: int = 0
    places_uploaded: int = 0
    wanted: int = 0
    unanswered: int = 0
    verified: int = 0
    bytes_sent: int = 0
    local_bytes_sent: int = 0
    local_bytes_deferred: int = 0
    bytes_received: int = 0


class _Pending:
    """A sent message awaiting its direct answer: a keyframe (``kept``: its deferred
    features) or an upload (``uploaded``: the place ids it carried)."""

    __slots__ = ("future", "kept", "uploaded")

    def __init__(
        self, future: "concurrent.futures.Future[Any]", kept: Optional[pb.PlaceLocals] = None,
        uploaded: Sequence[int] = (),
    ) -> None:  # fmt: skip
        self.future, self.kept, self.uploaded = future, kept, tuple(uploaded)


def _merge(a: int, b: int) -> int:
    return a if a == b else pb.MODALITY_BOTH


class BudgetSession:
    """One robot's ``Localize`` stream on a map with a ``budget`` (from
    :meth:`Client.budget_session`; docs/budget.md).

    :meth:`send` a keyframe (by default stored, its local features deferred: kept here
    under the place id the server answers with); the server asks for the features of the
    candidate pairs it picks to verify, and the session uploads them by itself, from that
    store or from ``features``. Verified results (:class:`LocalizeResult` with
    ``for_place`` the keyframe, ``place_id`` 0) come from :meth:`next_result` /
    :meth:`results`, or go to ``on_result`` (run on the session's worker thread)
    instead. Safe to use from several threads. A message the server refuses ends the
    session with that :class:`placedb.Error` (raised by later calls), except an
    overloaded server's ``RESOURCE_EXHAUSTED`` for one keyframe. :meth:`close` it (or
    use ``with``) when done.
    """

    def __init__(
        self,
        transport: Transport,
        map: str,
        robot: str,
        template: pb.QueryRequest,
        *,
        features: Optional[FeatureSource] = None,
        on_result: Optional[Callable[[LocalizeResult], None]] = None,
        keep_locals: Optional[bool] = None,
        timeout: Optional[float] = None,
    ) -> None:
        if not robot:
            raise Error("INVALID_ARGUMENT", "robot: names the robot whose places this session keeps")
        self.map, self.robot = map, robot
        self._template, self._features, self._on_result = template, features, on_result
        self._keep = features is None if keep_locals is None else bool(keep_locals)
        self._timeout = timeout
        self._lock = threading.Lock()
        self._pending: Deque[_Pending] = collections.deque()
        self._store: Dict[int, pb.PlaceLocals] = {}
        self._parked: Dict[int, int] = {}  # asked for before its keyframe's answer came
        self._counts = {f.name: 0 for f in fields(BudgetStats)}
        self._anomalies: List[str] = []
        self._callback_error: Optional[BaseException] = None
        self._closed = self._cancelled = False
        self._error: Optional[Error] = None
        self._requests: "queue.Queue[Any]" = queue.Queue()
        self._jobs: "queue.Queue[Any]" = queue.Queue()
        self._results: "queue.Queue[Any]" = queue.Queue()
        self._call = transport.stub.Localize(queued_requests(self._requests), metadata=transport.metadata)
        self._reader = threading.Thread(target=self._read, name=f"placedb-budget-read-{robot}", daemon=True)
        self._worker = threading.Thread(target=self._work, name=f"placedb-budget-work-{robot}", daemon=True)
        self._reader.start()
        self._worker.start()

    # -- sending --------------------------------------------------------------------

    def send(
        self, keyframe: Place, add: bool = True, deferred: bool = True, *, timeout: Optional[float] = None
    ) -> LocalizeResult:
        """Sends ``keyframe`` (queried with the session's options, stored if ``add``) and
        returns its direct answer: ``place_id`` (= ``for_place``) and the global hits,
        not verified yet when ``deferred``. ``deferred`` (needs ``add``) sends its
        descriptors and pose only and keeps its ``vision``/``lidar`` here until the
        server asks. Waits at most ``timeout`` s (default: the client's timeout)."""
        fut = self.send_async(keyframe, add, deferred)
        try:
            return fut.result(timeout if timeout is not None else self._timeout)
        except concurrent.futures.TimeoutError:
            waited = timeout if timeout is not None else self._timeout
            raise Error("DEADLINE_EXCEEDED", f"no answer to the keyframe within {waited} s") from None

    def send_async(
        self, keyframe: Place, add: bool = True, deferred: bool = True
    ) -> "concurrent.futures.Future[LocalizeResult]":
        """:meth:`send` without waiting: a future of the direct answer (its exception a
        :class:`placedb.Error`). Answers resolve in the order the keyframes were sent."""
        if deferred and not add:
            raise Error("INVALID_ARGUMENT", "deferred: a deferred keyframe must be stored (add=True)")
        msg = t.place_in(keyframe, "keyframe")
        if isinstance(keyframe, pb.Place):
            msg = pb.Place()
            msg.CopyFrom(keyframe)  # the caller's message stays as it was
        if not msg.robot_id:
            msg.robot_id = self.robot
        elif msg.robot_id != self.robot:
            raise Error(
                "INVALID_ARGUMENT", f"keyframe.robot_id: is {msg.robot_id!r}; this session is robot {self.robot!r}'s"
            )
        kept: Optional[pb.PlaceLocals] = None
        if deferred:
            kept = pb.PlaceLocals()
            for mod in ("vision", "lidar"):
                if msg.HasField(mod):
                    getattr(kept, mod).CopyFrom(getattr(msg, mod))
                    msg.ClearField(mod)
            msg.locals_deferred = True
        query = pb.QueryRequest()
        query.CopyFrom(self._template)
        req = pb.LocalizeRequest(keyframe=msg, query=query, add=add)
        fut: "concurrent.futures.Future[LocalizeResult]" = concurrent.futures.Future()
        self._enqueue(req, _Pending(fut, kept=kept))
        if kept is not None:
            self._count(deferred=1, local_bytes_deferred=kept.ByteSize())
        return fut

    def keep(self, place_id: int, vision: Optional[FeaturesLike] = None, lidar: Optional[FeaturesLike] = None) -> None:
        """Keeps a deferred place's local features here for the server to ask for: a place
        stored by an earlier session (after a reconnect) that this one should answer."""
        pl = pb.PlaceLocals(place_id=int(place_id))
        for mod, value in (("vision", vision), ("lidar", lidar)):
            f = t.features_in(value, f"locals.{mod}")
            if f is not None:
                getattr(pl, mod).CopyFrom(f)
        self._stored(int(place_id), pl)

    def _enqueue(self, req: pb.LocalizeRequest, entry: _Pending) -> None:
        size = req.ByteSize()
        with self._lock:
            if self._error is not None:
                raise self._error
            if self._closed:
                raise Error("FAILED_PRECONDITION", "the budget session is closed")
            # The FIFO and the request queue take the message under one lock: the nth
            # direct answer is the nth message's.
            self._pending.append(entry)
            self._counts["bytes_sent"] += size
            self._requests.put(req)

    # -- reading --------------------------------------------------------------------

    def _read(self) -> None:
        err: Optional[Error] = None
        try:
            for resp in self._call:
                self._count(bytes_received=resp.ByteSize())
                if resp.wanted:
                    self._on_wanted(resp)
                elif resp.for_place != 0 and resp.place_id == 0:
                    self._count(verified=1)
                    result = localize_result_out(resp)
                    if self._on_result is None:
                        self._results.put(result)
                    else:
                        self._jobs.put(result)
                else:
                    self._on_answer(resp)
            if not self._closed:
                err = Error("UNAVAILABLE", "the server ended the localize session")
        except grpc.RpcError as e:
            if not (self._cancelled and e.code() == grpc.StatusCode.CANCELLED):
                err = Error._from_rpc(e)
        except Exception as e:  # pragma: no cover - a bug here must not hang the callers
            err = Error("INTERNAL", f"budget session reader: {e!r}")
        self._finish(err)

    def _on_answer(self, resp: pb.LocalizeResponse) -> None:
        with self._lock:
            entry = self._pending.popleft() if self._pending else None
        if entry is None:
            self._note(f"a direct answer with nothing sent: place_id {resp.place_id}, for_place {resp.for_place}")
            return
        if entry.uploaded:
            if resp.for_place or resp.hits or resp.refused.code:
                self._note(f"the ack of an upload of {list(entry.uploaded)} has for_place {resp.for_place}, "
                           f"{len(resp.hits)} hits, refused {resp.refused.code}")  # fmt: skip
            with self._lock:
                for pid in entry.uploaded:
                    self._store.pop(pid, None)  # the server has them now
                self._counts["uploads"] += 1
                self._counts["places_uploaded"] += len(entry.uploaded)
            entry.future.set_result(None)
            self._settle_parked()
            return
        if resp.HasField("refused"):
            code = grpc.StatusCode.RESOURCE_EXHAUSTED.name if resp.refused.code == 8 else str(resp.refused.code)
            entry.future.set_exception(Error(code, resp.refused.message))
            self._settle_parked()
            return
        result = localize_result_out(resp)
        self._count(keyframes=1)
        if entry.kept is not None:
            if resp.place_id and resp.for_place != resp.place_id:
                self._note(f"the answer to deferred keyframe {resp.place_id} has for_place {resp.for_place}")
            if resp.place_id and self._keep:
                entry.kept.place_id = resp.place_id
                self._stored(resp.place_id, entry.kept)
        entry.future.set_result(result)
        self._settle_parked()

    def _on_wanted(self, resp: pb.LocalizeResponse) -> None:
        if resp.place_id or resp.for_place or resp.hits or resp.closures:
            self._note(f"a wanted push also has place_id {resp.place_id}, for_place {resp.for_place}, "
                       f"{len(resp.hits)} hits, {len(resp.closures)} closures")  # fmt: skip
        ready: Dict[int, int] = {}
        with self._lock:
            self._counts["wanted"] += len(resp.wanted)
            waiting = any(p.kept is not None for p in self._pending)
            for w in resp.wanted:
                if w.place_id in self._store or self._features is not None:
                    ready[w.place_id] = _merge(ready.get(w.place_id, w.modality), w.modality)
                elif waiting:  # perhaps the keyframe whose answer is still on its way
                    self._parked[w.place_id] = _merge(self._parked.get(w.place_id, w.modality), w.modality)
                else:
                    self._counts["unanswered"] += 1
        if ready:
            self._jobs.put(list(ready.items()))

    def _stored(self, place_id: int, pl: pb.PlaceLocals) -> None:
        with self._lock:
            self._store[place_id] = pl
            mod = self._parked.pop(place_id, None)
        if mod is not None:
            self._jobs.put([(place_id, mod)])

    def _settle_parked(self) -> None:
        """Parked requests whose place can no longer turn up (no deferred keyframe is
        waiting for its answer) are unanswerable."""
        with self._lock:
            if self._parked and not any(p.kept is not None for p in self._pending):
                self._counts["unanswered"] += len(self._parked)
                self._parked.clear()

    # -- the worker: uploads and callbacks --------------------------------------------

    def _work(self) -> None:
        while True:
            job = self._jobs.get()
            if job is _STOP:
                return
            if isinstance(job, LocalizeResult):
                try:
                    assert self._on_result is not None
                    self._on_result(job)
                except Exception as e:
                    self._callback_error = e
                continue
            self._upload(job)

    def _upload(self, wanted: List[Tuple[int, int]]) -> None:
        out: List[pb.PlaceLocals] = []
        for pid, mod in wanted:
            pl = self._locals_for(pid, mod)
            if pl is None:
                self._count(unanswered=1)
            else:
                out.append(pl)
        if not out:
            return
        req = pb.LocalizeRequest(locals=out)
        try:
            self._enqueue(req, _Pending(concurrent.futures.Future(), uploaded=[pl.place_id for pl in out]))
        except Error:
            return  # closed or failed meanwhile: the server drops the request in time
        self._count(local_bytes_sent=sum(pl.ByteSize() for pl in out))

    def _locals_for(self, place_id: int, modality: int) -> Optional[pb.PlaceLocals]:
        with self._lock:
            kept = self._store.get(place_id)
        if kept is None and self._features is not None:
            try:
                got = self._features(place_id, _MODALITY_NAMES.get(modality, "both"))
                if got is None:
                    return None
                vision, lidar = got
                kept = pb.PlaceLocals(place_id=place_id)
                for mod, value in (("vision", vision), ("lidar", lidar)):
                    f = t.features_in(value, f"locals[{place_id}].{mod}")
                    if f is not None:
                        getattr(kept, mod).CopyFrom(f)
            except Exception as e:
                self._callback_error = e
                return None
        if kept is None:
            return None
        pl = pb.PlaceLocals(place_id=place_id)
        for mod, wire in (("vision", pb.MODALITY_VISION), ("lidar", pb.MODALITY_LIDAR)):
            if modality in (pb.MODALITY_BOTH, wire) and kept.HasField(mod):
                getattr(pl, mod).CopyFrom(getattr(kept, mod))
        return pl if (pl.HasField("vision") or pl.HasField("lidar")) else None

    # -- results, counters, closing -----------------------------------------------------

    def next_result(self, timeout: Optional[float] = None) -> Optional[LocalizeResult]:
        """The next verified result (``for_place`` the keyframe, ``place_id`` 0, the
        verified ``hits`` and ``closures``), waiting at most ``timeout`` s; None on a
        timeout or once the session has ended (raises its :class:`placedb.Error` if it
        failed). Empty when the session was opened with ``on_result``."""
        try:
            item = self._results.get(timeout=timeout)
        except queue.Empty:
            return None
        if item is _END:
            self._results.put(_END)  # for every later reader
            if self._error is not None:
                raise self._error
            return None
        result: LocalizeResult = item
        return result

    def results(self, timeout: Optional[float] = None) -> Iterator[LocalizeResult]:
        """The verified results as they arrive, until the session ends (or ``timeout`` s
        pass with none)."""
        while True:
            r = self.next_result(timeout)
            if r is None:
                return
            yield r

    @property
    def stats(self) -> BudgetStats:
        """The counters now (see :class:`BudgetStats`)."""
        with self._lock:
            return BudgetStats(**self._counts)

    @property
    def stored(self) -> List[int]:
        """The places whose local features this session still keeps for the server."""
        with self._lock:
            return sorted(self._store)

    @property
    def anomalies(self) -> List[str]:
        """What the server sent that docs/budget.md does not allow (empty when it kept to
        it): a direct answer with nothing sent, an upload ack with hits, ..."""
        with self._lock:
            return list(self._anomalies)

    @property
    def callback_error(self) -> Optional[BaseException]:
        """The latest exception ``features`` or ``on_result`` raised (None if none did)."""
        return self._callback_error

    def _count(self, **delta: int) -> None:
        with self._lock:
            for name, n in delta.items():
                self._counts[name] += n

    def _note(self, text: str) -> None:
        with self._lock:
            self._anomalies.append(text)

    def _finish(self, err: Optional[Error]) -> None:
        with self._lock:
            if err is not None and self._error is None:
                self._error = err
            self._closed = True
            pending, self._pending = list(self._pending), collections.deque()
        ended = err or Error("CANCELLED", "the budget session ended before the server answered")
        for entry in pending:
            entry.future.set_exception(ended)
        self._requests.put(_CLOSE)  # lets gRPC's request thread go
        self._results.put(_END)
        self._jobs.put(_STOP)

    def close(self, timeout: float = 10.0) -> None:
        """Ends the session: half-closes the request stream, waits up to ``timeout`` s for
        the server to answer what was sent and end the stream, then cancels it. Messages
        still unanswered fail with ``CANCELLED``; requests for features still open are
        left to the server's timeout."""
        with self._lock:
            already, self._closed = self._closed, True
        if not already:
            self._requests.put(_CLOSE)
        me = threading.current_thread()
        if me is not self._reader:
            self._reader.join(timeout)
            if self._reader.is_alive():
                self.cancel()
                self._reader.join(timeout)
        if me is not self._worker:
            self._worker.join(timeout)

    def cancel(self) -> None:
        """Cancels the stream at once (from any thread)."""
        self._cancelled = True
        self._call.cancel()

    def __enter__(self) -> "BudgetSession":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
