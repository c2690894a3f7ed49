"""Ingest: the fleet's plans, beliefs and liveliness off the bus, into the shared state.

Zenoh's callback threads only validate (:class:`~coordinator.service.fleet.FleetState`),
update the state under the lock, tell the pipeline what changed and wake it; they never
compute VOA (a slow callback blocks zenoh's receive thread).  A robot whose liveliness
token goes away is offline at once and its active decision is cancelled (reason ``robot
offline``); after a router restart every token goes and comes back within ~1 s, so such a
restart cancels the decisions that were active (documented, accepted).
"""

from __future__ import annotations

import logging
import time
from typing import Any

from coordinator.service.decisions import Decisions
from coordinator.service.event_feed import RobotChange, publish_robot
from coordinator.service.fleet import EARLY_BELIEFS_MAX, MsgKind, RobotView
from coordinator.service.pipeline import VoaPipeline
from coordinator.service.shared import Shared
from coordinator.service.store import RobotEvent
from robots.wire.protocol import Keys

log = logging.getLogger("voa.coordinator")

#: A plan query is sent at most this often per robot (beliefs of an unknown robot trigger it).
PLAN_QUERY_INTERVAL_S = 1.0
#: Refusals of a belief whose plan may still be on its way (FleetState keeps the belief).
EARLY_REASONS = ("unknown_robot", "plan_mismatch")


class Ingest:
    """The bus callbacks; ``bus`` is set once the session is open."""

    def __init__(
        self, shared: Shared, keys: Keys, pipeline: VoaPipeline, decisions: Decisions
    ) -> None:
        self.shared, self.keys = shared, keys
        self.pipeline, self.decisions = pipeline, decisions
        self.bus: Any = None
        self._plan_asked: dict[str, float] = {}
        #: When a belief refused for want of its plan came, per robot, in case the plan follows.
        self._early_received: dict[str, float] = {}

    def on_sample(self, kind: MsgKind, sample: Any) -> None:
        received = time.perf_counter()
        key, payload = str(sample.key_expr), sample.payload.to_bytes()
        sh = self.shared
        now = sh.clock()
        change: RobotChange | None = None
        update: tuple[RobotView, RobotChange, str | None] | None = None
        with sh.lock:
            verdict = sh.fleet.ingest(kind, key, payload, now)
            rid = verdict.robot_id
            if verdict.accepted and rid is not None:
                view = sh.fleet.robot(rid)
                assert view is not None
                if verdict.new_plan or kind == "belief":
                    change = "plan" if verdict.new_plan else "belief"
                self.pipeline.changed(rid)
                if kind == "belief":
                    assert view.belief is not None
                    self.pipeline.belief(rid, view.belief.seq, received)
                if verdict.new_plan:
                    early = self._early_received.pop(rid, None)
                    recovered = None
                    if verdict.recovered_belief and early is not None:
                        assert view.belief is not None
                        recovered = (view.belief.seq, early)
                    self.pipeline.new_plan(rid, recovered)
                    assert view.plan is not None
                    plan_id = view.plan.msg.plan_id
                    held = sh.active.get(rid)
                    # A plan new to us may be the one a reloaded decision was made for.
                    if held is not None and held.record.plan_id != plan_id:
                        self.decisions.cancel(rid, "plan changed", now)
                if change is not None:  # after a cancel: what holds the robot now
                    holder = sh.active.get(rid)
                    update = (view, change, holder.id if holder is not None else None)
        if not verdict.accepted:
            if kind == "belief" and rid is not None and verdict.reason in EARLY_REASONS:
                with sh.lock:  # its plan may be just behind it (FleetState keeps it)
                    self._early_received.pop(rid, None)
                    self._early_received[rid] = received
                    if len(self._early_received) > EARLY_BELIEFS_MAX:
                        del self._early_received[next(iter(self._early_received))]
            log.warning("%s on %s rejected: %s (%s)", kind, key, verdict.reason, verdict.detail)
            if verdict.reason == "unknown_robot" and rid is not None:
                self.ask_plan_of(rid, now)
            return
        if update is not None:
            publish_robot(sh.events, *update, 1.0 / sh.settings.events_robot_hz)
        if verdict.new_plan and rid is not None:
            log.info("robot %s: plan %s", rid, plan_id)
            self._event(rid, "plan", now, {"plan_id": plan_id})
        sh.wake.set()

    def on_alive(self, sample: Any) -> None:
        import zenoh

        rid = self.keys.robot_of(str(sample.key_expr))
        if rid is None:
            return
        online = sample.kind == zenoh.SampleKind.PUT
        sh = self.shared
        now = sh.clock()
        with sh.lock:
            changed = sh.fleet.set_online(rid, online, now)
            known = sh.fleet.robot(rid)
            if not online:
                self.decisions.cancel(rid, "robot offline", now)
                self.pipeline.offline(rid)
            else:
                self.pipeline.changed(rid)
            held = sh.active.get(rid)
        if changed and known is not None:
            interval = 1.0 / sh.settings.events_robot_hz
            change: RobotChange = "online" if online else "offline"
            publish_robot(sh.events, known, change, held.id if held else None, interval)
        if changed:
            log.info("robot %s %s", rid, "online" if online else "offline")
            self._event(rid, "online" if online else "offline", now, {})
        if online and (known is None or known.plan is None):
            self.ask_plan_of(rid, now)
        sh.wake.set()

    def ask_plan_of(self, rid: str, now: float) -> None:
        with self.shared.lock:
            if now - self._plan_asked.get(rid, -1e9) < PLAN_QUERY_INTERVAL_S:
                return
            self._plan_asked[rid] = now
        self.ask_plans(self.keys.plan(rid))

    def ask_plans(self, selector: str) -> None:
        def on_reply(reply: Any) -> None:
            if reply.ok is not None:
                self.on_sample("plan", reply.ok)

        if self.bus is not None:
            self.bus.session.get(selector, on_reply, timeout=2.0)

    def _event(self, rid: str, event: str, now: float, detail: dict[str, Any]) -> None:
        """Record a robot event once, across restarts too: a plan by its id (a restarted
        coordinator sees the robot's plan again), a presence only when it changes what the
        store last said (a restarted coordinator sees every robot come online again)."""
        store = self.shared.store
        if self.shared.standby:  # the active coordinator records them; this one catches up
            return  # on what it saw when it takes over (settle_presence)
        if event == "plan":
            eid = f"{rid}:plan:{detail['plan_id']}"
        else:
            if store.last_presence(rid) == event:
                return
            eid = f"{rid}:{event}:{int(now * 1e9)}"
        store.add_event(
            RobotEvent(id=eid, robot_id=rid, event=event, at=now, detail=detail)  # type: ignore[arg-type]
        )

    def settle_presence(self) -> None:
        """After a restart, once the liveliness history has come in: a robot the store last
        saw online that is not online now left while the coordinator was down; and, after
        a standby took over, one online now that the store last saw offline came back
        while nobody recorded it."""
        sh = self.shared
        now = sh.clock()
        last_online = set(sh.store.robots_last_online())
        with sh.lock:
            online_now = {rid for rid in sh.fleet.robot_ids() if sh.fleet.is_online(rid)}
        for rid in sorted(last_online - online_now):
            self._event(rid, "offline", now, {"seen": "after a coordinator restart"})
        for rid in sorted(online_now - last_online):
            self._event(rid, "online", now, {"seen": "when this coordinator took over"})
