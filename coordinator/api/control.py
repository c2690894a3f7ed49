"""The control side of the REST API: cancel, pause and resume, requests, RTL, policy, audit.

Two routers: ``readers`` (viewer: the dispatch state, the policy, the audit trail) and
``writers`` (operator: every change).  The rules are the service's
(:mod:`coordinator.service.control`); here they become status codes: an unknown id is 404, a
malformed body 422, a change that is not possible now 409 (the body says why), and every
change is in ``GET /audit``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Annotated, TypeVar

from fastapi import APIRouter, Depends, HTTPException, Path, Query, Request
from fastapi.concurrency import run_in_threadpool
from pydantic import BaseModel, ConfigDict, Field

from coordinator.api.auth import Principal, require_operator
from coordinator.service.audit import AuditEvent, AuditQuery
from coordinator.service.control import Conflict, Control, DispatchState, NotFound
from coordinator.service.policy import Policy, VersionedPolicy
from coordinator.service.store import Decision, Page
from coordinator.settings import KindName

T = TypeVar("T")
RobotIdPath = Annotated[str, Path(pattern=r"^[A-Za-z0-9_-]{1,64}$")]
#: A drone's id (``d1``, ``d2``, …: ``--mavlink`` order).
DRONE_ID = r"^[A-Za-z0-9_-]{1,64}$"
Operator = Annotated[Principal, Depends(require_operator)]

_ERRORS: dict[int | str, dict[str, str]] = {
    404: {"description": "unknown decision or robot"},
    409: {"description": "not possible now: the detail says why; nothing was changed"},
}


class _Body(BaseModel):
    model_config = ConfigDict(extra="forbid")


class CancelBody(_Body):
    reason: Annotated[str, Field(min_length=1, max_length=500)]


class ReasonBody(_Body):
    reason: Annotated[str, Field(max_length=500)] = ""


class AssistBody(_Body):
    kind: KindName
    #: The plan step to assist at; left out: the best-scoring feasible step of that kind.
    step: Annotated[int | None, Field(ge=1)] = None
    #: The drone to fly it (``d1``, …); left out: the free drone that gets there soonest.
    drone: Annotated[str | None, Field(pattern=DRONE_ID)] = None


class Dispatch(BaseModel):
    paused: bool
    #: When it was last paused or resumed (unix s), by whom and why; None: never.
    since: float | None
    by: str | None
    reason: str


class RtlResult(BaseModel):
    #: The decision the RTL ended (cancelled), if one was active (the first, when several).
    decision: Decision | None
    #: Every decision it ended (several for ``POST /drones/rtl``).
    decisions: list[Decision] = []


def _rtl(ended: list[Decision]) -> RtlResult:
    return RtlResult(decision=ended[0] if ended else None, decisions=ended)


def _control(request: Request) -> Control:
    return request.app.state.service.control


def _dispatch(state: DispatchState) -> Dispatch:
    return Dispatch(paused=state.paused, since=state.since, by=state.by, reason=state.reason)


def _conflicts(call: Callable[[], T]) -> T:
    """Run ``call`` and turn the service's refusals into their status codes."""
    try:
        return call()
    except NotFound as exc:
        raise HTTPException(404, str(exc)) from None
    except Conflict as exc:
        raise HTTPException(409, str(exc)) from None


def active_only(request: Request) -> None:
    """A standby coordinator (another one leads the fleet on a shared store) serves reads
    only: a write answers 503 naming the active one, where the client should send it."""
    service = request.app.state.service
    if not service.standby:
        return
    leader = service.leadership.leader()
    where = f"{leader.name} at {leader.url}" if leader else "not known yet"
    raise HTTPException(
        503,
        f"this coordinator is a standby and takes no writes; the active one is {where}",
        headers={"Retry-After": "1", **({"X-VOA-Active": leader.url} if leader else {})},
    )


readers = APIRouter()
writers = APIRouter(
    responses={**_ERRORS, 503: {"description": "a standby: the detail names the active one"}},
    dependencies=[Depends(active_only)],
)


@readers.get("/dispatch")
def dispatch(request: Request) -> Dispatch:
    """Whether new decisions are on hold (``POST /dispatch/pause``)."""
    return _dispatch(_control(request).dispatch_state())


