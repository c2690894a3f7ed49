"""Deciding: choose over the fleet's latest scores (spec §10), and keep each decision's
status as the dispatcher and the fleet move it on.

A decision is *active* while its status is in ``store.ACTIVE`` and its robot is online on
the decision's plan.  An active decision holds its robot (one decision per robot) and the
helper (one helper).  Without a dispatcher a decision ends ``proposed``; it stops being
active when the robot passes the step.  With one, the dispatcher ends it (completed,
failed or cancelled).  After a restart the decisions reloaded active go back to the
dispatcher before any new one, and those whose robot never comes back are let go.
"""

from __future__ import annotations

import hashlib
import logging
import os
import queue
import time
from pathlib import Path
from typing import TYPE_CHECKING

from coordinator.decide.normalise import Scored, choose
from coordinator.decide.planner import PlanResult, plan
from coordinator.decide.scoring import Cov, best_candidate
from coordinator.service.flights import (
    first_visits,
    flight_params,
    planner_candidates,
    planner_drone,
)
from coordinator.service.outcomes import Outcomes
from coordinator.service.shared import HelperView, Shared, decision_id
from coordinator.service.store import (
    ACTIVE,
    Decision,
    DecisionStatus,
    StatusChange,
    TransitionError,
)
from coordinator.settings import CoordinatorSettings
from robots.wire.protocol import (
    MAX_RECORDED_LANDMARKS,
    Choice,
    DecisionRecord,
    FlightPlanParams,
    HelperParams,
    LandmarksParams,
    ModelParams,
    SensingMsg,
)

if TYPE_CHECKING:
    from robots.model.sensing import Landmarks

log = logging.getLogger("voa.coordinator")

#: After a restart, reloaded decisions of robots not seen online within this time are dropped.
RELOAD_GRACE_S = 3.0
#: A plan that sent no drone is tried again after this long (sooner when one is sent).
PLAN_RETRY_S = 0.25

#: (robot, record fragment, current step) of each robot a decision considered.
Inputs = list[tuple[str, bytes, int]]


def landmarks_params(landmarks: Landmarks, path: str | None = None) -> LandmarksParams:
    """What a decision record says of the landmarks the VOA uses (§11): the file ``path`` they
    were loaded from (made absolute) and the SHA-256 of its bytes (read now: at start-up,
    just after the landmarks were loaded from it), their count, the fleet's sensing and, for
    at most ``MAX_RECORDED_LANDMARKS`` of them, their positions — in the map's own frame, as
    ``landmarks`` holds them.  ``path`` None: landmarks given in process, without a file."""
    sensing = None
    if landmarks.sensing is not None:
        (a, b), (c, d) = landmarks.sensing.cov.tolist()
        sensing = SensingMsg(range=landmarks.sensing.range, cov=((a, b), (c, d)))
    points = landmarks.points
    return LandmarksParams(
        path=os.path.abspath(path) if path else None,
        sha256=hashlib.sha256(Path(path).read_bytes()).hexdigest() if path else None,
        count=len(points),
        sensing=sensing,
        points=(
            tuple((x, y) for x, y in points.tolist())
            if len(points) <= MAX_RECORDED_LANDMARKS
            else None
        ),
    )


def decision_record(
    settings: CoordinatorSettings,
    map_version: str,
    plan_id: str,
    choice: Scored,
    policy_version: int | None = None,
    requested_by: str | None = None,
    fix_cov: Cov | None = None,
    landmarks: LandmarksParams | None = None,
    drone_id: str | None = None,
    flight: FlightPlanParams | None = None,
) -> DecisionRecord:
    """The record of ``choice`` (on the robot's plan ``plan_id``) under ``settings`` (policy
    ``policy_version``) on the map of ``map_version``, without the robots considered (the
    recorder splices them in).  ``fix_cov`` (R_h in the map's frame, ``Shared.fix_cov``) is
    written when approx_localization is among the kinds, ``landmarks`` when there are some:
    a record with neither is written as before they existed; ``drone_id`` and ``flight``
    (the plan it belongs to, §13) when a drone flies it."""
    s = settings
    return DecisionRecord(
        plan_id=plan_id,
        strategy=s.normalisation,
        threshold=s.threshold,
        map=s.map,
        map_version=map_version,
        model=ModelParams(
            kinds=s.kinds,
            localization_method=s.localization_method,
            max_candidates=s.max_candidates,
            helper=HelperParams(home=s.helper_home, speed=s.helper_speed, range=s.helper_range),
            fix_cov=fix_cov if "approx_localization" in s.kinds else None,
            landmarks=landmarks,
        ),
        choice=Choice(
            robot_id=choice.robot_id,
            kind=choice.kind,
            step=choice.step,
            voa=choice.voa,
            score=choice.score,
        ),
        policy_version=policy_version,
        requested_by=requested_by,
        drone_id=drone_id,
        flight=flight,
    )


