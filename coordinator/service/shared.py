"""What the service's parts share, and the contract of the dispatcher they hand decisions to.

The parts (``ingest``, ``pipeline``, ``decisions``, ``recorder``, ``outcomes``) run on
different threads — zenoh's callbacks, the VOA thread, the recorder thread, the dispatcher's
and the REST handlers — and meet in :class:`Shared`: the fleet's state, the latest scores,
the active decisions, all under one lock, each taken for microseconds to milliseconds.
"""

from __future__ import annotations

import hashlib
import threading
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

from coordinator.decide.scoring import Cov, RobotScores, helper_fix_cov
from coordinator.service.event_feed import decision_payload
from coordinator.service.events import EventHub
from coordinator.service.fleet import FleetState
from coordinator.service.records import decision_json
from coordinator.service.store import Decision, DecisionStatus, Store
from coordinator.settings import CoordinatorSettings
from drone.feasibility import DroneState
from robots.model.costmap import CostMap
from robots.wire.protocol import AssistMsg, BeliefMsg, LandmarksParams, PlanMsg, TruthMsg

#: ``report(decision_id, status, reason)``: a dispatcher's progress, from any thread.
StatusReport = Callable[[str, DecisionStatus, str], None]


class FleetLink(Protocol):
    """What a dispatcher needs from the fleet (the service's view of the bus)."""

    def belief_of(self, robot_id: str) -> BeliefMsg | None: ...

    def plan_of(self, robot_id: str) -> PlanMsg | None: ...

    def is_online(self, robot_id: str) -> bool: ...

    def truth_of(self, robot_id: str) -> TruthMsg | None:
        """The robot's latest reported truth (what a simulated helper measures)."""
        ...

    def send_assist(self, msg: AssistMsg) -> None: ...


@dataclass(frozen=True)
class HelperView:
    """One drone as deciding sees it: its id, the vehicle's real state (None: no link or
    position, or on its way home after an operator's RTL) and the decision it flies or has
    queued (None: free)."""

    id: str
    state: DroneState | None
    busy: Decision | None = None

    @property
    def free(self) -> DroneState | None:
        """Its state when it can take a job now."""
        return self.state if self.busy is None else None


class Dispatcher(Protocol):
    """Takes decisions to a helper.  The service calls, in this order: ``bind`` (once, with
    its view of the fleet), ``resume`` for each decision reloaded active after a restart,
    ``start``; then ``dispatch``/``cancel`` as it decides, ``return_home`` when an operator
    says so; ``close`` when it stops.
    ``has_drone``: the dispatcher flies a real vehicle, whose state ``helper_state()`` gives
    (None while it cannot take a job) and which then decides what is feasible; otherwise
    the configured helper (``VOA_HELPER_*``) does."""

    has_drone: bool

    def bind(self, fleet: FleetLink) -> None: ...

    def resume(self, decision: Decision, report: StatusReport) -> None: ...

    def start(self) -> None: ...

    def dispatch(self, decision: Decision, report: StatusReport) -> None: ...

    def cancel(self, decision_id: str, reason: str) -> None: ...

    def return_home(self, reason: str, drone_id: str | None = None) -> bool:
        """End whatever the helper (``drone_id``; None: every one) does — its jobs cancelled
        with ``reason`` — and bring it home now; False when there is no vehicle to send."""
        ...

    def helper_state(self) -> DroneState | None: ...

    def helpers(self) -> list[HelperView]:
        """Every drone, in ``d1``, ``d2``, … order (empty without a vehicle)."""
        ...

    def close(self) -> None: ...


class BaseDispatcher:
    """A :class:`Dispatcher` without a vehicle: subclasses give ``dispatch`` (and whatever
    else they need).  It takes no reloaded decision back: those stay as they were stored."""

    has_drone = False

    def bind(self, fleet: FleetLink) -> None:
        pass

    def resume(self, decision: Decision, report: StatusReport) -> None:
        pass

    def start(self) -> None:
        pass

    def dispatch(self, decision: Decision, report: StatusReport) -> None:
        raise NotImplementedError

    def cancel(self, decision_id: str, reason: str) -> None:
        pass

    def return_home(self, reason: str, drone_id: str | None = None) -> bool:
        return False

    def helper_state(self) -> DroneState | None:
        return None

    def helpers(self) -> list[HelperView]:
        return []

    def close(self) -> None:
        pass


