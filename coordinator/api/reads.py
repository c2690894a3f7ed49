"""The read side of the REST API: robots, their VOA, decisions, the drone, metrics (viewer
role; ``/health`` is in ``health.py``, open to all).

Handlers are thin: they read the service's snapshots or the store's repository and shape the
answer.  Lists are ``{"items", "total"}``; an unknown id is 404, a bad parameter 422.
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Path, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import PlainTextResponse
from prometheus_client.exposition import choose_encoder
from pydantic import BaseModel

from coordinator.api.errors import invalid
from coordinator.service.core import Service
from coordinator.service.event_feed import drone_documents
from coordinator.service.fleet import RobotView
from coordinator.service.store import (
    Decision,
    DecisionQuery,
    DecisionStatus,
    DecisionSummary,
    Page,
    RobotEvent,
    Store,
)
from coordinator.settings import KindName
from robots.wire.protocol import BeliefMsg, Kind, KindScores, VoaTableRef

RobotIdPath = Annotated[str, Path(pattern=r"^[A-Za-z0-9_-]{1,64}$")]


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
    #: ``d1``, ``d2``, … in ``--mavlink`` order (None: no drone attached).
    id: str | None = None
    url: str | None = None
    link: bool
    link_error: str | None = None
    mode: str | None = None
    armed: bool | None = None
    position: dict[str, float] | None = None
    battery_pct: float | None = None
    job: dict[str, Any] | None = None
    #: Where it lands and charges (map metres): the vehicle's HOME_POSITION once heard.
    home: dict[str, float] | None = None
    #: Landed at home below the recharge level: charging to full before its next job.
    charging: bool | None = None
    #: Simulated seconds until it can start a flight (0: now; None: unknown).
    available_in_s: float | None = None


def _drone_docs(service: Service) -> list[Drone]:
    """Every drone's state, in ``d1``, ``d2``, … order (empty without a drone)."""
    return [Drone(**doc) for doc in drone_documents(service.shared)]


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


class _Caches:
    """One app's answer caches (a test process builds several apps: each keeps its own)."""

    def __init__(self) -> None:
        self.robots = _RobotJson()
        #: A page of decision summaries and the store's write count it was read at.
        self.decision_pages: dict[DecisionQuery, tuple[int, bytes]] = {}


def _caches(request: Request) -> _Caches:
    state = request.app.state
    caches = getattr(state, "read_caches", None)
    if caches is None:
        caches = state.read_caches = _Caches()
    return caches


router = APIRouter()


# Handlers that only read the service's memory (a lock held for microseconds) are
# ``async``: they run on the event loop, skipping the thread-pool hop that is most of a
# request's cost at hundreds of requests per second.  Those that query SQLite stay plain
# functions, run in the thread pool.
@router.get("/robots", response_model=Page[RobotSummary])
async def robots(
    request: Request,
    online: bool | None = None,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    offset: Annotated[int, Query(ge=0, le=10**9)] = 0,
) -> Response:
    """Robots in id order (``online`` filters by presence); ``/robots/{id}`` adds the plan."""
    service = _service(request)
    total, rows = service.robot_page(online, limit, offset)
    body = _caches(request).robots.page(service, total, rows)
    return Response(body, media_type="application/json")


@router.get("/robots/{robot_id}", responses={404: {"description": "unknown robot"}})
async def robot(request: Request, robot_id: RobotIdPath) -> Robot:
    service = _service(request)
    view = service.robot(robot_id)
    if view is None:
        raise HTTPException(404, f"unknown robot {robot_id!r}")
    return _robot(view, service.active())


@router.get("/robots/{robot_id}/voa", responses={404: {"description": "unknown robot"}})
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


@router.get("/robots/{robot_id}/events", responses={404: {"description": "unknown robot"}})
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


@router.get("/decisions", response_model=Page[DecisionSummary] | Page[Decision])
async def decisions(
    request: Request,
    robot: Annotated[str | None, Query(pattern=r"^[A-Za-z0-9_-]{1,64}$")] = None,
    status: DecisionStatus | None = None,
    kind: KindName | None = None,
    drone: Annotated[str | None, Query(pattern=r"^[A-Za-z0-9_-]{1,64}$")] = None,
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
        raise invalid(("query", "until"), "until must not be before since", until)

    query = DecisionQuery(
        robot_id=robot,
        status=status,
        kind=kind,
        drone_id=drone,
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
        decision_pages = _caches(request).decision_pages
        hit = decision_pages.get(query)
        if hit is not None and hit[0] == writes:
            body = hit[1]
        else:
            body = page()
            if len(decision_pages) >= 256:
                decision_pages.clear()
            decision_pages[query] = (writes, body)
    return Response(body, media_type="application/json")


@router.get(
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


@router.get("/drone")
def drone(request: Request) -> Drone:
    """The first drone (``d1``): link, mode, armed, position (map metres), battery, current
    job, home, charging.  Always 200; ``link`` is false when no drone is attached or it is
    not answering.  Every drone: ``/drones``."""
    docs = _drone_docs(_service(request))
    if not docs:
        return Drone(link=False, link_error="no drone attached (start with --mavlink)")
    return docs[0]


@router.get("/drones", response_model=Page[Drone])
def drones(
    request: Request,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    offset: Annotated[int, Query(ge=0, le=10**9)] = 0,
) -> Page[Drone]:
    """Every drone, in ``--mavlink`` order (``d1``, ``d2``, …); empty without one."""
    docs = _drone_docs(_service(request))
    return Page[Drone](items=docs[offset : offset + limit], total=len(docs))


@router.get("/drones/{drone_id}", responses={404: {"description": "unknown drone"}})
def drone_by_id(
    request: Request, drone_id: Annotated[str, Path(pattern=r"^[A-Za-z0-9_-]{1,64}$")]
) -> Drone:
    """One drone, as in ``/drones``."""
    for doc in _drone_docs(_service(request)):
        if doc.id == drone_id:
            return doc
    raise HTTPException(404, f"unknown drone {drone_id!r}")


@router.get("/metrics", response_class=PlainTextResponse)
def metrics(request: Request) -> Response:
    """Prometheus exposition: text format 0.0.4, or OpenMetrics when ``Accept`` asks."""
    encode, content_type = choose_encoder(request.headers.get("accept", ""))
    return Response(encode(request.app.state.metrics), media_type=content_type)
