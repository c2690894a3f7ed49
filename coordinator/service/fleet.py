"""What the coordinator believes about the fleet: latest plan and belief per robot, presence.

Pure state (no I/O, no threads, no clock: callers pass times): the service feeds it raw
payloads and liveliness changes under its own lock.  Beyond the wire schema
(``robots.wire.protocol.decode``) it refuses, and counts by reason:

==================== =========================================================================
``key_mismatch``     the ``robot_id`` inside is not the robot of the key it arrived on
``unknown_robot``    a belief before any plan of that robot: without the plan its plan id
                     and step cannot be checked (the service asks the robot's plan
                     queryable; the belief is taken if that plan follows, see below)
``plan_mismatch``    a belief for another plan id than the robot's current plan
``out_of_order``     a belief whose ``seq`` is not above the last accepted one of its run and
                     plan (a replay within the run, or a late duplicate)
``stale_run``        a belief whose ``run_id`` is one this robot has since replaced: a replay
                     from before the robot process restarted (its plan id, a content hash,
                     and its sequence numbers repeat across runs, so only the run tells)
``step_out_of_range`` a belief step beyond the plan's ``m`` steps
``bad_plan``         a plan the motion model refuses (e.g. all waypoints equal, or a sensing
                     covariance that is not one)
``plan_id_reused``   a different plan under the plan id already held
==================== =========================================================================

A refused message never changes what is held.  A plan equal to the one held (the robot's
reply to our start-up query racing its own publication) is accepted as a no-op.

Runs: a belief carrying a ``run_id`` new for its robot starts that run (its sequence counts
afresh) and retires the run before it; beliefs of a retired run are refused from then on.  A
robot whose beliefs carry a run keeps its last ``seq`` while offline (a restart brings a new
run); one without (an older sender) is forgotten when it goes offline, as it counts from 0
again when it comes back.  After the coordinator itself restarts it knows no run: a replay
that arrives before the robot's own next belief is taken, and retired by that belief.

A robot publishes a new plan and then its first belief, but the two may reach the coordinator
in either order (they come on different subscriber threads).  So the latest belief refused as
``unknown_robot`` or ``plan_mismatch`` is remembered per robot for ``EARLY_BELIEF_S``: when
the plan it names arrives in that time, the belief is taken then, as if it had come second
(counted in ``recovered``; its refusal stays counted).
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from functools import cached_property
from typing import Any, Literal

from robots.model.motion import ModelError, MotionNoise, Plan
from robots.model.sensing import Fixes, Landmarks, Sensing, plan_fixes
from robots.wire.protocol import BeliefMsg, Keys, PlanMsg, ProtocolError, decode

MsgKind = Literal["plan", "belief"]

#: A belief that came before its plan is taken when the plan follows within this time (s).
EARLY_BELIEF_S = 2.0
#: At most this many robots' early beliefs are remembered (the oldest go first).
EARLY_BELIEFS_MAX = 4096
#: Retired runs remembered per robot (a robot restarts seldom; the oldest go first).
RETIRED_RUNS_MAX = 64


@dataclass(frozen=True)
class TrackedPlan:
    msg: PlanMsg
    plan: Plan
    noise: MotionNoise
    #: The steps with a landmark fix (§11): from the coordinator's landmarks and the plan's
    #: own sensing, or else the landmarks file's (:func:`fixes_of`); None when no step is.
    fixes: Fixes | None = None

    @cached_property
    def doc(self) -> dict[str, Any]:
        """The plan message as a JSON-ready dict (immutable under its id: dumped once)."""
        return self.msg.model_dump(by_alias=True)


@dataclass(frozen=True)
class Verdict:
    accepted: bool
    robot_id: str | None
    reason: str | None = None
    detail: str = ""
    #: A new plan id replaced the robot's plan (its active decision no longer applies).
    new_plan: bool = False
    #: With ``new_plan``: a belief that came before the plan was taken with it.
    recovered_belief: bool = False


@dataclass(frozen=True)
class RobotView:
    robot_id: str
    online: bool
    plan: TrackedPlan | None
    belief: BeliefMsg | None
    #: When the robot last came online, went offline or changed plan.
    last_change: float
    #: When a plan or belief of it was last accepted (0: never).
    last_seen: float = 0.0
    #: Grows with every change of what this view holds (a cache key for readers).
    version: int = 0


def fixes_of(plan: Plan, msg: PlanMsg, landmarks: Landmarks | None) -> Fixes | None:
    """The fixes ``plan`` gets (§11): near ``landmarks``, by the robot's own sensing when its
    plan declares one (range 0: it senses nothing), else by the landmarks file's.  Raises
    ModelError for a sensing covariance the model refuses."""
    if landmarks is None:
        return None
    if msg.sensing is None:
        return plan_fixes(plan, landmarks, landmarks.sensing)
    return plan_fixes(plan, landmarks, Sensing.of(msg.sensing.range, msg.sensing.cov))


class FleetState:
    def __init__(self, keys: Keys, landmarks: Landmarks | None = None) -> None:
        self._keys = keys
        #: The coordinator's landmarks (``--landmarks``), in the map's frame.
        self.landmarks = landmarks
        self._plans: dict[str, TrackedPlan] = {}
        self._beliefs: dict[str, BeliefMsg] = {}
        self._last_seq: dict[str, int] = {}
        #: The run of each robot's latest accepted belief, and the runs it replaced (in order).
        self._run: dict[str, str] = {}
        self._retired: dict[str, dict[str, None]] = {}
        self._online: dict[str, bool] = {}
        self._changed: dict[str, float] = {}
        self._seen: dict[str, float] = {}
        self._version: Counter[str] = Counter()
        self._ids: list[str] | None = []
        self.received: Counter[MsgKind] = Counter()
        self.rejected: Counter[tuple[MsgKind, str]] = Counter()
        #: Refused beliefs taken after all, when the plan they name came just after them.
        self.recovered: Counter[MsgKind] = Counter()
        self._early: dict[str, tuple[BeliefMsg, float]] = {}

    # --- ingest ------------------------------------------------------------------------------

    def ingest(self, kind: MsgKind, key: str, payload: bytes, now: float) -> Verdict:
        self.received[kind] += 1
        robot_id = self._keys.robot_of(key)
        try:
            if kind == "plan":
                verdict = self._plan(robot_id, decode(payload, PlanMsg), now)
            else:
                verdict = self._belief(robot_id, decode(payload, BeliefMsg), now)
        except ProtocolError as exc:
            verdict = Verdict(False, robot_id, exc.reason, exc.detail)
        if not verdict.accepted:
            self.rejected[(kind, verdict.reason or "invalid")] += 1
        elif robot_id is not None:
            self._seen[robot_id] = now
            self._version[robot_id] += 1
        return verdict

    def _plan(self, robot_id: str | None, msg: PlanMsg, now: float) -> Verdict:
        if msg.robot_id != robot_id:
            return Verdict(False, robot_id, "key_mismatch", f"plan of {msg.robot_id} on {robot_id}")
        held = self._plans.get(robot_id)
        if held is not None and held.msg.plan_id == msg.plan_id:
            if held.msg == msg:
                return Verdict(True, robot_id)
            return Verdict(False, robot_id, "plan_id_reused", f"plan id {msg.plan_id}")
        try:
            plan = Plan.from_waypoints(msg.waypoints, msg.step_length)
            noise = MotionNoise(msg.noise.q, frame=msg.noise.frame)  # type: ignore[arg-type]
            fixes = fixes_of(plan, msg, self.landmarks)
        except ModelError as exc:
            return Verdict(False, robot_id, "bad_plan", str(exc))
        if robot_id not in self._plans and robot_id not in self._online:
            self._ids = None
        self._plans[robot_id] = TrackedPlan(msg, plan, noise, fixes)
        # The old plan's belief and sequence say nothing about the new plan.
        self._beliefs.pop(robot_id, None)
        self._last_seq.pop(robot_id, None)
        self._online.setdefault(robot_id, False)
        self._changed[robot_id] = now
        early = self._early.pop(robot_id, None)
        if (
            early is not None
            and early[0].plan_id == msg.plan_id
            and now - early[1] <= EARLY_BELIEF_S
        ):
            if self._belief(robot_id, early[0], now).accepted:
                self.recovered["belief"] += 1
                return Verdict(True, robot_id, new_plan=True, recovered_belief=True)
        return Verdict(True, robot_id, new_plan=True)

    def _remember_early(self, robot_id: str, msg: BeliefMsg, now: float) -> None:
        """Keep ``msg`` (the robot's latest so far) in case its plan comes just after it."""
        held = self._early.pop(robot_id, None)
        if held is not None and held[0].plan_id == msg.plan_id and held[0].seq > msg.seq:
            msg, now = held
        self._early[robot_id] = (msg, now)
        while len(self._early) > EARLY_BELIEFS_MAX:
            del self._early[next(iter(self._early))]

    def _belief(self, robot_id: str | None, msg: BeliefMsg, now: float) -> Verdict:
        if msg.robot_id != robot_id:
            return Verdict(
                False, robot_id, "key_mismatch", f"belief of {msg.robot_id} on {robot_id}"
            )
        held = self._plans.get(robot_id)
        if held is None:
            self._remember_early(robot_id, msg, now)
            return Verdict(False, robot_id, "unknown_robot", "belief before its plan")
        if msg.plan_id != held.msg.plan_id:
            self._remember_early(robot_id, msg, now)
            return Verdict(
                False, robot_id, "plan_mismatch", f"{msg.plan_id} is not {held.msg.plan_id}"
            )
        if msg.step > held.plan.m:
            return Verdict(
                False, robot_id, "step_out_of_range", f"step {msg.step} > m = {held.plan.m}"
            )
        run, current = msg.run_id, self._run.get(robot_id)
        if run is not None and run in self._retired.get(robot_id, {}):
            return Verdict(False, robot_id, "stale_run", f"run {run} was replaced by {current}")
        new_run = run is not None and run != current
        last = None if new_run else self._last_seq.get(robot_id)
        if last is not None and msg.seq <= last:
            return Verdict(False, robot_id, "out_of_order", f"seq {msg.seq} ≤ {last}")
        if new_run:
            assert run is not None
            if current is not None:
                retired = self._retired.setdefault(robot_id, {})
                retired[current] = None
                while len(retired) > RETIRED_RUNS_MAX:
                    del retired[next(iter(retired))]
            self._run[robot_id] = run
        self._beliefs[robot_id] = msg
        self._last_seq[robot_id] = msg.seq
        return Verdict(True, robot_id)

    # --- presence ----------------------------------------------------------------------------

    def set_online(self, robot_id: str, online: bool, now: float) -> bool:
        """Record presence; True if it changed.  Going offline forgets the last ``seq`` of a
        robot without runs: restarted, it counts from 0 again under the same (content-hash)
        plan id.  A robot with runs keeps it: its restart comes with a new run."""
        was = self._online.get(robot_id)
        if was is None and robot_id not in self._plans:
            self._ids = None
        self._online[robot_id] = online
        self._version[robot_id] += 1
        if not online and robot_id not in self._run:
            self._last_seq.pop(robot_id, None)
        if was != online:
            self._changed[robot_id] = now
            return True
        return False

    # --- views -------------------------------------------------------------------------------

    def belief_of(self, robot_id: str) -> BeliefMsg | None:
        return self._beliefs.get(robot_id)

    def is_online(self, robot_id: str) -> bool:
        return self._online.get(robot_id, False)

    def robot(self, robot_id: str) -> RobotView | None:
        if robot_id not in self._online and robot_id not in self._plans:
            return None
        return RobotView(
            robot_id,
            self._online.get(robot_id, False),
            self._plans.get(robot_id),
            self._beliefs.get(robot_id),
            self._changed.get(robot_id, 0.0),
            self._seen.get(robot_id, 0.0),
            self._version[robot_id],
        )

    def version(self, robot_id: str) -> int:
        """Grows with every change of ``robot(robot_id)`` (0 for an unknown robot)."""
        return self._version[robot_id]

    def robot_ids(self) -> list[str]:
        """Every robot known by plan or presence, sorted (kept until a new robot appears)."""
        if self._ids is None:
            self._ids = sorted(set(self._online) | set(self._plans))
        return self._ids

    def robots(self) -> list[RobotView]:
        return [v for v in (self.robot(i) for i in self.robot_ids()) if v is not None]

    def online_count(self) -> int:
        return sum(self._online.values())
