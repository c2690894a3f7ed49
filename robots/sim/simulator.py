"""A simulated dead-reckoning ground robot in simulated time (spec voa-model.md §3–6). Pure.

The robot follows its :class:`~robots.model.motion.Plan` one step at a time with the §3 motion
model. It keeps its **true** position to itself (published only as evaluation truth) and
its **belief**: the planned point ``p_k`` with covariance ``Σ_k`` accumulated from the
noise model since the last reset. It adds ``M(x_k)`` of every step it drives (plan steps
and corrective steps) to its executed cost.

Assistance for step ``l`` waits until the robot arrives at step ``l`` and is then applied
exactly as the spec defines it, so that the live cost difference has expectation VOA:

- relocation (§5): the step-l position is replaced by ``p_l`` *before* its cost is counted;
  the belief becomes ``(p_l, 0)``;
- localization (§6): step ``l`` is driven and counted as usual; the robot is told ``x_l``
  and drives ``m' = round(|p_l − x_l| / s)`` corrective steps of the plan's step length
  ``s`` along ``u``, at the plan's pace (each counted, noise ``Q_u``), believing
  ``(x_l + j·s·u, j·Q_u)`` with ``correcting=True`` and the step still ``l``; then it
  believes ``(p_l, m'·Q_u)`` and resumes the plan from where it really is.

Randomness: plan-step noise comes from one stream drawn up front (draw ``k`` drives step
``k``), corrective noise from a second stream, both from one seed. So an unassisted and an
assisted run with the same seed share their noise (common random numbers, like §8).
Units: metres, seconds of simulated time, costs in map units.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from robots.model.costmap import CostMap
from robots.model.motion import FloatArray, MotionNoise, Plan, step_covariances

AssistKind = Literal["relocation", "localization"]

#: Refusal reasons of :meth:`SimRobot.request_assist` (the robot logs and counts them).
REFUSALS = (
    "wrong_robot",
    "wrong_plan",
    "replayed",
    "finished",
    "correcting",
    "passed",
    "beyond_plan",
)
#: Decisions remembered as acted on, per robot (the oldest forgotten first).
ACTED_MAX = 1024


@dataclass(frozen=True)
class BeliefState:
    """What the robot believes: its step, mean (m), covariance (m²)."""

    step: int
    mean: FloatArray
    cov: FloatArray
    correcting: bool
    finished: bool


@dataclass(frozen=True)
class TruthState:
    """Ground truth for evaluation: true position (m) and cost executed so far."""

    step: int
    position: FloatArray
    executed_cost: float
    finished: bool


@dataclass(frozen=True)
class AssistOutcome:
    """``accepted`` or a refusal ``reason`` (one of :data:`REFUSALS`) with a detail."""

    accepted: bool
    reason: str
    detail: str


class SimRobot:
    """One simulated robot. Call :meth:`advance` when the simulated clock reaches
    :attr:`next_time`; call :meth:`request_assist` when an assistance message arrives."""

    def __init__(
        self,
        robot_id: str,
        plan: Plan,
        noise: MotionNoise,
        cmap: CostMap,
        seed: int | np.random.SeedSequence = 0,
        plan_id: str = "plan-1",
        speed: float = 1.0,
        start_delay: float = 0.0,
    ) -> None:
        if not speed > 0:
            raise ValueError(f"speed must be positive (m/s), got {speed!r}")
        if not start_delay >= 0:
            raise ValueError(f"start delay must be ≥ 0 s, got {start_delay!r}")
        self.robot_id = robot_id
        self.plan = plan
        self.noise = noise
        self.cmap = cmap
        self.plan_id = plan_id
        self.speed = float(speed)
        seq = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)
        plan_seq, corr_seq = seq.spawn(2)
        z = np.random.default_rng(plan_seq).standard_normal((plan.m, 2))
        factors = noise.factor(plan.step_directions())
        # eps[k] is the noise of step k (k = 1…m); eps[0] unused.
        self._eps = np.concatenate([np.zeros((1, 2)), np.einsum("kij,kj->ki", factors, z)])
        self._corr_rng = np.random.default_rng(corr_seq)
        self._q = step_covariances(plan, noise)
        self._x = plan.points[0].copy()
        self._step = 0
        self._mean = plan.points[0].copy()
        self._cov = np.zeros((2, 2))
        self._cost = 0.0
        self._pending: tuple[AssistKind, int] | None = None
        #: The decision the pending assist came from, and decisions acted on or replaced
        #: (their assists, sent again or replayed, are refused).
        self._pending_decision: str | None = None
        self._acted: dict[str, None] = {}
        # Corrective path state: unit direction u, Q_u, steps left, steps done (each step
        # moves step_length along u).
        self._u = np.zeros(2)
        self._q_u = np.zeros((2, 2))
        self._corr_left = 0
        self._corr_done = 0
        self.time = 0.0
        self.next_time = float(start_delay)

    # -- state ------------------------------------------------------------------------------
    @property
    def step(self) -> int:
        return self._step

    @property
    def finished(self) -> bool:
        return self._step >= self.plan.m and self._corr_left == 0

    @property
    def correcting(self) -> bool:
        return self._corr_left > 0

    @property
    def pending(self) -> tuple[AssistKind, int] | None:
        return self._pending

    def belief(self) -> BeliefState:
        return BeliefState(
            self._step, self._mean.copy(), self._cov.copy(), self.correcting, self.finished
        )

    def truth(self) -> TruthState:
        return TruthState(self._step, self._x.copy(), self._cost, self.finished)

    def step_duration(self) -> float:
        """Simulated seconds the next step takes: ``step_length / speed``, on the plan and
        on a corrective path alike (its steps have the plan's step length, §6)."""
        return self.plan.step_length / self.speed

    # -- assistance -------------------------------------------------------------------------
    def request_assist(
        self,
        kind: AssistKind,
        step: int,
        robot_id: str | None = None,
        plan_id: str | None = None,
        decision_id: str | None = None,
    ) -> AssistOutcome:
        """Accept an assist for a future step (it then waits for the robot to arrive there),
        or refuse it with a reason. A newer accepted assist replaces a pending one.

        An assist of a decision already acted on (applied, or replaced by a newer one) is
        refused as ``replayed``; the pending decision's own assist sent again (the dispatcher
        repeats it until the robot reaches the step) changes nothing and is accepted as
        ``pending``."""
        if robot_id is not None and robot_id != self.robot_id:
            return AssistOutcome(False, "wrong_robot", f"for {robot_id}, I am {self.robot_id}")
        if plan_id is not None and plan_id != self.plan_id:
            return AssistOutcome(False, "wrong_plan", f"for plan {plan_id}, mine is {self.plan_id}")
        if decision_id is not None:
            if decision_id in self._acted:
                return AssistOutcome(False, "replayed", f"decision {decision_id} already acted on")
            if decision_id == self._pending_decision:
                if self._pending == (kind, step):
                    return AssistOutcome(True, "pending", f"{kind} at step {step} already pending")
                return AssistOutcome(
                    False, "replayed", f"decision {decision_id} is pending as {self._pending}"
                )
        if self.finished:
            return AssistOutcome(False, "finished", "the mission is over")
        if self.correcting:
            return AssistOutcome(False, "correcting", "driving a corrective path")
        if step >= self.plan.m:
            return AssistOutcome(False, "beyond_plan", f"step {step} ≥ m = {self.plan.m}")
        # Relocation must precede the counting of step l; localization at the current step
        # is still exact (x_l has been counted, nothing after it has happened yet).
        first_ok = self._step + 1 if kind == "relocation" else self._step
        if step < max(first_ok, 1):
            return AssistOutcome(False, "passed", f"step {step}, robot at step {self._step}")
        replaced = f" (replaces {self._pending[0]} at {self._pending[1]})" if self._pending else ""
        self._retire_pending()
        self._pending = (kind, step)
        self._pending_decision = decision_id
        if kind == "localization" and step == self._step:
            self._localize()
            return AssistOutcome(True, "accepted", f"localization at step {step} now{replaced}")
        return AssistOutcome(True, "accepted", f"{kind} at step {step}{replaced}")

    def _retire_pending(self) -> None:
        """The pending assist is done with (applied or replaced): its decision is acted on."""
        if self._pending_decision is not None:
            self._acted[self._pending_decision] = None
            while len(self._acted) > ACTED_MAX:
                del self._acted[next(iter(self._acted))]
        self._pending = None
        self._pending_decision = None

    # -- motion -----------------------------------------------------------------------------
    def advance(self) -> list[str]:
        """Drive one step (plan or corrective); return what happened, one line per event."""
        if self.finished:
            return []
        self.time = self.next_time
        events: list[str] = []
        if self.correcting:
            self._corrective_step(events)
        else:
            self._plan_step(events)
        if self.finished:
            events.append(f"finished: executed cost {self._cost:.4f}")
        self.next_time = self.time + self.step_duration()
        return events

    def _plan_step(self, events: list[str]) -> None:
        k = self._step + 1
        p = self.plan.points
        self._step = k
        self._mean = p[k].copy()
        if self._pending == ("relocation", k):
            # §5: placed on p_l before the cost of step l is counted.
            self._retire_pending()
            self._x = p[k].copy()
            self._cov = np.zeros((2, 2))
            events.append(f"relocated at step {k} to ({p[k][0]:.3f}, {p[k][1]:.3f})")
        else:
            self._x = self._x + (p[k] - p[k - 1]) + self._eps[k]
            self._cov = self._cov + self._q[k]
        self._cost += float(self.cmap.lookup(self._x))
        if self._pending == ("localization", k):
            events.append(self._localize())

    def _localize(self) -> str:
        """§6: told ``x_l``; set up the corrective path towards ``p_l``: ``m' = round(d / s)``
        steps of the plan's step length ``s``."""
        self._retire_pending()
        p_l = self.plan.points[self._step]
        to_plan = p_l - self._x
        d = float(np.linalg.norm(to_plan))
        m_corr = round(d / self.plan.step_length)
        self._mean = self._x.copy()
        self._cov = np.zeros((2, 2))
        if m_corr == 0:
            self._mean = p_l.copy()
            return f"localized at step {self._step}: {d:.3f} m off, no correction"
        self._u = to_plan / d
        self._q_u = self.noise.cov(self._u)
        self._corr_left = m_corr
        self._corr_done = 0
        return f"localized at step {self._step}: {d:.3f} m off, {m_corr} corrective steps"

    def _corrective_step(self, events: list[str]) -> None:
        eps = self.noise.factor(self._u) @ self._corr_rng.standard_normal(2)
        stride = self.plan.step_length * self._u
        self._x = self._x + stride + eps
        self._cost += float(self.cmap.lookup(self._x))
        self._corr_done += 1
        self._corr_left -= 1
        self._mean = self._mean + stride
        self._cov = self._corr_done * self._q_u
        if self._corr_left == 0:
            # Believes it is on p_l with the corrective path's uncertainty, resumes the plan.
            self._mean = self.plan.points[self._step].copy()
            self._cov = self._corr_done * self._q_u
            events.append(f"correction done after {self._corr_done} steps, resuming")
