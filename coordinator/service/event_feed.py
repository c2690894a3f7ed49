"""What the service's parts put on the live stream (``GET /events``, ``docs/events.md``).

The payloads have the shapes of the REST answers a client would otherwise poll: ``robot`` is a
``GET /robots`` entry with the ``change`` that caused it, ``voa`` is ``GET /robots/{id}/voa``,
``decision`` a ``GET /decisions`` summary, ``drone`` the ``GET /drone`` body.  Presence and
plan changes go out at once; beliefs and scores come far more often than a console can use
them, so each robot's are bounded to ``events_robot_hz`` (the latest always goes out: see
:meth:`~coordinator.service.events.EventHub.publish_keyed`).  Payloads held back by that
bound are built only if they are sent, from immutable snapshots taken when they came.

:class:`EventTicker` is the stream's own small thread: it sends those held payloads when due
and, with a drone attached, the drone's state whenever it changes (checked at 2 Hz).  At the
same 2 Hz its :class:`DroneTelemetry` puts each drone's status on the bus
(``<fleet>/drones/<id>``, :class:`~robots.wire.protocol.DroneMsg`); without a drone neither
does anything.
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
from robots.wire.protocol import BeliefMsg, DroneMsg, Kind, KindScores, VoaTableRef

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
        self.telemetry = DroneTelemetry(shared)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5)
        self.telemetry.close()

    def _run(self) -> None:
        hub = self.shared.events
        n = 0
        while not self._stop.wait(self.tick_s):
            try:
                hub.flush_due()
                n += 1
                if n % DRONE_EVERY == 0:
                    self.drone()
                    self.telemetry.publish()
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


def drone_documents(shared: Shared) -> list[dict[str, Any]]:
    """Each drone's status (the dispatcher's) with, once its state is known, ``home``,
    ``charging`` and ``available_in_s``: the documents of ``GET /drones``; empty without a
    drone."""
    from coordinator.service.flights import availability  # flights imports shared, shared us

    d = shared.dispatcher
    if d is None or not shared.flies_a_drone():
        return []
    statuses = getattr(d, "statuses", None)
    docs = statuses() if statuses is not None else [d.status()]  # type: ignore[attr-defined]
    views = {h.id: h for h in shared.helpers()}
    for doc in docs:
        view = views.get(doc.get("id", ""))
        if view is not None and view.state is not None:
            a = availability(view.state, shared.settings)
            hx, hy = view.state.home
            doc |= {
                "home": {"x": hx, "y": hy},
                "charging": a.charging,
                "available_in_s": None if view.busy is not None else a.from_s,
            }
    return docs


def drone_message(doc: dict[str, Any], stamp: float) -> DroneMsg:
    """The bus's message for one of :func:`drone_documents`, read at ``stamp`` (unix s)."""
    fields = ("id", "link", "mode", "armed", "position", "battery_pct", "job", "home", "charging")
    return DroneMsg.model_validate({name: doc.get(name) for name in fields} | {"stamp": stamp})


class DroneTelemetry:
    """Each drone's status on ``<fleet>/drones/<id>`` (:class:`DroneMsg`), whenever the
    ticker calls :meth:`publish` (2 Hz), over the service's session (``bus``, set by the
    service once it is open; nothing is sent before)."""

    def __init__(self, shared: Shared) -> None:
        self.shared = shared
        self.bus: Any = None
        self._publishers: dict[str, Any] = {}
        #: Messages put, and documents the bus message refused (logged once each).
        self.sent = 0
        self.refused = 0

    @property
    def has_session(self) -> bool:
        return self.bus is not None

    def publish(self) -> None:
        bus = self.bus
        if bus is None or self.shared.standby:  # the active coordinator flies the drones
            return
        docs = drone_documents(self.shared)
        if not docs:
            return
        from robots.wire.protocol import encode, encoding_of

        stamp = self.shared.clock()
        for doc in docs:
            try:
                msg = drone_message(doc, stamp)
            except ValueError as exc:  # pydantic's ValidationError is one
                self.refused += 1
                if self.refused == 1:
                    log.warning("drone telemetry: %s refused by voa.drone/1: %s", doc, exc)
                continue
            pub = self._publishers.get(msg.id)
            if pub is None:
                pub = bus.publisher(bus.keys.drone(msg.id), encoding_of(msg))
                self._publishers[msg.id] = pub
            pub.put(encode(msg))
            self.sent += 1

    def close(self) -> None:
        """Forget the publishers (the service's session undeclares them as it closes)."""
        self.bus = None
        self._publishers.clear()
