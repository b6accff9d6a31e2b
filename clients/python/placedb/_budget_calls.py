"""``Client.budget_session``, kept apart from ``_client`` as the closure calls are:
:class:`Client` inherits it."""

from __future__ import annotations

from typing import Any, Callable, Optional, Sequence, Tuple

from ._budget import BudgetSession, FeatureSource
from ._requests import Near, query_request
from ._transport import Transport
from ._types import LocalizeResult

__all__ = ["BudgetCalls"]


class BudgetCalls:
    """``Client.budget_session`` (:class:`placedb.Client` inherits it)."""

    _t: Transport

    def budget_session(
        self,
        map: str,
        robot: str,
        *,
        features: Optional[FeatureSource] = None,
        on_result: Optional[Callable[[LocalizeResult], None]] = None,
        keep_locals: Optional[bool] = None,
        k: int = 5,
        channel: str = "",
        rerank: Optional[str] = "ransac",
        robots: Optional[Sequence[str]] = None,
        exclude_robots: Optional[Sequence[str]] = None,
        sessions: Optional[Sequence[str]] = None,
        near: Optional[Near] = None,
        exclude_recent: Optional[Tuple[str, int]] = None,
        candidates: int = 0,
        modality: Optional[str] = None,
        **options: Any,
    ) -> BudgetSession:
        """Opens robot ``robot``'s :class:`BudgetSession` on ``map`` (a map created with
        ``budget``): a ``Localize`` stream whose keyframes defer their local features.
        The query options are :meth:`localize`'s (``rerank`` defaults to ``"ransac"``:
        the server verifies the pairs it picks with them). The session answers the
        server's requests for features from what its deferred keyframes left with it
        (``keep_locals``, the default without ``features``) or by calling
        ``features(place_id, modality) -> (vision, lidar)`` on its worker thread.
        ``on_result(result)``, run on that thread, takes the verified results instead
        of :meth:`BudgetSession.next_result`."""
        template = query_request(
            map, None, k=k, channel=channel, rerank=rerank, vision=None, lidar=None, robots=robots,
            exclude_robots=exclude_robots, sessions=sessions, near=near, stamp_min_ns=0, stamp_max_ns=0,
            exclude_recent=exclude_recent, candidates=candidates, modality=modality, stamp_ns=0, options=options,
        )  # fmt: skip
        return BudgetSession(
            self._t, map, robot, template, features=features, on_result=on_result, keep_locals=keep_locals,
            timeout=self._t.timeout,
        )  # fmt: skip