class Decisions:
    """Chooses (on the VOA thread), moves statuses on (any thread), cancels."""

    def __init__(self, shared: Shared, outcomes: Outcomes) -> None:
        self.shared = shared
        self.outcomes = outcomes
        #: Chosen decisions for the recorder thread, in order (None: stop).
        self.to_record: queue.Queue[tuple[Decision, Inputs] | None] = queue.Queue()
        #: Decisions chosen but not stored yet → (reason, by) of a cancellation that reached
        #: them meanwhile (None: none did); under the lock.
        self.unrecorded: dict[str, tuple[str, str] | None] = {}
        #: Decisions reloaded active at start-up, and when that was.
        self.reloaded: set[str] = set()
        self.started = 0.0
        #: Status changes the lifecycle does not allow, refused (``store.TRANSITIONS``).
        self.refused_transitions = 0
        #: Robots decided before from their belief of this seq (left out until a new one).
        self._spent: dict[str, int] = {}
        #: When (monotonic) the planner last ran without a flight to send, to try again
        #: at most every ``PLAN_RETRY_S`` while nothing changes that much.
        self._idle_plan_at = -1e9
        #: The latest plan's figures (``/metrics``, ``/drones``): solver, objective, greedy.
        self.last_plan: PlanResult | None = None
        self.plans = 0

    def reload(self) -> list[Decision]:
        """Take back the decisions stored active (at start-up, before anything else)."""
        sh = self.shared
        self.started = sh.clock()
        reloaded = sh.store.active_decisions()
        for d in reloaded:
            sh.active[d.robot_id] = d
            self.reloaded.add(d.id)
        if reloaded:
            log.info("reloaded %d active decision(s) from the store", len(reloaded))
        return reloaded

    def cancel(self, rid: str, reason: str, now: float, by: str = "") -> None:
        """Cancel ``rid``'s active decision (caller holds the lock); ``by``: who asked."""
        sh = self.shared
        d = sh.active.pop(rid, None)
        if d is None:
            return
        if d.id in self.unrecorded:  # not stored yet: the recorder cancels it once it is
            self.unrecorded[d.id] = (reason, by)
            return
        self.set_status(d.id, "cancelled", reason, now, by)
        if sh.dispatcher is not None:
            sh.dispatcher.cancel(d.id, reason)

    def report(self, decision_id: str, status: DecisionStatus, reason: str = "") -> None:
        """Status from the dispatcher (any thread).  A decision that has ended stays ended: a
        late report (e.g. after the service cancelled it) changes nothing."""
        sh = self.shared
        with sh.lock:
            known = sh.store.get_decision(decision_id)
            if known is None or known.status not in ACTIVE:
                return
            if status == known.status:  # e.g. resumed after a restart: said in the history
                if reason:
                    noted, changed = sh.store.add_note(decision_id, sh.clock(), reason)
                    if noted is not None and changed:
                        log.info("decision %s %s (%s)", decision_id, status, reason)
                        sh.publish(noted)
                return
            d = self.set_status(decision_id, status, reason, sh.clock())
            if d is not None and status == "completed":
                d = self.outcomes.completed(d)
            if d is not None and d.status not in ACTIVE:
                current = sh.active.get(d.robot_id)
                if current is not None and current.id == d.id:
                    del sh.active[d.robot_id]

    def set_status(
        self, did: str, status: DecisionStatus, reason: str, now: float, by: str = ""
    ) -> Decision | None:
        """Store and publish a status change; a change the lifecycle refuses is logged and
        counted (a confused report must not end the reporting thread)."""
        sh = self.shared
        try:
            d, changed = sh.store.set_status(did, status, now, reason, by)
        except TransitionError as exc:
            self.refused_transitions += 1
            log.warning("%s (%s): refused", exc, reason or "-")
            return None
        if d is not None and changed:
            log.info("decision %s %s (%s)", did, status, reason or "-")
            sh.publish(d)
        return d

    def _refresh_active(self, now: float) -> None:
        """Forget active decisions that no longer hold their robot (caller holds the lock)."""
        sh = self.shared
        for rid, d in list(sh.active.items()):
            view = sh.fleet.robot(rid)
            plan_id = d.record.plan_id
            if view is not None and view.online and view.belief is not None:
                if view.belief.plan_id != plan_id:
                    self.cancel(rid, "plan changed", now)
                elif view.belief.step >= d.step and sh.dispatcher is None:
                    del sh.active[rid]
                    log.info("decision %s: robot %s reached step %d", d.id, rid, d.step)
            elif (
                d.id in self.reloaded
                and (view is None or not view.online)
                and now - self.started > RELOAD_GRACE_S
            ):
                # Its robot never came back after our restart: nothing holds it any more.  (One
                # that is back but has not sent a belief yet still holds it.)
                del sh.active[rid]

    def decide(self, now: float) -> Decision | None:
        """Choose over the fleet's latest scores (spec §10); the recorder thread records it.
        With drones the flight planner chooses (:meth:`plan_flights`, §13).

        Only choosing happens here, under the lock: with a thousand robots the record (every
        robot considered, about a megabyte), its fsync and its publication take tens of
        milliseconds, which would hold up the VOA of every belief behind them.  The decision
        holds its robot and the helper from now on; it is stored before it is published or
        dispatched (:mod:`coordinator.service.recorder`)."""
        sh = self.shared
        if sh.flies_a_drone():
            made = self.plan_flights(now)
            return made[0] if made else None
        s = sh.settings
        with sh.lock:
            self._refresh_active(now)
            if len(sh.active) >= 1 or sh.paused:  # the one helper is taken, or on hold
                return None
            inputs: Inputs = []
            candidates: list[Scored] = []
            fleet = sh.fleet
            for rid, scores in sh.scores.items():
                belief = fleet.belief_of(rid)
                if belief is None or not fleet.is_online(rid):
                    continue
                if rid in sh.active or belief.correcting or belief.plan_id != scores.plan_id:
                    continue
                best = best_candidate(scores, belief.step, s.threshold)
                if best is not None:
                    candidates.append(best)
                inputs.append((rid, scores.fragment, belief.step))
            # A robot decided before from these very inputs (its decision since cancelled or
            # failed: its belief has not moved on) would be decided the same way again, and
            # the replay dropped — over and over, while the next best robot waits.  It is left
            # out until it sends a new belief.
            spent: set[str] = set()
            while True:
                choice = choose(candidates, s.threshold, set(sh.active) | spent, 1)
                if choice is None:
                    return None
                chosen = sh.scores[choice.robot_id]
                seq = chosen.belief.seq
                epoch = fleet.robot(choice.robot_id).last_change  # type: ignore[union-attr]
                did = decision_id(
                    choice.robot_id, chosen.plan_id, choice.kind, choice.step, seq, epoch
                )
                if not sh.store.has_decision(did):
                    break
                spent.add(choice.robot_id)
            d = self.hold(did, choice, self.record_of(chosen.plan_id, choice), now, "")
        self.to_record.put((d, inputs))
        return d

    def plan_flights(self, now: float) -> list[Decision]:
        """Plan every drone's flight over the fleet's latest scores (§13) and decide the first
        assist of each flight whose drone can go now; the recorder records them.

        The inputs are gathered under the lock, the planner runs outside it (up to
        ``planner_budget_s``: ingest and REST go on meanwhile), and each chosen assist is
        checked again under the lock before it holds its robot and its drone."""
        sh = self.shared
        s = sh.settings
        helpers = sh.helpers()
        with sh.lock:
            self._refresh_active(now)
            if sh.paused or not helpers:
                return []
            first = helpers[0].id
            held = {d.drone_id or first: d for d in sh.active.values()}
            drones, sendable = [], {}
            for h in helpers:
                if h.busy is None and h.id in held:  # chosen, not handed over yet
                    h = HelperView(h.id, h.state, held[h.id])
                job_robot = None if h.busy is None else sh.fleet.robot(h.busy.robot_id)
                planned = planner_drone(h, s, job_robot)
                if planned is not None:
                    drones.append(planned[0])
                    sendable[h.id] = planned[1] and h.id not in held
            if not any(sendable.values()):
                return []
            if time.monotonic() - self._idle_plan_at < PLAN_RETRY_S:
                return []
            inputs: Inputs = []
            entries = []
            fleet = sh.fleet
            for rid, scores in sh.scores.items():
                view = fleet.robot(rid)
                if view is None or not view.online or view.belief is None or view.plan is None:
                    continue
                belief = view.belief
                if rid in sh.active or belief.correcting or belief.plan_id != scores.plan_id:
                    continue
                if self._spent.get(rid) == belief.seq:
                    continue
                entries.append((scores, view))
                inputs.append((rid, scores.fragment, belief.step))
            candidates = planner_candidates(entries, s.threshold)
        result = plan(
            drones,
            candidates,
            s.threshold,
            max_assists=s.flight_assists,
            time_budget_s=s.planner_budget_s,
        )
        made: list[Decision] = []
        with sh.lock:
            self.last_plan, self.plans = result, self.plans + 1
            busy = {d.drone_id or first for d in sh.active.values()}
            for flight, choice in first_visits(result, sendable):
                rid = choice.robot_id
                chosen = sh.scores.get(rid)
                view = sh.fleet.robot(rid)
                if (
                    flight.drone_id in busy
                    or rid in sh.active
                    or sh.paused
                    or chosen is None
                    or view is None
                    or view.belief is None
                    or view.belief.plan_id != chosen.plan_id
                    or view.belief.step >= choice.step
                ):
                    continue  # moved on while we planned: the next plan sees it
                seq = chosen.belief.seq
                did = decision_id(
                    rid, chosen.plan_id, choice.kind, choice.step, seq, view.last_change
                )
                if sh.store.has_decision(did):  # decided before from these very inputs
                    self._spent[rid] = seq
                    continue
                record = self.record_of(
                    chosen.plan_id,
                    choice,
                    drone_id=flight.drone_id,
                    flight=flight_params(result, flight, len(drones)),
                )
                made.append(self.hold(did, choice, record, now, ""))
                busy.add(flight.drone_id)
            self._idle_plan_at = -1e9 if made else time.monotonic()
            for rid in [r for r, seq in self._spent.items() if sh.fleet.belief_of(r) is None]:
                del self._spent[rid]
        for d in made:
            self.to_record.put((d, inputs))
        return made

    def record_of(
        self,
        plan_id: str,
        choice: Scored,
        requested_by: str | None = None,
        drone_id: str | None = None,
        flight: FlightPlanParams | None = None,
        settings: CoordinatorSettings | None = None,
    ) -> DecisionRecord:
        """The record of ``choice`` on ``plan_id`` under the policy in force (``settings``:
        the one a request was scored under) with the map, R_h and landmarks the VOA used
        (caller holds the lock)."""
        sh = self.shared
        return decision_record(
            settings or sh.settings,
            sh.cmap.version,
            plan_id,
            choice,
            sh.policy_version or None,
            requested_by,
            fix_cov=sh.fix_cov,
            landmarks=sh.landmarks,
            drone_id=drone_id,
            flight=flight,
        )

    def hold(
        self, did: str, choice: Scored, record: DecisionRecord, now: float, by: str
    ) -> Decision:
        """A new ``proposed`` decision holding its robot and the helper from now on, until the
        recorder stores it (caller holds the lock and queues it for the recorder)."""
        d = Decision(
            id=did,
            robot_id=choice.robot_id,
            kind=choice.kind,
            step=choice.step,
            status="proposed",
            created_at=now,
            updated_at=now,
            record=record,
            history=[StatusChange(status="proposed", at=now, reason="", by=by)],
        )
        self.shared.active[d.robot_id] = d
        self.unrecorded[d.id] = None
        return d
