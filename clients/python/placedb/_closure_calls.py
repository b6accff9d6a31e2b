"""``Client``'s loop-closure calls (AddClosures, ListClosures, WatchClosures,
GetAlignment), kept apart from ``_client``: :class:`Client` inherits them."""

from __future__ import annotations

from typing import Any, Iterable, Iterator, List, Mapping, Optional, Tuple, Union

import grpc

from ._closures import Alignment, Closure, alignment_out, closure_in, closure_out, state_name, state_of, uint_of
from ._proto import placedb_pb2 as pb
from ._streams import ClosureWatch
from ._transport import Transport
from ._errors import Error

__all__ = ["ClosureCalls"]

#: A closure as :meth:`ClosureCalls.add_closures` takes it.
ClosureLike = Union[Closure, Mapping[str, Any], pb.Closure]


class ClosureCalls:
    """The loop-closure methods of :class:`placedb.Client`."""

    _t: Transport

    def add_closures(self, map: str, closures: Iterable[ClosureLike]) -> List[Tuple[int, str]]:
        """Adds a back end's own closures (e.g. PnP results) between stored places; each
        is checked against the robots' trajectories and the other closures. Each is a
        :class:`Closure` (``Closure(from_place=..., to_place=..., transform=...)``; the
        transform maps the from-place's frame to the to-place's), a dict of its fields,
        or a ``placedb.v1.Closure`` (sent as it is). Returns ``(id, state)`` per closure,
        in order, the state as it is now: ``"pending"`` until enough consistent closures
        link the same pair of trajectories (the map's ``ClosureConfig.min_group``, 3 by
        default), then ``"accepted"``; ``"rejected"`` when it contradicts the accepted
        ones. An unknown place is ``NOT_FOUND``; a robot token may add closures from its
        own places only."""
        req = pb.AddClosuresRequest(map=map)
        for i, c in enumerate(closures):
            req.closures.append(closure_in(c, f"closures[{i}]"))
        resp = self._t.call(self._t.stub.AddClosures, req)
        return [(int(i), state_name(s)) for i, s in zip(resp.ids, resp.states)]

    def closures(
        self,
        map: str,
        robot: Optional[str] = None,
        state: Optional[str] = None,
        after_seq: int = 0,
        limit: int = 0,
    ) -> List[Closure]:
        """One page of the map's closures with seq > ``after_seq``, ordered by seq (the
        seq of each one's latest change): only those with a place of ``robot`` (None:
        all) and in ``state`` (``"pending"``, ``"accepted"``, ``"rejected"``,
        ``"revoked"``; None: every state); at most ``limit`` (0: the server's page, 1000).
        The next page starts after the last one's ``seq``; :meth:`all_closures` pages
        through them all."""
        req = pb.ListClosuresRequest(
            map=map,
            robot_id=robot or "",
            state=state_of(state, "state") if state is not None else pb.CLOSURE_STATE_UNSPECIFIED,
            after_seq=uint_of(after_seq, "after_seq"),
            limit=uint_of(limit, "limit", 32),
        )
        return [closure_out(c) for c in self._t.call(self._t.stub.ListClosures, req).closures]

    def all_closures(
        self, map: str, robot: Optional[str] = None, state: Optional[str] = None, *, page_size: int = 0
    ) -> Iterator[Closure]:
        """Every closure :meth:`closures` would list, page by page (``page_size`` each, 0:
        the server's; each page asked for after the last one's ``seq``) until a page comes
        back empty. A closure that changes while this runs may come again, later, at its
        new seq."""
        after = 0
        while True:
            page = self.closures(map, robot=robot, state=state, after_seq=after, limit=page_size)
            if not page:
                return
            yield from page
            after = max(c.seq for c in page)

    def watch_closures(self, map: str, after_seq: int = 0, *, timeout: Optional[float] = None) -> ClosureWatch:
        """Every closure change of ``map`` with seq > ``after_seq``, in seq order, then
        live ones as they happen (gapless and resumable, like :meth:`watch`): an iterator
        of :class:`ClosureEvent` ``(seq, closure)``, the closure as that change left it.
        ``cancel()`` it or use it as a context manager to stop; ``timeout`` ends the
        stream after that many seconds (``DEADLINE_EXCEEDED``)."""
        req = pb.WatchClosuresRequest(map=map, after_seq=uint_of(after_seq, "after_seq"))
        try:
            call = self._t.stub.WatchClosures(req, metadata=self._t.metadata, timeout=timeout)
        except grpc.RpcError as e:  # pragma: no cover - errors arrive on iteration
            raise Error._from_rpc(e) from None
        return ClosureWatch(call)

    def alignment(self, map: str, robot: str, session: str = "", near_place: int = 0) -> Alignment:
        """How the trajectory of ``robot`` (its ``session``; "": its only or first one)
        sits in the map frame, the anchor trajectory's frame, from its accepted closures:
        an :class:`Alignment` whose ``transform`` maps the trajectory's frame to the map
        frame. With ``near_place`` (a place of that trajectory) the alignment local to it:
        closures near it along the trajectory weigh more, and the drift from them is in
        the covariance."""
        req = pb.GetAlignmentRequest(
            map=map, robot_id=robot, session_id=session, near_place=uint_of(near_place, "near_place")
        )
        return alignment_out(self._t.call(self._t.stub.GetAlignment, req))
