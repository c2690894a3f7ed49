"""The REST face of the coordinator, assembled in one place.

:func:`create_app` builds the FastAPI app; its lifespan enters the store and the service (which
opens the bus session and starts the worker) as context managers, so a test — or uvicorn —
starts and stops the whole coordinator cleanly.  Handlers are thin: they read the service's
snapshots or the store's repository and shape the answer.  Lists are ``{"items", "total"}``;
an unknown id is 404, a bad parameter 422 with a message.
"""

from __future__ import annotations

from collections.abc import AsyncIterator, Iterable, Iterator
from contextlib import asynccontextmanager
from typing import Annotated, Any

from fastapi import FastAPI, HTTPException, Path, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import PlainTextResponse
from prometheus_client import CollectorRegistry, GCCollector, PlatformCollector, ProcessCollector
from prometheus_client.core import (
    CounterMetricFamily,
    GaugeMetricFamily,
    HistogramMetricFamily,
    Metric,
    SummaryMetricFamily,
)
from prometheus_client.exposition import choose_encoder
from pydantic import BaseModel

from coordinator.service.core import Service
from coordinator.service.fleet import RobotView
from coordinator.service.metrics import QUANTILES, LatencyWindow
from coordinator.service.shared import Dispatcher
from coordinator.service.store import (
    Decision,
    DecisionQuery,
    DecisionStatus,
    DecisionSummary,
    Page,
    RobotEvent,
    Store,
)
from coordinator.settings import CoordinatorSettings, KindName
from robots.model.costmap import CostMap
from robots.wire.protocol import BeliefMsg, Kind, KindScores, VoaTableRef

RobotIdPath = Annotated[str, Path(pattern=r"^[A-Za-z0-9_-]{1,64}$")]


class Health(BaseModel):
    ok: bool
    bus_connected: bool
    store_open: bool
    robots_online: int


class RobotSummary(BaseModel):
    """A robot as listed: presence, where it is on its plan, its latest belief."""

    robot_id: str
    online: bool
    #: When it last came online, went offline or changed plan (unix s).
    last_change: float
    #: When a plan or belief of it was last accepted (unix s; None: never).
    last_seen: float | None
    plan_id: str | None
    step: int | None
    #: ``step / m`` (spec §2's τ) of the latest belief.
    progress: float | None
    belief: dict[str, Any] | None
    active_decision: str | None


class Robot(RobotSummary):
    """One robot in full: its summary and its plan."""

    plan: dict[str, Any] | None


class RobotVoa(BaseModel):
    """A robot's latest scores: per kind its candidates (``protocol.KindScores``, the shape a
    decision record holds too) and the belief they answer."""

    robot_id: str
    plan_id: str | None
    strategy: str
    computed_at: float | None
    belief: BeliefMsg | None
    kinds: dict[Kind, KindScores]
    #: The VOA table the values came from: id, when it was computed, from which belief.
    table: VoaTableRef | None = None


class Drone(BaseModel):
    url: str | None = None
    link: bool
    link_error: str | None = None
    mode: str | None = None
    armed: bool | None = None
    position: dict[str, float] | None = None
    battery_pct: float | None = None
    job: dict[str, Any] | None = None


def create_app(
    settings: CoordinatorSettings, cmap: CostMap, dispatcher: Dispatcher | None = None
) -> FastAPI:
    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        with Store(settings.db) as store, Service(settings, store, cmap, dispatcher) as service:
            app.state.store = store
            app.state.service = service
            app.state.metrics = metrics_registry(service, store)
            yield

    app = FastAPI(
        title="VOA fleet coordinator",
        summary="Which robot the helper should assist, where and when (Value of Assistance).",
        version="1",
        lifespan=lifespan,
    )
    _routes(app)
    return app


def _service(request: Request) -> Service:
    return request.app.state.service


def _store(request: Request) -> Store:
    return request.app.state.store


def _summary(view: RobotView, active_id: str | None) -> RobotSummary:
    b, plan = view.belief, view.plan
    return RobotSummary(
        robot_id=view.robot_id,
        online=view.online,
        last_change=view.last_change,
        last_seen=view.last_seen or None,
        plan_id=plan.msg.plan_id if plan else None,
        step=b.step if b else None,
        progress=b.step / plan.plan.m if b and plan else None,
        belief=b.model_dump(by_alias=True) if b else None,
        active_decision=active_id,
    )


