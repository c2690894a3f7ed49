"""Operating the running fleet: cancel a decision, pause and resume dispatch, ask for help for
a robot, bring the drone home, change the decision policy — each one audited.

These are the service's own rules, whoever calls them (the REST API is one caller): what is
allowed when, what it changes, what the audit trail says.  A request that cannot be done
raises :class:`NotFound` (unknown id) or :class:`Conflict` (not now: ended, paused, busy,
offline, infeasible), with a message for the operator; nothing is changed then.  The paused
flag and the policy are kept in the store, so a restart resumes them.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass
from typing import Any

from coordinator.decide.normalise import Scored
from coordinator.decide.scoring import compute_table, intercept_at, intercepts_of, score_table
from coordinator.service.audit import AuditLog
from coordinator.service.decisions import Decisions
from coordinator.service.flights import sendable_helpers, serving_drone
from coordinator.service.pipeline import VoaPipeline, fragment_of, job_of
from coordinator.service.policy import (
    Policy,
    PolicyVersions,
    VersionedPolicy,
    applied,
    policy_of,
)
from coordinator.service.shared import HelperView, Shared, decision_id
from coordinator.service.store import ACTIVE, Decision
from robots.wire.protocol import Kind

log = logging.getLogger("voa.coordinator")

_PAUSED_KEY = "dispatch"


class NotFound(LookupError):
    """No such decision or robot."""


class Conflict(RuntimeError):
    """Not possible now (the message says why); nothing was changed."""


@dataclass(frozen=True)
class DispatchState:
    paused: bool
    #: When it was last paused or resumed, by whom and why (None: never).
    since: float | None = None
    by: str | None = None
    reason: str = ""


class Control:
    """The operator's levers; ``load()`` once at start-up, before decisions are taken."""

    def __init__(
        self, shared: Shared, decisions: Decisions, pipeline: VoaPipeline, audit: AuditLog
    ) -> None:
        self.shared, self.decisions, self.pipeline, self.audit = shared, decisions, pipeline, audit
        self.policies = PolicyVersions(shared.store)
        self._dispatch = DispatchState(paused=False)
        self._policy: VersionedPolicy | None = None

    def load(self) -> None:
        """Resume the stored paused flag and policy.  The policy in force is the latest one an
        operator set (``PUT /policy``) — it wins over the start-up options, with a log line
        saying so; until an operator sets one, the start-up options are the policy (stored as
        a new version, by ``settings``, whenever they differ from the latest)."""
        sh = self.shared
        self._dispatch = self._stored_dispatch()
        stored = self.policies.latest()
        started = policy_of(sh.settings)
        if stored is None or (stored.actor == "settings" and stored.policy() != started):
            stored = self.policies.add(started, "settings", sh.clock())
        elif stored.policy() != started:
            log.info(
                "policy version %d (set by %s) replaces the start-up options' policy",
                stored.version,
                stored.actor,
            )
        with sh.lock:
            sh.paused = self._dispatch.paused
            sh.settings = applied(sh.settings, stored)
            sh.policy_version = stored.version
            self._policy = stored
        if self._dispatch.paused:
            log.info("dispatch is paused (since %s by %s)", self._dispatch.since, self._dispatch.by)

    # --- dispatch ------------------------------------------------------------------------------

    def _stored_dispatch(self) -> DispatchState:
        with self.shared.store.reading() as db:
            row = db.execute("SELECT value FROM control WHERE key = ?", (_PAUSED_KEY,)).fetchone()
        return DispatchState(paused=False) if row is None else DispatchState(**json.loads(row[0]))

    def dispatch_state(self) -> DispatchState:
        """Paused or not; a standby reads what the active coordinator last stored."""
        return self._stored_dispatch() if self.shared.standby else self._dispatch

    def set_paused(self, paused: bool, actor: str, reason: str = "") -> DispatchState:
        """Pause (no new decision; the active one goes on) or resume; idempotent, but each
        call is audited."""
        sh = self.shared
        now = sh.clock()
        state = DispatchState(paused=paused, since=now, by=actor, reason=reason)
        with sh.store.transaction() as db:
            db.execute(
                "INSERT INTO control (key, value) VALUES (?, ?) "
                "ON CONFLICT (key) DO UPDATE SET value = excluded.value",
                (_PAUSED_KEY, json.dumps(state.__dict__)),
            )
        with sh.lock:
            sh.paused = paused
            self._dispatch = state
        sh.wake.set()
        self.audit.record(
            actor, "dispatch.pause" if paused else "dispatch.resume", "dispatch", reason=reason
        )
        return state

    # --- decisions -----------------------------------------------------------------------------

    def cancel(self, decision_id: str, reason: str, actor: str) -> Decision:
        """End an active decision ``cancelled``: the drone drops the job (and returns home
        unless another follows); who and why go into its history."""
        sh = self.shared
        with sh.lock:
            d = sh.store.get_decision(decision_id)
            if d is None:
                raise NotFound(f"unknown decision {decision_id!r}")
            if d.status not in ACTIVE:
                raise Conflict(f"decision {decision_id} has already ended ({d.status})")
            held = sh.active.get(d.robot_id)
            if held is not None and held.id == d.id:
                self.decisions.cancel(d.robot_id, reason, sh.clock(), actor)
            else:  # active in the store but holding nothing (e.g. let go after a restart)
                self.decisions.set_status(d.id, "cancelled", reason, sh.clock(), actor)
                if sh.dispatcher is not None:
                    sh.dispatcher.cancel(d.id, reason)
        self.audit.record(actor, "decision.cancel", decision_id, reason=reason, robot=d.robot_id)
        return sh.store.get_decision(decision_id) or d

    def request_assist(
        self, robot_id: str, kind: Kind, step: int | None, actor: str, drone: str | None = None
    ) -> Decision:
        """An operator's request for ``kind`` at ``step`` (None: the best-scoring feasible step
        of that kind) for ``robot_id``: scored like any candidate — the VOA of the robot's
        belief now, normalised by the policy — then decided, recorded (``requested_by``) and
        flown like any other decision.  The threshold does not apply: the operator chose.
        With drones it is flown by ``drone`` (an id), or else by the free drone that gets
        there soonest."""
        sh = self.shared
        view = self._requestable(robot_id, kind)
        settings = sh.settings
        assert view.plan is not None and view.belief is not None
        plan, b = view.plan, view.belief
        free = self._free_helpers(drone)
        states = [h.free for h in free if h.free is not None] if sh.flies_a_drone() else None
        if step is not None:
            found = intercept_at(settings, plan.plan, b.step, plan.msg.speed, states, step)
            if isinstance(found, str):
                raise Conflict(found)
            picks = [found]
        else:
            picks = intercepts_of(settings, plan.plan, b.step, plan.msg.speed, states)
            if not picks:
                raise Conflict(f"no step of robot {robot_id}'s plan ahead is feasible now")
        job = job_of(view, [i.step for i in picks], settings, sh.fix_cov)
        assert job is not None
        t0 = time.perf_counter()
        result = compute_table(settings, sh.cmap, job)
        if result.table is None:
            raise Conflict(f"VOA of robot {robot_id} failed: {result.error}")
        kinds = score_table(settings, result.table, plan.plan, b.step, picks)
        candidates = kinds[kind].candidates
        best = max(
            candidates,
            key=lambda c: (c.score if c.score is not None else c.voa, -c.step),
        )
        choice = Scored(robot_id, kind, best.step, best.voa, best.score)
        flier = serving_drone(free, view, best.step, settings) if sh.flies_a_drone() else None
        described = result.table.describe()
        fragment = fragment_of(view, kinds, described)
        now = sh.clock()
        with sh.lock:
            self._check_free(robot_id)
            current = sh.fleet.belief_of(robot_id)
            if current is None or current.plan_id != b.plan_id or current.step >= best.step:
                raise Conflict(f"robot {robot_id} moved past step {best.step} meanwhile")
            did = decision_id(
                robot_id, b.plan_id, kind, best.step, b.seq, view.last_change, f"{actor}|{now}"
            )
            record = self.decisions.record_of(
                b.plan_id, choice, actor, drone_id=flier, settings=settings
            )
            if flier is not None and flier not in {h.id for h in self._free_helpers(flier)}:
                raise Conflict(f"drone {flier} took another job meanwhile")
            d = self.decisions.hold(did, choice, record, now, actor)
        self.decisions.to_record.put((d, [(robot_id, fragment, b.step)]))
        self.audit.record(
            actor,
            "robot.assist",
            robot_id,
            kind=kind,
            step=best.step,
            asked_step=step,
            voa=best.voa,
            score=best.score,
            decision=did,
            seconds=round(time.perf_counter() - t0, 4),
        )
        return d

    def _requestable(self, robot_id: str, kind: Kind) -> Any:
        sh = self.shared
        with sh.lock:
            view = sh.fleet.robot(robot_id)
            if view is None:
                raise NotFound(f"unknown robot {robot_id!r}")
            if kind not in sh.settings.kinds:
                raise Conflict(
                    f"{kind} is not among the policy's kinds ({', '.join(sh.settings.kinds)})"
                )
            if not view.online:
                raise Conflict(f"robot {robot_id} is offline")
            if view.plan is None or view.belief is None:
                raise Conflict(f"robot {robot_id} has no plan or belief yet")
            if view.belief.plan_id != view.plan.msg.plan_id:
                raise Conflict(f"robot {robot_id}'s belief is not on its current plan yet")
            if view.belief.correcting:
                raise Conflict(f"robot {robot_id} is still correcting after an assist")
            self._check_free(robot_id)
            return view

    def _check_free(self, robot_id: str) -> None:
        """Caller holds the lock."""
        sh = self.shared
        if sh.paused:
            raise Conflict("dispatch is paused (POST /dispatch/resume)")
        mine = sh.active.get(robot_id)
        if mine is not None:
            raise Conflict(
                f"robot {robot_id} is being assisted: decision {mine.id} ({mine.status})"
            )
        if sh.flies_a_drone():
            return  # which drone is free is the request's own question (_free_helpers)
        for rid, d in sh.active.items():
            raise Conflict(f"the helper is busy: decision {d.id} ({d.status}) for robot {rid}")

    def _free_helpers(self, drone: str | None) -> list[HelperView]:
        """The drones that can take a job now (all of them, or ``drone`` only); Conflict when
        none can, NotFound for an unknown ``drone``.  Without a vehicle: none (the configured
        helper serves)."""
        sh = self.shared
        helpers = sh.helpers()
        if not sh.flies_a_drone():
            if drone is not None:
                raise Conflict("no drone attached (start the coordinator with --mavlink)")
            return []
        ids = [h.id for h in helpers]
        if drone is not None and drone not in ids:
            raise NotFound(f"unknown drone {drone!r} (drones: {', '.join(ids)})")
        with sh.lock:
            held = [d.drone_id or ids[0] for d in sh.active.values()]
        free = sendable_helpers(helpers, held)
        if drone is not None:
            free = [h for h in free if h.id == drone]
            if not free:
                raise Conflict(
                    f"drone {drone} cannot take a job now (no link, no position, or busy)"
                )
        if not free:
            raise Conflict("no drone can take a job now (no link, no position, or all busy)")
        return free

    # --- the drone -----------------------------------------------------------------------------

    def return_home(
        self, actor: str, reason: str = "", drone: str | None = None, every: bool = False
    ) -> list[Decision]:
        """Abort what a drone does — the first one, ``drone``, or with ``every`` all of them —
        and bring it home; its active decision ends cancelled.  The decisions it ended."""
        sh = self.shared
        why = f"drone sent home{': ' + reason if reason else ''}"
        helpers = sh.helpers()
        if sh.dispatcher is None or not sh.flies_a_drone():
            raise Conflict("no drone attached (start the coordinator with --mavlink)")
        ids = [h.id for h in helpers]
        if drone is not None and drone not in ids:
            raise NotFound(f"unknown drone {drone!r} (drones: {', '.join(ids)})")
        targets = ids if every else [drone or ids[0]]
        for t in targets:
            sh.dispatcher.return_home(why, t)
        with sh.lock:
            ended = [d for d in sh.active.values() if (d.drone_id or ids[0]) in targets]
            for d in ended:
                self.decisions.cancel(d.robot_id, why, sh.clock(), actor)
        self.audit.record(
            actor,
            "drone.rtl",
            "drones" if every else targets[0],
            reason=reason,
            decisions=[d.id for d in ended],
        )
        out = [sh.store.get_decision(d.id) for d in ended]
        return [d for d in out if d is not None]

    # --- policy --------------------------------------------------------------------------------

    def policy(self) -> VersionedPolicy:
        """The policy in force; a standby reads the latest version stored (its start-up
        options' policy, version 0, before any was)."""
        if self.shared.standby:
            stored = self.policies.latest()
            if stored is not None:
                return stored
            started = policy_of(self.shared.settings).model_dump()
            return VersionedPolicy(**started, version=0, at=0.0, actor="settings")
        assert self._policy is not None, "Control.load() was not called"
        return self._policy

    def set_policy(self, policy: Policy, actor: str) -> VersionedPolicy:
        """Store ``policy`` as the next version and apply it to the next decision: scores of
        the old one are dropped, VOA tables too when its kinds or method changed."""
        sh = self.shared
        old = self.policy()
        stored = self.policies.add(policy, actor, sh.clock())
        with sh.lock:
            sh.settings = applied(sh.settings, policy)
            sh.policy_version = stored.version
            self._policy = stored
            self.pipeline.policy_changed(tables=policy.engine_part() != old.engine_part())
        self.audit.record(
            actor,
            "policy.set",
            "policy",
            version=stored.version,
            previous=old.version,
            policy=policy.model_dump(),
        )
        return stored
