"""What the service's parts put on the live stream (``GET /events``, ``docs/events.md``).

The payloads have the shapes of the REST answers a client would otherwise poll: ``robot`` is a
``GET /robots`` entry with the ``change`` that caused it, ``voa`` is ``GET /robots/{id}/voa``,
``decision`` a ``GET /decisions`` summary, ``drone`` the ``GET /drone`` body.  Presence and
plan changes go out at once; beliefs and scores come far more often than a console can use
them, so each robot's are bounded to ``events_robot_hz`` (the latest always goes out: see
:meth:`~coordinator.service.events.EventHub.publish_keyed`).  Payloads held back by that
bound are built only if they are sent, from immutable snapshots taken when they came.

:class:`EventTicker` is the stream's own small thread: it sends those held payloads when due
and, with a drone attached, the drone's state whenever it changes (checked at 2 Hz).
"""

from __future__ import annotations

import logging
import threading
from functools import partial
from typing import TYPE_CHECKING, Any, Literal

from pydantic import BaseModel

from coordinator.decide.scoring import RobotScores
from coordinator.service.events import EventHub, payload_json
from coordinator.service.fleet import RobotView
from coordinator.service.store import Decision, DecisionSummary
from robots.wire.protocol import BeliefMsg, Kind, KindScores, VoaTableRef

if TYPE_CHECKING:
    from coordinator.service.shared import Shared

log = logging.getLogger("voa.coordinator")

#: What changed in a ``robot`` event.
RobotChange = Literal["online", "offline", "plan", "belief"]
#: How often the ticker looks for due payloads and the drone's state.
TICK_S = 0.1
DRONE_EVERY = 5  # ticks: 2 Hz


def robot_payload(view: RobotView, change: RobotChange, active_id: str | None) -> dict[str, Any]:
    """A ``GET /robots`` entry (``coordinator/api/reads.py``'s ``RobotSummary``) and ``change``.
    A dict for orjson: half the cost of a model serialised by pydantic."""
    b, plan = view.belief, view.plan
    return {
        "robot_id": view.robot_id,
        "change": change,
        "online": view.online,
        "last_change": view.last_change,
        "last_seen": view.last_seen or None,
        "plan_id": plan.msg.plan_id if plan else None,
        "step": b.step if b else None,
        "progress": b.step / plan.plan.m if b and plan else None,
        "belief": b.model_dump(by_alias=True) if b else None,
        "active_decision": active_id,
    }


class VoaUpdate(BaseModel):
    """A robot's new scores: the body of ``GET /robots/{id}/voa``."""

    robot_id: str
    plan_id: str | None
    strategy: str
    computed_at: float | None
    belief: BeliefMsg | None
    kinds: dict[Kind, KindScores]
    table: VoaTableRef | None = None


def voa_payload(scores: RobotScores, strategy: str) -> VoaUpdate:
    # Built from validated parts: no second validation on the VOA thread.
    return VoaUpdate.model_construct(
        robot_id=scores.robot_id,
        plan_id=scores.plan_id,
        strategy=strategy,
        computed_at=scores.computed_at,
        belief=scores.belief,
        kinds=scores.kinds,
        table=scores.table,
    )


def decision_payload(d: Decision) -> DecisionSummary:
    """A ``GET /decisions`` entry: the decision without the bulk of its record."""
    return DecisionSummary.model_construct(
        id=d.id,
        robot_id=d.robot_id,
        kind=d.kind,
        step=d.step,
        status=d.status,
        created_at=d.created_at,
        updated_at=d.updated_at,
        choice=d.record.choice,
        outcome=d.record.outcome,
        history=d.history,
    )


def publish_robot(
    hub: EventHub,
    view: RobotView,
    change: RobotChange,
    active_id: str | None,
    interval_s: float,
) -> None:
    """A robot's change on the stream: beliefs bounded per robot, the rest at once (which
    also supersedes a belief held back: the event carries the latest belief)."""
    hub.publish_keyed(
        ("robot", view.robot_id),
        "robot",
        partial(robot_payload, view, change, active_id),
        interval_s,
        now=change != "belief",
    )


class EventTicker:
    """The stream's thread: held payloads when due, the drone's state when it changes."""

    def __init__(self, shared: Shared, tick_s: float = TICK_S) -> None:
        self.shared = shared
        self.tick_s = tick_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="voa-events", daemon=True)
        #: The last state sent of each drone (by id).
        self._drone_body: dict[str, bytes] = {}

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5)

    def _run(self) -> None:
        hub = self.shared.events
        n = 0
        while not self._stop.wait(self.tick_s):
            try:
                hub.flush_due()
                n += 1
                if n % DRONE_EVERY == 0:
                    self.drone()
            except Exception:  # a bad payload must not end the stream's thread
                log.exception("event stream tick failed")

    def drone(self) -> None:
        """Each drone's state (its ``id`` in it) that changed since the last one sent."""
        d = self.shared.dispatcher
        if d is None or not self.shared.flies_a_drone():
            return
        statuses = getattr(d, "statuses", None)
        docs = statuses() if statuses is not None else [d.status()]  # type: ignore[attr-defined]
        for doc in docs:
            body = payload_json(doc)
            key = str(doc.get("id", ""))
            if body != self._drone_body.get(key):
                self._drone_body[key] = body
                self.shared.events.publish_json("drone", body)