def _robot(view: RobotView, active: dict[str, Decision]) -> Robot:
    d = active.get(view.robot_id)
    summary = _summary(view, d.id if d else None)
    return Robot(**summary.model_dump(), plan=view.plan.doc if view.plan else None)


class _RobotJson:
    """Each robot's list entry as JSON, rebuilt only when the robot changed.

    With a thousand robots at 1 Hz, serialising every robot for every ``GET /robots`` costs
    more than the whole request budget; a page is instead the join of cached fragments, and
    at most one fragment per belief is ever built.  Always current: the key is the view's
    version and the robot's active decision.  Used from the event loop only (``/robots`` is
    an async handler), so it needs no lock."""

    def __init__(self) -> None:
        self._cache: dict[str, tuple[tuple[int, str | None], bytes]] = {}

    def page(self, service: Service, total: int, rows: list[tuple[str, int, str | None]]) -> bytes:
        parts = []
        for rid, version, active_id in rows:
            hit = self._cache.get(rid)
            if hit is not None and hit[0] == (version, active_id):
                parts.append(hit[1])
                continue
            view = service.robot(rid)
            if view is None:
                continue  # cannot happen: robots are never forgotten
            body = _summary(view, active_id).model_dump_json().encode()
            self._cache[rid] = ((view.version, active_id), body)
            parts.append(body)
        return b'{"items":[' + b",".join(parts) + b'],"total":%d}' % total