@readers.get("/policy")
def policy(request: Request) -> VersionedPolicy:
    """The decision policy in force and its version (each decision records the version)."""
    return _control(request).policy()


@readers.get("/audit")
def audit(
    request: Request,
    action: Annotated[str | None, Query(max_length=64)] = None,
    actor: Annotated[str | None, Query(max_length=128)] = None,
    target: Annotated[str | None, Query(max_length=128)] = None,
    since: Annotated[float | None, Query(allow_inf_nan=False, description="unix s")] = None,
    until: Annotated[float | None, Query(allow_inf_nan=False, description="unix s")] = None,
    limit: Annotated[int, Query(ge=1, le=1000)] = 50,
    offset: Annotated[int, Query(ge=0, le=10**9)] = 0,
) -> Page[AuditEvent]:
    """Every change made through the API, newest first (kept across restarts)."""
    query = AuditQuery(action, actor, target, since, until, limit, offset)
    return request.app.state.service.audit.page(query)


@writers.post("/decisions/{decision_id}/cancel")
def cancel(
    request: Request,
    decision_id: Annotated[str, Path(max_length=64)],
    body: CancelBody,
    who: Operator,
) -> Decision:
    """End an active decision ``cancelled`` (the drone drops the job and goes home unless
    another follows); who and why go into its history.  409 when it has already ended."""
    return _conflicts(lambda: _control(request).cancel(decision_id, body.reason, who.actor))


@writers.post("/dispatch/pause")
def pause(request: Request, who: Operator, body: ReasonBody | None = None) -> Dispatch:
    """No new decisions until resumed (the active one goes on unless cancelled); kept across
    restarts."""
    reason = "" if body is None else body.reason
    return _dispatch(_control(request).set_paused(True, who.actor, reason))


@writers.post("/dispatch/resume")
def resume(request: Request, who: Operator, body: ReasonBody | None = None) -> Dispatch:
    reason = "" if body is None else body.reason
    return _dispatch(_control(request).set_paused(False, who.actor, reason))


@writers.post("/robots/{robot_id}/assist", status_code=201)
async def assist(
    request: Request, robot_id: RobotIdPath, body: AssistBody, who: Operator
) -> Decision:
    """An operator's request for help: scored like any candidate (its VOA recorded), decided
    and flown like any decision, marked ``requested_by``.  409 when it cannot be done now:
    robot offline or past the step, the helper busy or out of reach, dispatch paused."""
    control = _control(request)
    # The VOA of the robot's belief is computed here (up to a few hundred ms on a fine map):
    # in the thread pool, not on the loop that serves every other request.
    return await run_in_threadpool(
        _conflicts,
        lambda: control.request_assist(robot_id, body.kind, body.step, who.actor, body.drone),
    )


@writers.post("/drone/rtl")
def rtl(request: Request, who: Operator, body: ReasonBody | None = None) -> RtlResult:
    """Abort whatever the first drone does and bring it home; its active decision ends
    cancelled.  409 without a drone."""
    reason = "" if body is None else body.reason
    return _rtl(_conflicts(lambda: _control(request).return_home(who.actor, reason)))


@writers.post("/drones/rtl")
def rtl_all(request: Request, who: Operator, body: ReasonBody | None = None) -> RtlResult:
    """Every drone home now; their active decisions end cancelled.  409 without a drone."""
    reason = "" if body is None else body.reason
    return _rtl(_conflicts(lambda: _control(request).return_home(who.actor, reason, every=True)))


@writers.post("/drones/{drone_id}/rtl", responses={404: {"description": "unknown drone"}})
def rtl_one(
    request: Request,
    drone_id: Annotated[str, Path(pattern=DRONE_ID)],
    who: Operator,
    body: ReasonBody | None = None,
) -> RtlResult:
    """That drone home now; its active decision ends cancelled (the others fly on)."""
    reason = "" if body is None else body.reason
    return _rtl(_conflicts(lambda: _control(request).return_home(who.actor, reason, drone_id)))


@writers.put("/policy")
def set_policy(request: Request, body: Policy, who: Operator) -> VersionedPolicy:
    """Replace the whole policy (every field, without ``version``): validated, stored as the
    next version and applied to the next decision."""
    return _control(request).set_policy(body, who.actor)
