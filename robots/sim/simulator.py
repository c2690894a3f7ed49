"""A simulated dead-reckoning ground robot in simulated time (docs/model.md §3–6, §11–12). Pure.

The robot follows its :class:`~robots.model.motion.Plan` one step at a time with the §3 motion
model. It keeps its **true** position ``x`` to itself (published only as evaluation truth) and
its **belief**: an estimate ``x̂`` with covariance ``P``. It adds ``M(x)`` of every step it
drives (plan steps and corrective steps) to its executed cost.

Plan step ``k`` (§3, §11): it drives the displacement that takes its estimate to the next
planned point, ``x ← x + (p_k − x̂_{k−1}) + ε_k`` (``x̂_{k−1} = p_{k−1}`` except just after a
fix), its prior is ``D_k = P_{k−1} + Q_k`` and ``M(x)`` is counted. At a *fixed* step (one of
``fixes``, from :func:`~robots.model.sensing.plan_fixes`: ``p_k`` within the sensing range of a
landmark) it then observes ``x + v``, ``v ~ N(0, R)``, and updates by the Kalman rule:
``K = D_k (D_k + R)⁺``, ``x̂_k = p_k + K (x + v − p_k)``, ``P_k`` the Joseph form; the belief
says ``fixed``. At other steps ``x̂_k = p_k`` and ``P_k = D_k``. Without fixes this is
``(p_k, Σ_k)`` of §3, computed as it always was.

Assistance for step ``l`` waits until the robot arrives at step ``l`` and is then applied
exactly as the model defines it, so that the live cost difference has expectation VOA:

- relocation (§5): the step-l position is replaced by ``p_l`` *before* its cost is counted;
  the belief becomes ``(p_l, 0)`` (a landmark fix at ``l`` would change nothing and is not
  taken);
- localization (§6): step ``l`` is driven, counted and fixed as usual; the robot is told
  ``x_l`` and drives ``m' = round(|p_l − x_l| / s)`` corrective steps of the plan's step length
  ``s`` along ``u``, at the plan's pace (each counted, noise ``Q_u``, no landmark fixes),
  believing ``(x_l + j·s·u, j·Q_u)`` with ``correcting=True`` and the step still ``l``; then it
  believes ``(p_l, m'·Q_u)`` and resumes the plan from where it really is;
- approximate localization (§12), with the helper's fix covariance ``R_h``: step ``l`` as for
  localization; the helper's fix ``z`` (the assist's ``fix`` when it gives one, else drawn as
  ``x_l + R_h^{1/2} w``) updates the belief ``(x̂_L, P_L)`` of step ``l`` by the Kalman rule to
  ``(x̂, P0)``; the corrective path starts from the *estimate* — ``d = |p_l − x̂|``,
  ``m' = round(d / s)``, ``u = (p_l − x̂) / d`` — while the robot really drives from ``x_l``;
  its beliefs are ``(x̂ + j·s·u, P0 + j·Q_u)``, at the end ``(p_l, P0 + m'·Q_u)``. With
  ``R_h = 0`` the fix is the position itself (``x̂ = z``, ``P0 = 0``): localization exactly.

Randomness: plan-step noise comes from one stream drawn up front (draw ``k`` drives step
``k``), corrective noise from a second stream, landmark-fix noise from a third (drawn up
front too: draw ``k`` is step ``k``'s fix) and the helper's simulated fixes from a fourth,
all children of one seed (``SeedSequence.spawn``; the first two are the children a robot
without landmarks always had, so its numbers are unchanged). So an unassisted and an assisted
run with the same seed share their noise (common random numbers, like §8).
Units: metres, seconds of simulated time, costs in map units.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike

from robots.model.costmap import CostMap
from robots.model.motion import (
    FloatArray,
    ModelError,
    MotionNoise,
    Plan,
    check_psd,
    step_covariances,
)
from robots.model.sensing import Fixes, Sensing, kalman_gain, updated

AssistKind = Literal["relocation", "localization", "approx_localization"]

#: Refusal reasons of :meth:`SimRobot.request_assist` (the robot logs and counts them).
REFUSALS = (
    "wrong_robot",
    "wrong_plan",
    "no_fix_cov",
    "bad_fix",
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
    """What the robot believes: its step, mean (m), covariance (m²); ``fixed`` when it is the
    posterior of a landmark fix taken at this step (§11) that no assist has replaced."""

    step: int
    mean: FloatArray
    cov: FloatArray
    correcting: bool
    finished: bool
    fixed: bool = False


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


@dataclass(frozen=True)
class _HelperFix:
    """An approximate localization's fix: covariance ``R_h`` and, if given, the position."""

    cov: FloatArray
    position: FloatArray | None