def _routes(app: FastAPI) -> None:
    # Handlers that only read the service's memory (a lock held for microseconds) are
    # ``async``: they run on the event loop, skipping the thread-pool hop that is most of a
    # request's cost at hundreds of requests per second.  Those that query SQLite stay plain
    # functions, run in the thread pool.
    @app.get("/health", responses={503: {"model": Health, "description": "not healthy"}})
    async def health(request: Request, response: Response) -> Health:
        """200 when the bus reaches a router and the store is open, else 503 (same body)."""
        service, store = _service(request), _store(request)
        ok = service.connected and store.is_open
        if not ok:
            response.status_code = 503
        return Health(
            ok=ok,
            bus_connected=service.connected,
            store_open=store.is_open,
            robots_online=service.online_count(),
        )

    robot_json = _RobotJson()

    @app.get("/robots", response_model=Page[RobotSummary])
    async def robots(
        request: Request,
        online: bool | None = None,
        limit: Annotated[int, Query(ge=1, le=1000)] = 100,
        offset: Annotated[int, Query(ge=0, le=10**9)] = 0,
    ) -> Response:
        """Robots in id order (``online`` filters by presence); ``/robots/{id}`` adds the plan."""
        service = _service(request)
        total, rows = service.robot_page(online, limit, offset)
        return Response(robot_json.page(service, total, rows), media_type="application/json")

    @app.get("/robots/{robot_id}", responses={404: {"description": "unknown robot"}})
    async def robot(request: Request, robot_id: RobotIdPath) -> Robot:
        service = _service(request)
        view = service.robot(robot_id)
        if view is None:
            raise HTTPException(404, f"unknown robot {robot_id!r}")
        return _robot(view, service.active())

    @app.get("/robots/{robot_id}/voa", responses={404: {"description": "unknown robot"}})
    async def robot_voa(request: Request, robot_id: RobotIdPath) -> RobotVoa:
        service = _service(request)
        if service.robot(robot_id) is None:
            raise HTTPException(404, f"unknown robot {robot_id!r}")
        scores = service.scores(robot_id)
        strategy = service.settings.normalisation
        if scores is None:
            return RobotVoa(
                robot_id=robot_id,
                plan_id=None,
                strategy=strategy,
                computed_at=None,
                belief=None,
                kinds={},
            )
        return RobotVoa(
            robot_id=robot_id,
            plan_id=scores.plan_id,
            strategy=strategy,
            computed_at=scores.computed_at,
            belief=scores.belief,
            kinds=scores.kinds,
            table=scores.table,
        )

    @app.get("/robots/{robot_id}/events", responses={404: {"description": "unknown robot"}})
    def robot_events(
        request: Request,
        robot_id: RobotIdPath,
        limit: Annotated[int, Query(ge=1, le=1000)] = 50,
        offset: Annotated[int, Query(ge=0, le=10**9)] = 0,
    ) -> Page[RobotEvent]:
        """Online / offline / plan events of one robot, newest first (kept across restarts)."""
        page = _store(request).list_events(robot_id=robot_id, limit=limit, offset=offset)
        if page.total == 0 and _service(request).robot(robot_id) is None:
            raise HTTPException(404, f"unknown robot {robot_id!r}")
        return page

    decision_pages: dict[DecisionQuery, tuple[int, bytes]] = {}

    @app.get("/decisions", response_model=Page[DecisionSummary] | Page[Decision])
    async def decisions(
        request: Request,
        robot: Annotated[str | None, Query(pattern=r"^[A-Za-z0-9_-]{1,64}$")] = None,
        status: DecisionStatus | None = None,
        kind: KindName | None = None,
        since: Annotated[float | None, Query(allow_inf_nan=False, description="unix s")] = None,
        until: Annotated[float | None, Query(allow_inf_nan=False, description="unix s")] = None,
        limit: Annotated[int, Query(ge=1, le=1000)] = 50,
        offset: Annotated[int, Query(ge=0, le=10**9)] = 0,
        full: Annotated[
            bool, Query(description="whole records (heavy: each holds every robot considered)")
        ] = False,
    ) -> Response:
        """Newest first.  Summaries (choice, history, outcome) unless ``full``; one decision's
        whole record is ``/decisions/{id}``."""
        if since is not None and until is not None and until < since:
            raise HTTPException(422, "until must not be before since")

        query = DecisionQuery(
            robot_id=robot,
            status=status,
            kind=kind,
            since=since,
            until=until,
            limit=limit,
            offset=offset,
        )

        def page() -> bytes:
            return _store(request).decisions_json(query, full)

        # Whole records (a megabyte each with a large fleet) are read in the thread pool.  A
        # page of summaries is a sub-millisecond query on this thread's WAL reader, and is
        # asked for far more often than decisions change: answers are kept until the next
        # write (the count is read before the query, so a cached answer is never older).
        if full:
            body = await run_in_threadpool(page)
        else:
            writes = _store(request).decision_writes
            hit = decision_pages.get(query)
            if hit is not None and hit[0] == writes:
                body = hit[1]
            else:
                body = page()
                if len(decision_pages) >= 256:
                    decision_pages.clear()
                decision_pages[query] = (writes, body)
        return Response(body, media_type="application/json")

    @app.get(
        "/decisions/{decision_id}",
        response_model=Decision,
        responses={404: {"description": "unknown decision"}},
    )
    def decision(request: Request, decision_id: Annotated[str, Path(max_length=64)]) -> Response:
        """One decision with its whole record (every robot considered), as stored."""
        body = _store(request).decision_json(decision_id)
        if body is None:
            raise HTTPException(404, f"unknown decision {decision_id!r}")
        return Response(body, media_type="application/json")

    @app.get("/drone")
    def drone(request: Request) -> Drone:
        """The helper drone: link, mode, armed, position (map metres), battery, current job.
        Always 200; ``link`` is false when no drone is attached or it is not answering."""
        status = getattr(_service(request).dispatcher, "status", None)
        if status is None:
            return Drone(link=False, link_error="no drone attached (start with --mavlink)")
        return Drone(**status())

    @app.get("/metrics", response_class=PlainTextResponse)
    def metrics(request: Request) -> Response:
        """Prometheus exposition: text format 0.0.4, or OpenMetrics when ``Accept`` asks."""
        encode, content_type = choose_encoder(request.headers.get("accept", ""))
        return Response(encode(request.app.state.metrics), media_type=content_type)


def metrics_registry(service: Service, store: Store) -> CollectorRegistry:
    """This coordinator's metrics and the process's own (CPU, memory, descriptors, GC).

    A registry per app rather than prometheus_client's global one: a test process builds
    several apps, and each must expose its own service's figures."""
    registry = CollectorRegistry()
    registry.register(_VoaCollector(service, store))
    ProcessCollector(registry=registry)
    PlatformCollector(registry=registry)
    GCCollector(registry=registry)
    return registry


