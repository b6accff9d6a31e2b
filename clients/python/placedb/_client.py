"""``placedb.Client``: a thin, typed, blocking wrapper over the generated gRPC stub."""

from __future__ import annotations

import time
import uuid
from typing import Any, Callable, Iterable, Iterator, List, Mapping, Optional, Sequence, Tuple, Union

import grpc

from . import _convert as t
from . import _lidar
from ._bandwidth import BandwidthBudget, budget_in
from ._budget import BudgetSession, FeatureSource
from ._closures import (
    Alignment,
    Closure,
    ClosureConfig,
    alignment_out,
    closure_config_in,
    closure_in,
    closure_out,
    state_name,
    state_of,
    uint_of,
)
from ._proto import placedb_pb2 as pb
from ._proto import placedb_pb2_grpc as pb_grpc
from ._types import (
    ArrayLike,
    CloudLike,
    Encoder,
    Error,
    FeaturesLike,
    Hits,
    ImageLike,
    LidarEncoder,
    LocalSchema,
    MapInfo,
    Place,
    LocalizeResult,
    StoredPlace,
)
from ._requests import Near, query_request
from ._streams import ClosureWatch, LocalizeSession, Watch
from ._transport import MAX_MESSAGE_BYTES, Transport

__all__ = ["Client", "Watch", "LocalizeSession", "MAX_MESSAGE_BYTES"]

#: A closure as :meth:`Client.add_closures` takes it.
ClosureLike = Union[Closure, Mapping[str, Any], pb.Closure]