def _root(cov: FloatArray) -> FloatArray:
    """``F`` with ``F Fᵀ = cov`` for a symmetric PSD 2×2 ``cov`` (as ``MotionNoise.factor``)."""
    w, v = np.linalg.eigh(cov)
    return np.asarray(v * np.sqrt(np.clip(w, 0.0, None)), dtype=np.float64)


class SimRobot:
    """One simulated robot. Call :meth:`advance` when the simulated clock reaches
    :attr:`next_time`; call :meth:`request_assist` when an assistance message arrives.

    ``fixes`` (from :func:`~robots.model.sensing.plan_fixes` for this plan) are the steps at
    which it takes a landmark fix; ``sensing`` is what it reports of its sensing on its plan
    (:func:`~robots.sim.scenario.plan_message`), ``None`` for a robot that says nothing of
    it. Both ``None``: the robot it always was, number for number."""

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
        fixes: Fixes | None = None,
        sensing: Sensing | None = None,
    ) -> None:
        if not speed > 0:
            raise ValueError(f"speed must be positive (m/s), got {speed!r}")
        if not start_delay >= 0:
            raise ValueError(f"start delay must be ≥ 0 s, got {start_delay!r}")
        if fixes is not None and fixes.steps.shape != (plan.m + 1,):
            raise ValueError(
                f"fixes are for {fixes.steps.shape[0] - 1} steps, the plan has m = {plan.m}"
            )
        self.robot_id = robot_id
        self.plan = plan
        self.noise = noise
        self.cmap = cmap
        self.plan_id = plan_id
        self.speed = float(speed)
        self.fixes = fixes
        self.sensing = sensing
        seq = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)
        # The first two children are those of spawn(2): a robot without landmarks keeps the
        # noise it always had.
        plan_seq, corr_seq, sense_seq, fix_seq = seq.spawn(4)
        z = np.random.default_rng(plan_seq).standard_normal((plan.m, 2))
        factors = noise.factor(plan.step_directions())
        # eps[k] is the noise of step k (k = 1…m); eps[0] unused.
        self._eps = np.concatenate([np.zeros((1, 2)), np.einsum("kij,kj->ki", factors, z)])
        self._corr_rng = np.random.default_rng(corr_seq)
        # v[k] is the noise of step k's landmark fix (drawn for every step, used at fixed ones).
        self._v: FloatArray | None = None
        if fixes is not None:
            w = np.random.default_rng(sense_seq).standard_normal((plan.m + 1, 2))
            self._v = w @ _root(fixes.cov).T
        self._fix_rng = np.random.default_rng(fix_seq)
        self._q = step_covariances(plan, noise)
        self._x = plan.points[0].copy()
        self._step = 0
        # The estimate x̂ (the belief's mean); on the plan except after a fix or while
        # correcting.
        self._mean = plan.points[0].copy()
        self._cov = np.zeros((2, 2))
        self._fixed = False
        self._cost = 0.0
        self._pending: tuple[AssistKind, int] | None = None
        self._pending_fix: _HelperFix | None = None
        #: The decision the pending assist came from, and decisions acted on or replaced
        #: (their assists, sent again or replayed, are refused).
        self._pending_decision: str | None = None
        self._acted: dict[str, None] = {}
        # Corrective path state: unit direction u, Q_u, the covariance it starts from (P0;
        # zero after localization), steps left, steps done (each step moves step_length
        # along u).
        self._u = np.zeros(2)
        self._q_u = np.zeros((2, 2))
        self._p0 = np.zeros((2, 2))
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
            self._step,
            self._mean.copy(),
            self._cov.copy(),
            self.correcting,
            self.finished,
            self._fixed,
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
        fix_cov: ArrayLike | None = None,
        fix: ArrayLike | None = None,
    ) -> AssistOutcome:
        """Accept an assist for a future step (it then waits for the robot to arrive there),
        or refuse it with a reason. A newer accepted assist replaces a pending one.

        ``fix_cov`` (the helper's fix covariance ``R_h``, 2×2) is required for
        ``approx_localization`` (refused as ``no_fix_cov`` without it) and ``fix`` (the
        position the helper measured) optional: without it the robot draws the fix against
        its true position. Either given for another kind, or not a PSD 2×2 matrix and a
        finite point, is refused as ``bad_fix``.

        An assist of a decision already acted on (applied, or replaced by a newer one) is
        refused as ``replayed``; the pending decision's own assist sent again (the dispatcher
        repeats it until the robot reaches the step) changes nothing and is accepted as
        ``pending``."""
        if robot_id is not None and robot_id != self.robot_id:
            return AssistOutcome(False, "wrong_robot", f"for {robot_id}, I am {self.robot_id}")
        if plan_id is not None and plan_id != self.plan_id:
            return AssistOutcome(False, "wrong_plan", f"for plan {plan_id}, mine is {self.plan_id}")
        helper_fix: _HelperFix | None = None
        if kind == "approx_localization":
            if fix_cov is None:
                return AssistOutcome(
                    False, "no_fix_cov", "approx_localization needs the helper's fix covariance"
                )
            try:
                helper_fix = _helper_fix(fix_cov, fix)
            except (ValueError, TypeError) as exc:
                return AssistOutcome(False, "bad_fix", str(exc))
        elif fix_cov is not None or fix is not None:
            return AssistOutcome(
                False, "bad_fix", f"fix_cov and fix are for approx_localization, not {kind}"
            )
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
        # Relocation must precede the counting of step l; (approximate) localization at the
        # current step is still exact (x_l has been counted, nothing after it has happened
        # yet).
        first_ok = self._step + 1 if kind == "relocation" else self._step
        if step < max(first_ok, 1):
            return AssistOutcome(False, "passed", f"step {step}, robot at step {self._step}")
        replaced = f" (replaces {self._pending[0]} at {self._pending[1]})" if self._pending else ""
        self._retire_pending()
        self._pending = (kind, step)
        self._pending_fix = helper_fix
        self._pending_decision = decision_id
        if kind != "relocation" and step == self._step:
            self._apply_pending()
            return AssistOutcome(True, "accepted", f"{kind} at step {step} now{replaced}")
        return AssistOutcome(True, "accepted", f"{kind} at step {step}{replaced}")

    def _retire_pending(self) -> None:
        """The pending assist is done with (applied or replaced): its decision is acted on."""
        if self._pending_decision is not None:
            self._acted[self._pending_decision] = None
            while len(self._acted) > ACTED_MAX:
                del self._acted[next(iter(self._acted))]
        self._pending = None
        self._pending_fix = None
        self._pending_decision = None

    def _apply_pending(self) -> str:
        """The pending (approximate) localization, at the robot's current step."""
        helper_fix = self._pending_fix
        self._retire_pending()
        if helper_fix is None:
            return self._localize()
        return self._approx_localize(helper_fix)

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
        self._fixed = False
        relocated = self._pending == ("relocation", k)
        if relocated:
            # §5: placed on p_l before the cost of step l is counted (a fix there would
            # change nothing, and none is taken).
            self._retire_pending()
            self._x = p[k].copy()
            self._mean = p[k].copy()
            self._cov = np.zeros((2, 2))
            events.append(f"relocated at step {k} to ({p[k][0]:.3f}, {p[k][1]:.3f})")
        else:
            # §11: steer from the estimate to p_k (the estimate is p_{k−1} unless a fix moved
            # it, and then this is the §3 step exactly).
            self._x = self._x + (p[k] - self._mean) + self._eps[k]
            self._mean = p[k].copy()
            self._cov = self._cov + self._q[k]
        self._cost += float(self.cmap.lookup(self._x))
        if not relocated and self.fixes is not None and self.fixes.steps[k]:
            self._landmark_fix(k, events)
        if self._pending is not None and self._pending[1] == k:
            events.append(self._apply_pending())  # (approximate) localization at k

    def _landmark_fix(self, k: int, events: list[str]) -> None:
        """§11: observe ``x + v`` and update the prior ``(p_k, D_k)`` by the Kalman rule."""
        assert self._v is not None and self.fixes is not None
        r = self.fixes.cov
        prior = self._cov
        gain = kalman_gain(prior, r)
        p_k = self.plan.points[k]
        self._mean = p_k + gain @ (self._x + self._v[k] - p_k)
        self._cov = updated(prior, r, gain)
        self._fixed = True
        events.append(
            f"landmark fix at step {k}: estimate ({self._mean[0]:.3f}, {self._mean[1]:.3f})"
        )

    def _localize(self) -> str:
        """§6: told ``x_l``; set up the corrective path towards ``p_l``: ``m' = round(d / s)``
        steps of the plan's step length ``s``."""
        d, m_corr = self._start_correction(self._x.copy(), np.zeros((2, 2)))
        if m_corr == 0:
            return f"localized at step {self._step}: {d:.3f} m off, no correction"
        return f"localized at step {self._step}: {d:.3f} m off, {m_corr} corrective steps"

    def _approx_localize(self, helper_fix: _HelperFix) -> str:
        """§12: the helper's fix ``z`` updates the belief of step ``l`` (after its landmark fix,
        if any); the corrective path starts from the estimate."""
        if helper_fix.position is not None:
            z = helper_fix.position.copy()
        else:
            z = self._x + _root(helper_fix.cov) @ self._fix_rng.standard_normal(2)
        if not helper_fix.cov.any():
            # An exact fix is the position itself: localization (with the fix for x_l).
            estimate, p0 = z, np.zeros((2, 2))
        else:
            gain = kalman_gain(self._cov, helper_fix.cov)
            estimate = self._mean + gain @ (z - self._mean)
            p0 = updated(self._cov, helper_fix.cov, gain)
        d, m_corr = self._start_correction(estimate, p0)
        what = f"approximately localized at step {self._step}: estimate {d:.3f} m off"
        return f"{what}, {m_corr or 'no'} corrective steps"

    def _start_correction(self, estimate: FloatArray, p0: FloatArray) -> tuple[float, int]:
        """Believe ``(estimate, p0)`` and set up the corrective path from the estimate towards
        ``p_l``; with no corrective step believe ``(p_l, p0)`` at once. Returns ``d, m'``."""
        self._fixed = False
        p_l = self.plan.points[self._step]
        to_plan = p_l - estimate
        d = float(np.linalg.norm(to_plan))
        m_corr = round(d / self.plan.step_length)
        self._mean = estimate
        self._cov = p0.copy()
        self._p0 = p0
        if m_corr == 0:
            self._mean = p_l.copy()
            return d, 0
        self._u = to_plan / d
        self._q_u = self.noise.cov(self._u)
        self._corr_left = m_corr
        self._corr_done = 0
        return d, m_corr

    def _corrective_step(self, events: list[str]) -> None:
        eps = self.noise.factor(self._u) @ self._corr_rng.standard_normal(2)
        stride = self.plan.step_length * self._u
        self._x = self._x + stride + eps
        self._cost += float(self.cmap.lookup(self._x))
        self._corr_done += 1
        self._corr_left -= 1
        self._mean = self._mean + stride
        self._cov = self._p0 + self._corr_done * self._q_u
        if self._corr_left == 0:
            # Believes it is on p_l with the corrective path's uncertainty, resumes the plan.
            self._mean = self.plan.points[self._step].copy()
            events.append(f"correction done after {self._corr_done} steps, resuming")


def _helper_fix(fix_cov: ArrayLike, fix: ArrayLike | None) -> _HelperFix:
    """An assist's ``fix_cov`` and ``fix`` checked (raises ModelError)."""
    cov = check_psd(fix_cov, "fix_cov")
    if fix is None:
        return _HelperFix(cov, None)
    position = np.asarray(fix, dtype=np.float64)
    if position.shape != (2,) or not np.all(np.isfinite(position)):
        raise ModelError(f"fix must be a finite point (x, y), got {np.asarray(fix).tolist()}")
    return _HelperFix(cov, position.copy())