class _VoaCollector:
    """Reads the service, its dispatcher and the store at each scrape; owns no state."""

    def __init__(self, service: Service, store: Store) -> None:
        self._service, self._store = service, store

    def collect(self) -> Iterator[Metric]:
        service = self._service
        received, rejected, online = service.counters()
        with service.lock:
            recovered = dict(service.fleet.recovered)
        yield _counter(
            "voa_messages_total",
            "Messages received from the bus, by kind.",
            received.items(),
            "kind",
        )
        messages_rejected = CounterMetricFamily(
            "voa_messages_rejected_total",
            "Messages refused, by kind and reason.",
            labels=["kind", "reason"],
        )
        for (k, r), n in sorted(rejected.items()):
            messages_rejected.add_metric([k, r], n)
        yield messages_rejected
        yield _counter(
            "voa_messages_recovered_total",
            "Beliefs refused because their plan had not come yet, taken when it came just"
            " after them.",
            recovered.items(),
            "kind",
        )
        h = service.pipeline.voa_seconds.snapshot()
        yield HistogramMetricFamily(
            "voa_computation_seconds",
            "Time of one VOA engine call (one robot, one kind).",
            buckets=[
                *((str(b), c) for b, c in zip(h.buckets, h.counts, strict=True)),
                ("+Inf", h.total),
            ],
            sum_value=h.sum,
        )
        yield _gauge(
            "voa_decisions",
            "Decisions in the store, by status.",
            self._store.count_by_status().items(),
            "status",
        )
        yield GaugeMetricFamily(
            "voa_robots_online", "Robots whose liveliness token is present.", value=online
        )
        yield CounterMetricFamily(
            "voa_compute_errors_total",
            "VOA computations that failed.",
            value=service.pipeline.compute_errors,
        )
        yield CounterMetricFamily(
            "voa_refused_transitions_total",
            "Decision status changes the lifecycle does not allow, refused (store.TRANSITIONS).",
            value=service.decisions.refused_transitions,
        )
        first_ack = getattr(service.dispatcher, "first_ack", None)
        if isinstance(first_ack, LatencyWindow):
            yield _latency(
                "voa_decision_to_first_ack_seconds",
                "Decision handed to the drone → the vehicle's first COMMAND_ACK for it.",
                first_ack,
            )
        yield _latency(
            "voa_belief_to_voa_seconds",
            "Belief received → VOA from it stored (quantiles over the latest samples).",
            service.pipeline.belief_latency,
        )
        for path, latency in service.pipeline.decision_latency.items():
            yield _latency(
                f"voa_belief_to_decision_{path}_seconds",
                "Belief received → the first decision cycle whose inputs include it, for beliefs"
                + (
                    " scored from a VOA table their robot already had when they came in."
                    if path == "table"
                    else " that waited for the engine (a new table or a piece of one)."
                ),
                latency,
            )
        yield CounterMetricFamily(
            "voa_beliefs_superseded_total",
            "Beliefs replaced by a newer one before a VOA from them was stored.",
            value=service.pipeline.beliefs_superseded,
        )
        yield CounterMetricFamily(
            "voa_table_hits_total",
            "Beliefs scored from their robot's VOA table (the belief followed the model's"
            " prediction).",
            value=service.pipeline.table_hits,
        )
        yield _counter(
            "voa_table_computations_total",
            "VOA tables computed, by why the previous one could not serve (first, plan, assist,"
            " departed, offline).",
            service.pipeline.table_computations.items(),
            "reason",
        )
        yield CounterMetricFamily(
            "voa_table_fills_total",
            "Pieces of VOA tables filled in after their first answer.",
            value=service.pipeline.table_fills,
        )


def _counter(name: str, help_text: str, counts: Iterable[tuple[str, int]], label: str) -> Metric:
    """A counter with one label, its samples in label order."""
    family = CounterMetricFamily(name, help_text, labels=[label])
    for k, n in sorted(counts):
        family.add_metric([k], n)
    return family


def _gauge(name: str, help_text: str, values: Iterable[tuple[str, int]], label: str) -> Metric:
    """A gauge with one label, its samples in label order."""
    family = GaugeMetricFamily(name, help_text, labels=[label])
    for k, n in sorted(values):
        family.add_metric([k], n)
    return family


def _latency(name: str, help_text: str, latency: LatencyWindow) -> Metric:
    """A Prometheus summary: nearest-rank quantiles of the kept samples (NaN while there are
    none), sum and count of all.  prometheus_client's own Summary keeps no quantiles, so they
    are added here as the samples the text format defines for them."""
    snap = latency.snapshot(QUANTILES)
    family = SummaryMetricFamily(name, help_text, labels=[])
    for q, v in zip(snap.quantiles, snap.values, strict=True):
        family.add_sample(name, {"quantile": str(q)}, v)
    family.add_metric([], snap.total, snap.sum)
    return family