@dataclass
class Shared:
    """The service's common state; ``lock`` guards ``fleet``, ``scores`` and ``active``."""

    settings: CoordinatorSettings
    store: Store
    cmap: CostMap
    fleet: FleetState
    clock: Callable[[], float]
    dispatcher: Dispatcher | None
    lock: threading.RLock = field(default_factory=threading.RLock)
    #: The latest scores of each robot (the VOA thread writes, deciding and REST read).
    scores: dict[str, RobotScores] = field(default_factory=dict)
    #: Decisions holding their robot (one per robot) and the helper.
    active: dict[str, Decision] = field(default_factory=dict)
    #: Wakes the VOA thread (new inputs, results back, shutting down).
    wake: threading.Event = field(default_factory=threading.Event)
    #: The bus's decision publisher, once the session is open.
    publisher: Any = None
    #: Decision messages published, by status.
    published: Counter[str] = field(default_factory=Counter)
    #: No new decision while paused (``POST /dispatch/pause``; kept in the store).
    paused: bool = False
    #: Another coordinator leads this fleet (a shared store): nothing is decided, written
    #: or flown here until it takes over (``coordinator/service/leadership.py``).
    standby: bool = False
    #: The version of the decision policy in force (``coordinator/service/policy.py``).
    policy_version: int = 0
    #: The live event stream (``GET /events``): every part publishes to it, from any thread.
    events: EventHub = field(init=False)
    #: The helper's fix covariance R_h in the map's frame (approx_localization, §12): what
    #: its VOA is computed with and what its assists carry.
    fix_cov: Cov = field(init=False)
    #: The landmarks the VOA uses (``--landmarks``), as decision records name them (None:
    #: none); set by the service at start-up.
    landmarks: LandmarksParams | None = None

    def __post_init__(self) -> None:
        self.events = EventHub(
            self.settings.events_ring, wake_interval_s=self.settings.events_wake_s
        )
        self.fix_cov = helper_fix_cov(self.settings, self.cmap)

    def helpers(self) -> list[HelperView]:
        """Every drone (empty without one)."""
        d = self.dispatcher
        return d.helpers() if d is not None and d.has_drone else []

    def free_drones(self) -> list[DroneState]:
        """The states of the drones that can take a job now: what scoring's feasibility sees
        (a candidate is open when one of them can serve it)."""
        return [s for s in (h.free for h in self.helpers()) if s is not None]

    def flies_a_drone(self) -> bool:
        return self.dispatcher is not None and self.dispatcher.has_drone

    def publish(self, d: Decision, record_json: bytes | None = None) -> None:
        """``d`` on the decisions key with its whole record: ``record_json`` as stored, or
        read back from the store (``Decision``s here carry the record's header only); and
        its summary on the live stream (``GET /events``), bus or not."""
        self.events.publish("decision", decision_payload(d))
        if self.publisher is None:
            return
        record = self.store.record_text(d.id) if record_json is None else record_json
        if record is None:  # cannot happen: a decision is published once stored
            return
        self.publisher.put(decision_json(d, record))
        self.published[d.status] += 1


def decision_id(
    robot_id: str, plan_id: str, kind: str, step: int, seq: int, epoch: float, request: str = ""
) -> str:
    """Deterministic: the same inputs name the same decision, so replays are no-ops.
    ``epoch`` (when the robot last came online or changed plan) separates a restarted robot
    process, whose seeded simulation repeats the very same (plan, seq, step) sequence.
    ``request`` names an operator's request (who and when), which is never the service's
    own choice for the same inputs."""
    text = f"{robot_id}|{plan_id}|{kind}|{step}|{seq}|{epoch:.6f}"
    if request:
        text += f"|{request}"
    return "d-" + hashlib.sha256(text.encode()).hexdigest()[:16]