class Client:
    """A connection to a placedb server's gRPC face.

    >>> import numpy as np, placedb
    >>> c = placedb.Client("127.0.0.1:50051")                       # doctest: +SKIP
    >>> c.create_map("m", channels={"g": (256, "cosine")})          # doctest: +SKIP
    >>> c.add_places("m", [placedb.Place(robot="r", globals={"g": np.ones(256)})])  # doctest: +SKIP
    [1]

    ``address`` is ``HOST:PORT``, ``http://HOST:PORT`` or ``https://HOST:PORT`` (TLS
    with the system's roots; pass ``credentials`` for a private CA or client
    certificates). ``token`` (the admin token or a robot's) is sent with every call as
    ``authorization: Bearer <token>``. ``timeout`` (seconds) bounds each unary call.
    Every method raises :class:`placedb.Error` on failure. A client is safe to share
    between threads; ``close()`` it (or use ``with``) when done. The loop-closure calls
    (``add_closures``, ``closures``, ``all_closures``, ``watch_closures``,
    ``alignment``) and ``budget_session`` follow the streams.
    """

    def __init__(
        self,
        address: str,
        token: Optional[str] = None,
        *,
        timeout: Optional[float] = None,
        credentials: Optional[grpc.ChannelCredentials] = None,
        options: Sequence[Tuple[str, Any]] = (),
    ) -> None:
        self._t = Transport(address, token, timeout, credentials, options)
        self.address = address

    # -- plumbing -----------------------------------------------------------------

    @property
    def stub(self) -> pb_grpc.PlaceDbStub:
        """The generated stub, for RPCs and fields this wrapper does not cover. Pass
        ``metadata=client.metadata`` to authenticate its calls."""
        return self._t.stub

    @property
    def metadata(self) -> Tuple[Tuple[str, str], ...]:
        """The call metadata (the ``authorization`` header, when there is a token)."""
        return self._t.metadata

    def wait_ready(self, timeout: float = 10.0) -> None:
        """Blocks until the channel is connected (raises ``Error("UNAVAILABLE")`` after
        ``timeout`` seconds)."""
        try:
            grpc.channel_ready_future(self._t.channel).result(timeout=timeout)
        except grpc.FutureTimeoutError:
            raise Error("UNAVAILABLE", f"no connection to {self.address} within {timeout} s") from None

    def close(self) -> None:
        """Closes the channel; streams still open are cancelled."""
        self._t.channel.close()

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # -- maps ----------------------------------------------------------------------

    def create_map(
        self,
        name: str,
        channels: Mapping[str, Union[Tuple[int, str], Tuple[int, str, str]]],
        vision: Optional[Union[Tuple[int, ...], LocalSchema]] = None,
        lidar: Optional[Union[Tuple[int, ...], LocalSchema]] = None,
        *,
        defaults: Optional[Mapping[str, Any]] = None,
        encoders: Sequence[Union[Encoder, Mapping[str, Any]]] = (),
        index: Optional[Mapping[str, Union[str, Mapping[str, int]]]] = None,
        lidar_encoders: Sequence[Union[LidarEncoder, Mapping[str, Any]]] = (),
        closures: Optional[Union[ClosureConfig, Mapping[str, Any]]] = None,
        budget: Optional[Union[BandwidthBudget, Mapping[str, Any]]] = None,
    ) -> MapInfo:
        """Creates map ``name``.

        ``channels`` maps each global-descriptor channel to ``(dim, metric)``, metric
        ``"l2"``, ``"cosine"`` or ``"inner_product"`` (the first channel is the default
        for queries), or to ``(dim, metric, encoder)`` for a channel the server fills
        from images or point clouds with that encoder. ``encoders`` declares the image
        encoders: each an :class:`Encoder` (or a dict of its fields) naming a model in
        the server's ``--model-dir``. ``lidar_encoders`` declares the LiDAR encoders,
        each a :class:`LidarEncoder` (or a dict of its fields; zero fields get the
        server's defaults, echoed in ``MapInfo.lidar_encoders``): a channel filled by one
        is metric ``"l2"`` and may declare dim 0 for its ``rings * sectors`` (1200 by
        default), e.g. ``channels={"scan": (0, "l2", "sc")}``, and with
        ``local_features`` the ``lidar`` schema may be left out (the server fills
        ``(33, 3)``, FPFH).
        ``vision`` / ``lidar`` give the local parts the map keeps as
        ``(descriptor_dim, keypoint_dim)`` or ``(descriptor_dim, keypoint_dim,
        superfeature_dim, superfeature_count)`` — keypoints are 2-D for vision, 3-D for
        LiDAR; None keeps none. ``defaults`` sets per-map re-ranking defaults
        (``RerankDefaults`` field names: ``threshold``, ``min_matches_vision``, ...,
        ``scoring`` as ``"fused"``/``"normalized"``/``"count"``/``"geometric"``). ``index`` picks a channel's
        retrieval index: channel name → ``"exact"`` (the default: an exact scan) or
        ``"hnsw"`` (an HNSW graph the server links in the background after writes), or a
        dict ``{"kind": "hnsw", "m": 16, "ef_construction": 100, "ef_search": 128}``
        (kind defaults to ``"hnsw"``; numbers left out or 0 get the server's defaults,
        echoed in ``MapInfo.indexes``; ``"exact"`` takes none). ``closures`` (a
        :class:`ClosureConfig` or a dict of its fields; zero fields get the server's
        defaults) sets how loop closures are checked, and makes ``localize`` record its
        verified LiDAR hits as closures by default; without it ``add_closures`` still
        works, with the defaults. ``budget`` (a :class:`BandwidthBudget` or a dict of its
        fields; zero fields get the server's defaults) lets robots on thin links defer
        their keyframes' local features and upload them only for the candidate pairs the
        server picks to verify each period (docs/budget.md; see ``budget_session``).
        ``ALREADY_EXISTS`` if taken.
        """
        index = dict(index or {})
        for ch in index:
            if ch not in channels:
                raise Error(
                    "INVALID_ARGUMENT",
                    f"index[{ch!r}]: no such channel; the map's channels are {', '.join(repr(c) for c in channels)}",
                )
        schema = pb.MapSchema()
        for i, (ch, spec) in enumerate(channels.items()):
            try:
                dim, metric, *rest = spec
                if len(rest) > 1:
                    raise ValueError
            except (TypeError, ValueError):
                raise Error(
                    "INVALID_ARGUMENT", f"schema.channels[{i}]: expected (dim, metric) or (dim, metric, encoder), got {spec!r}"
                ) from None
            schema.channels.add(
                name=ch,
                dim=int(dim),
                metric=t.metric_of(metric, f"schema.channels[{i}].metric"),
                encoder=str(rest[0]) if rest else "",
            )
            if ch in index:
                schema.channels[i].index.CopyFrom(t.index_in(index[ch], f"schema.channels[{i}].index"))
        for i, e in enumerate(encoders):
            schema.encoders.append(t.encoder_in(e, f"schema.encoders[{i}]"))
        for i, le in enumerate(lidar_encoders):
            schema.lidar_encoders.append(_lidar.lidar_encoder_in(le, f"schema.lidar_encoders[{i}]"))
        for mod, value in (("vision", vision), ("lidar", lidar)):
            s = t.local_schema_in(value, f"schema.{mod}")
            if s is not None:
                getattr(schema, mod).CopyFrom(s)
        if closures is not None:
            schema.closures.SetInParent()
            schema.closures.CopyFrom(closure_config_in(closures, "schema.closures"))
        if budget is not None:
            schema.budget.SetInParent()  # all zeros is a budget too: the server's defaults
            schema.budget.CopyFrom(budget_in(budget, "schema.budget"))
        if defaults:
            d = dict(defaults)
            if "scoring" in d:
                d["scoring"] = t.scoring_of(d["scoring"])
            try:
                schema.defaults.CopyFrom(pb.RerankDefaults(**d))
            except (TypeError, ValueError) as e:
                raise Error("INVALID_ARGUMENT", f"schema.defaults: {e}") from None
        info = self._t.call(self._t.stub.CreateMap, pb.CreateMapRequest(name=name, schema=schema))
        self._t.forget(name)
        return t.map_info_out(info)

    def get_map(self, name: str) -> MapInfo:
        """The map's schema and counters (``NOT_FOUND`` if there is none)."""
        return t.map_info_out(self._t.call(self._t.stub.GetMap, pb.GetMapRequest(name=name)))

    def list_maps(self) -> List[MapInfo]:
        """Every map the caller may see."""
        return [t.map_info_out(m) for m in self._t.call(self._t.stub.ListMaps, pb.ListMapsRequest()).maps]

    def delete_map(self, name: str) -> bool:
        """Deletes map ``name`` with all its places (``NOT_FOUND`` if there is none);
        returns the server's ``deleted`` flag."""
        self._t.forget(name)
        return bool(self._t.call(self._t.stub.DeleteMap, pb.DeleteMapRequest(name=name)).deleted)

    # -- places --------------------------------------------------------------------

    def add_places(self, map: str, places: Iterable[Place], idempotency_key: str = "") -> List[int]:
        """Adds a batch of places, all or nothing, durable before it returns; returns
        their ids in order (assigned where ``Place.id`` is 0). With ``idempotency_key``
        (1..128 bytes) a second call with the same key returns the first one's ids and
        adds nothing, so it may be retried after an outcome-unknown error."""
        req = pb.AddPlacesRequest(map=map, idempotency_key=idempotency_key)
        for i, p in enumerate(places):
            req.places.append(t.place_in(p, f"places[{i}]"))
        return list(self._t.call(self._t.stub.AddPlaces, req).ids)

    def add_places_retrying(
        self, map: str, places: Iterable[Place], *, attempts: int = 6, backoff_s: float = 0.1
    ) -> List[int]:
        """``add_places`` under a fresh idempotency key, retried with that key (backing
        off from ``backoff_s``, doubling) while the outcome is unknown (``UNAVAILABLE``,
        ``DEADLINE_EXCEEDED``, ``INTERNAL``, ``UNKNOWN``) or the server is busy
        (``RESOURCE_EXHAUSTED``): the batch is stored once. Other errors raise at once."""
        places = list(places)
        key = uuid.uuid4().hex
        retried = {"UNAVAILABLE", "DEADLINE_EXCEEDED", "INTERNAL", "UNKNOWN", "RESOURCE_EXHAUSTED"}
        for attempt in range(attempts):
            try:
                return self.add_places(map, places, idempotency_key=key)
            except Error as e:
                if e.code not in retried or attempt + 1 == attempts:
                    raise
                time.sleep(backoff_s * (2**attempt))
        raise AssertionError("unreachable")

    def get_place(self, map: str, id: int) -> StoredPlace:
        """One place with its descriptors and local features (``NOT_FOUND`` if absent)."""
        return self._t.place_out(map, self._t.call(self._t.stub.GetPlace, pb.GetPlaceRequest(map=map, id=int(id))))

    def delete_places(self, map: str, ids: Iterable[int]) -> int:
        """Deletes the given places (unknown ids are ignored); returns how many were."""
        req = pb.DeletePlacesRequest(map=map, ids=[int(i) for i in ids])
        return int(self._t.call(self._t.stub.DeletePlaces, req).deleted)

    # -- queries -------------------------------------------------------------------

    def query(
        self,
        map: str,
        v: Optional[ArrayLike] = None,
        k: int = 5,
        *,
        image: Optional[ImageLike] = None,
        cloud: Optional[CloudLike] = None,
        channel: str = "",
        rerank: Optional[str] = None,
        vision: Optional[FeaturesLike] = None,
        lidar: Optional[FeaturesLike] = None,
        robots: Optional[Sequence[str]] = None,
        exclude_robots: Optional[Sequence[str]] = None,
        sessions: Optional[Sequence[str]] = None,
        near: Optional[Near] = None,
        stamp_min_ns: int = 0,
        stamp_max_ns: int = 0,
        exclude_recent: Optional[Tuple[str, int]] = None,
        candidates: int = 0,
        modality: Optional[str] = None,
        stamp_ns: int = 0,
        threshold: Optional[float] = None,
        seed: Optional[int] = None,
        min_matches_vision: Optional[int] = None,
        min_matches_lidar: Optional[int] = None,
        inlier_threshold_vision: Optional[float] = None,
        inlier_threshold_lidar: Optional[float] = None,
        ratio_test: Optional[float] = None,
        superfeature_ratio: Optional[float] = None,
        scoring: Optional[str] = None,
        exact: bool = False,
        ef_search: Optional[int] = None,
        record_closures: Optional[bool] = None,
        from_place: int = 0,
    ) -> Hits:
        """The ``k`` places nearest to global descriptor ``v``, best first.

        Instead of ``v``, ``image`` (PNG or JPEG bytes, or a path) or ``cloud`` (a LiDAR
        scan in the sensor frame, anything :func:`placedb.read_cloud` takes) has the server
        encode the query with the (LiDAR) encoder of ``channel`` ("" = the first channel
        that has one; a cloud also fills ``lidar``); give one of the three. On a Scan
        Context channel hits carry ``yaw_rad``. ``channel`` "" is the map's first. ``rerank`` is
        None, ``"ransac"`` (verifies the ``candidates`` nearest by matching ``vision``
        and/or ``lidar`` local features: a homography per vision hit, a rigid transform
        per LiDAR hit) or ``"superfeatures"``; ``modality`` (``"vision"``/``"lidar"``,
        None = both) limits it. Filters, all of which must hold: ``robots``,
        ``exclude_robots``, ``sessions``, ``near=((x, y, z), radius_m)``, a stamp range,
        ``exclude_recent=(robot_id, window_ns)`` relative to ``stamp_ns``. The rest
        override the map's re-ranking defaults. On a channel with an HNSW index,
        ``exact=True`` forces the exact scan and ``ef_search`` (1..4096) overrides the
        channel's search breadth for this query. ``record_closures=True`` with
        ``from_place`` (the stored place this query describes) makes each verified hit
        with a rigid transform a closure from that place (see ``closures``). Returns
        :class:`Hits` (a list of :class:`Hit` with ``.timing`` and ``.plan``, the
        server's search plan, e.g.
        ``"ann: HNSW ef_search 128 over N rows + 0 unlinked ..."`` or ``"scan: ..."``).
        """
        given = [name for name, value in (("v", v), ("image", image), ("cloud", cloud)) if value is not None]
        if len(given) != 1:
            what = "global_descriptor: give one of the query's descriptor v, an image or a cloud"
            raise Error("INVALID_ARGUMENT", f"{what}, not {' and '.join(given)}" if given else what)
        req = query_request(
            map, v, image=image, cloud=cloud, k=k, channel=channel, rerank=rerank, vision=vision, lidar=lidar,
            robots=robots, exclude_robots=exclude_robots, sessions=sessions, near=near, stamp_min_ns=stamp_min_ns,
            stamp_max_ns=stamp_max_ns, exclude_recent=exclude_recent, candidates=candidates, modality=modality,
            stamp_ns=stamp_ns,
            options=dict(
                threshold=threshold, seed=seed, min_matches_vision=min_matches_vision,
                min_matches_lidar=min_matches_lidar, inlier_threshold_vision=inlier_threshold_vision,
                inlier_threshold_lidar=inlier_threshold_lidar, ratio_test=ratio_test,
                superfeature_ratio=superfeature_ratio, scoring=scoring, exact=exact or None,
                ef_search=ef_search, record_closures=record_closures, from_place=from_place or None,
            ),
        )  # fmt: skip
        resp = self._t.call(self._t.stub.Query, req)
        return t.hits_out(resp.hits, resp.timing if resp.HasField("timing") else None, resp.plan)

    # -- streams -------------------------------------------------------------------

    def watch(
        self,
        map: str,
        after_seq: int = 0,
        *,
        robots: Optional[Sequence[str]] = None,
        omit_local_features: bool = False,
        uid: int = 0,
        timeout: Optional[float] = None,
    ) -> "Watch":
        """Every change of ``map`` with seq > ``after_seq``, in seq order, then live
        changes as they happen: an iterator of :class:`Event`. It blocks waiting for the
        next change; ``cancel()`` it (from any thread) or use it as a context manager to
        stop. ``robots`` keeps only their places' changes; ``uid`` (a ``MapInfo.uid``)
        refuses a resume into another incarnation of the map (``FAILED_PRECONDITION``);
        ``timeout`` ends the stream after that many seconds (``DEADLINE_EXCEEDED``).
        """
        req = pb.WatchRequest(
            map=map,
            after_seq=int(after_seq),
            omit_local_features=omit_local_features,
            robots=list(robots or ()),
            uid=int(uid),
        )
        try:
            call = self._t.stub.Watch(req, metadata=self._t.metadata, timeout=timeout)
        except grpc.RpcError as e:  # pragma: no cover - errors arrive on iteration
            raise Error._from_rpc(e) from None
        return Watch(self._t, map, call)

    def localize(
        self,
        map: str,
        k: int = 5,
        *,
        channel: str = "",
        rerank: Optional[str] = None,
        robots: Optional[Sequence[str]] = None,
        exclude_robots: Optional[Sequence[str]] = None,
        sessions: Optional[Sequence[str]] = None,
        near: Optional[Near] = None,
        exclude_recent: Optional[Tuple[str, int]] = None,
        candidates: int = 0,
        modality: Optional[str] = None,
        **options: Any,
    ) -> "LocalizeSession":
        """Opens a SLAM frontend's session on ``map``: ``send`` keyframes one by one;
        each is queried (with these options, as in :meth:`query`; its descriptor of
        ``channel`` and its local features are the query; a keyframe with an ``image``
        or a ``cloud`` is encoded by the server, and ``channel`` "" then queries the
        first channel it fills) and, if sent with ``add=True``, stored. Unless ``exclude_recent`` is given, the robot's own places
        of the server's recent window are skipped. ``record_closures`` (default: on for a
        map whose schema sets ``closures``) makes the verified hits of an added keyframe
        closures from it (``LocalizeResult.closures``). Close it (or use ``with``) when done.
        """
        template = query_request(
            map, None, k=k, channel=channel, rerank=rerank, vision=None, lidar=None, robots=robots,
            exclude_robots=exclude_robots, sessions=sessions, near=near, stamp_min_ns=0, stamp_max_ns=0,
            exclude_recent=exclude_recent, candidates=candidates, modality=modality, stamp_ns=0, options=options,
        )  # fmt: skip
        return LocalizeSession(self._t, map, template)

    # -- loop closures -------------------------------------------------------------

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
        the place's pose solved in a pose graph of the accepted closures and the odometry
        between them, so that ``transform @ pose`` is the place's pose in the map frame."""
        req = pb.GetAlignmentRequest(
            map=map, robot_id=robot, session_id=session, near_place=uint_of(near_place, "near_place")
        )
        return alignment_out(self._t.call(self._t.stub.GetAlignment, req))

    # -- the bandwidth budget --------------------------------------------------------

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
