"""One robot's VOA: tabulated by the engine, scored per belief (pure, picklable).

A :class:`TableJob` is everything the engine needs about one robot — its plan, noise, current
step and covariance — and nothing it does not (no bus, no lock, no helper), so it can be
computed in this process or shipped to a worker process (``coordinator/service/voa_pool.py``) alike.
:func:`compute_table` turns it into a :class:`VoaTable`: the VOA of every kind at every step
still ahead.  Those values hold for as long as the robot's beliefs follow the model's
prediction, so each new belief costs only :func:`score_table` — feasibility from the
helper's state now, normalisation, a lookup — and the service wraps the result in
:class:`RobotScores` with the belief and the table it came from.  The scores of one kind are
the wire contract's :class:`~robots.wire.protocol.KindScores` — the shape a decision record
and ``/robots/{id}/voa`` carry too, so there is one definition of it.
"""

from __future__ import annotations

import hashlib
import math
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace
from functools import cached_property
from typing import Literal, cast

import numpy as np

from coordinator.decide.normalise import (
    HelperConfig,
    Intercept,
    Scored,
    choice_key,
    drone_intercepts,
    feasible_intercepts,
    normalise,
)
from coordinator.settings import CoordinatorSettings
from drone.feasibility import DroneState, feasibility
from robots.model.costmap import CostMap
from robots.model.motion import MotionNoise, Plan, belief_covariances, step_covariances
from robots.model.sensing import Fixes, predict
from robots.model.sensing import as_cov as sensing_cov
from robots.wire.protocol import BeliefMsg, Kind, KindScores, VoaTableRef


@dataclass(frozen=True)
class FollowUp:
    """A second assist's candidate (docs/model.md §13): ``scored`` valued from the belief the
    robot's relocation at step ``after`` leaves — zero at ``after`` — by the policy."""

    scored: Scored
    after: int


@dataclass(frozen=True)
class RobotScores:
    """One robot's latest scores: the belief they answer, per kind its candidates, and the
    record fragment and table they came with."""

    robot_id: str
    plan_id: str
    belief: BeliefMsg
    computed_at: float
    kinds: dict[Kind, KindScores]
    #: This robot's part of a decision record, as JSON (``coordinator/service/records.py``).
    fragment: bytes = b""
    #: The table the VOA values came from.
    table: VoaTableRef | None = None
    #: Second assists after the robot's best relocation candidate (§13; empty: none).
    followups: tuple[FollowUp, ...] = ()

    @cached_property
    def ranked(self) -> tuple[Scored, ...]:
        """Every candidate with a finite score, best first in the order of
        :func:`coordinator.decide.normalise.choose` (score, then robot id, step, kind)."""
        out = [
            Scored(self.robot_id, kind, c.step, c.voa, c.score)
            for kind, ks in self.kinds.items()
            for c in ks.candidates
            if c.score is not None and math.isfinite(c.score)
        ]
        return tuple(sorted(out, key=choice_key))

    @cached_property
    def best_ahead(self) -> Scored | None:
        """The best-ranked candidate beyond the step these scores were computed at."""
        step = self.belief.step
        return next((c for c in self.ranked if c.step > step), None)


Cov = tuple[tuple[float, float], tuple[float, float]]


def as_cov(c: Sequence[Sequence[float]]) -> Cov:
    """A belief's 2×2 covariance as the hashable, picklable pair of rows tables keep."""
    return ((c[0][0], c[0][1]), (c[1][0], c[1][1]))


def helper_fix_cov(settings: CoordinatorSettings, cmap: CostMap) -> Cov:
    """The helper's fix covariance ``R_h`` of approx_localization (§12) in the map's own
    frame: ``fix_cov`` is written in the map file's frame, as waypoints and ``--q`` are."""
    r = cmap.cov_to_map_frame(sensing_cov(settings.fix_cov, "fix covariance R_h"))
    return as_cov([[float(v) for v in row] for row in r])


def predicted_beliefs(
    plan: Plan, noise: MotionNoise, step: int, cov: np.ndarray, fixes: Fixes | None
) -> np.ndarray:
    """The beliefs the model predicts from ``(step, cov)`` for k = 0…m: ``Σ_k`` of §3, or
    with landmark fixes the covariance after step k's fix, ``P_k`` of §11 — what the robot
    reports at a fixed step, so a fix that was predicted keeps its table and one that was
    not (the robot senses a landmark the coordinator does not know) does not."""
    if fixes is None:
        return belief_covariances(plan, noise, step, cov)  # bit for bit as without landmarks
    return predict(step_covariances(plan, noise), fixes, step, cov)[1]


@dataclass(frozen=True)
class TableJob:
    """What the engine needs to tabulate one robot's VOA at ``steps``: its plan, noise and
    belief.  ``fill_of`` names the table whose missing steps these are (None: a new one)."""

    robot_id: str
    plan_id: str
    plan: Plan
    noise: MotionNoise
    step: int
    cov: Cov
    seq: int = 0
    steps: tuple[int, ...] = ()
    fill_of: str | None = None
    #: A piece of a table's fill-in, asked for by no belief (see ``Service._submit_fills``).
    piece: bool = False
    #: The kinds and localization method to tabulate (empty: the settings'); the policy in
    #: force when the job was made, which may have changed since the workers started.
    kinds: tuple[Kind, ...] = ()
    method: Literal["exact", "paper"] | None = None
    #: The plan's landmark fixes (§11, ``TrackedPlan.fixes``; None: no step is fixed).
    fixes: Fixes | None = None
    #: The helper's fix covariance R_h in the map's frame, for approx_localization (§12;
    #: None: the settings', ``helper_fix_cov``).
    fix_cov: Cov | None = None
    #: A table of second assists (§13): ``step`` is the relocation's and ``cov`` zero, the
    #: belief that relocation leaves (None: a table of the robot's own belief).
    after: int | None = None


@dataclass(frozen=True)
class VoaTable:
    """VOA of every future step of one robot's plan, from the belief ``(step, cov)``.

    The VOA of a candidate ``l`` depends on the beliefs ``Σ_k`` for ``k ≥ l`` only, not on
    the step the robot is at (spec §5–6): while the robot's later beliefs are the ones the
    model predicts — ``Σ_c = Σ_{step} + Σ_{j=step+1..c} Q_j``, or with landmark fixes the
    post-fix ``P_c`` of §11, same plan, no assist since — every value here stays exact, and
    only feasibility and normalisation, which depend on the robot's and the helper's
    positions now, are evaluated afresh (:func:`score_table`).
    """

    id: str
    robot_id: str
    plan_id: str
    step: int
    seq: int
    cov: Cov
    computed_at: float
    method: str
    #: Σ_k the model predicts for k = 0…m (meaningful from ``step`` on), (m + 1, 2, 2); with
    #: landmark fixes the covariance after step k's fix (``predicted_beliefs``).
    predicted: np.ndarray
    #: E M(N(p_k, Σ_k)) for k = 0…m (zero up to ``step``).
    unassisted: np.ndarray
    #: VOA per kind at steps 0…m (NaN where l ≤ step and at l = m: no candidate there).
    voa: dict[str, np.ndarray]
    #: The inputs beyond the belief that the values depend on (what a fill job repeats).
    fixes: Fixes | None = None
    fix_cov: Cov | None = None

    def follows(self, plan_id: str, step: int, cov: Cov, rtol: float) -> bool:
        """Whether a belief at ``step`` with ``cov`` on ``plan_id`` is the predicted one:
        every entry of ``cov`` within ``rtol`` of the prediction, relative to its largest
        entry (or to Q's when the prediction is zero)."""
        if plan_id != self.plan_id or not self.step <= step < len(self.predicted):
            return False
        want = self.predicted[step]
        scale = max(float(np.abs(want).max()), float(np.abs(self.predicted[-1]).max()), 1e-300)
        return bool(np.abs(np.asarray(cov, dtype=np.float64) - want).max() <= rtol * scale)

    def missing(self, steps: Iterable[int]) -> list[int]:
        """Those of ``steps`` whose VOA is not in the table yet (for some kind)."""
        ls = np.fromiter(steps, dtype=np.int64)
        ls = ls[(ls > self.step) & (ls < len(self.unassisted) - 1)]
        known = np.ones(ls.size, dtype=bool)
        for v in self.voa.values():
            known &= np.isfinite(v[ls])
        return [int(l) for l in ls[~known]]

    def ahead_missing(self) -> list[int]:
        """Every step of the plan ahead of the table's belief not tabulated yet."""
        return self.missing(range(self.step + 1, len(self.unassisted) - 1))

    def merged(self, more: VoaTable) -> VoaTable:
        """This table with the values ``more`` (the same belief's other steps) adds."""
        voa = {k: np.where(np.isfinite(v), v, more.voa.get(k, v)) for k, v in self.voa.items()}
        return replace(self, voa=voa)

    def expected_cost(self, step: int) -> float:
        """Expected unassisted cost of the rest of the plan from ``step`` (≥ ``self.step``)."""
        return float(self.unassisted[step + 1 :].sum())

    def describe(self) -> VoaTableRef:
        """Which table a decision used: for its record."""
        return VoaTableRef(
            id=self.id,
            computed_at=self.computed_at,
            step=self.step,
            seq=self.seq,
            cov=self.cov,
            method=self.method,
        )


@dataclass(frozen=True)
class TableResult:
    robot_id: str
    plan_id: str
    table: VoaTable | None
    #: The job's ``fill_of``: the table these values complete (None: a new table).
    fill_of: str | None = None
    piece: bool = False
    #: Engine seconds per kind computed (for the histogram).
    seconds: tuple[float, ...] = ()
    #: Why no table came back: the engine refused the inputs (a ModelError or MapError)
    #: or, with ``worker_died``, the process computing it died; None on success.
    error: str | None = None
    worker_died: bool = False
    #: The job's ``after`` (a table of second assists, §13).
    after: int | None = None


def fill_job(
    table: VoaTable, plan: Plan, noise: MotionNoise, steps: Iterable[int], piece: bool = False
) -> TableJob:
    """The job that adds ``steps`` to ``table``: the same plan and belief it came from."""
    return TableJob(
        table.robot_id,
        table.plan_id,
        plan,
        noise,
        table.step,
        table.cov,
        table.seq,
        tuple(steps),
        table.id,
        piece,
        cast("tuple[Kind, ...]", tuple(table.voa)),
        cast('Literal["exact", "paper"]', table.method),
        table.fixes,
        table.fix_cov,
    )


def compute_table(settings: CoordinatorSettings, cmap: CostMap, job: TableJob) -> TableResult:
    """VOA of every enabled kind at ``job.steps`` (each ``job.step < l < m``), the expected
    unassisted cost of every step ahead and the predicted beliefs (the engine's work).

    The engine takes the belief as centred on the plan (spec §3: x_c ~ N(p_c, Σ_c)); the
    reported mean is recorded with the decision but does not enter the VOA.  The plan's
    landmark fixes (§11) enter every kind; approx_localization takes the helper's fix
    covariance (§12: the job's, else the settings')."""
    from coordinator.voa.engine import Belief, compute_voa

    plan, m = job.plan, job.plan.m
    kinds = job.kinds or tuple(settings.kinds)
    method = job.method or settings.localization_method
    steps = sorted(set(job.steps))
    belief = Belief(job.step, np.asarray(job.cov, dtype=np.float64))
    voa: dict[str, np.ndarray] = {}
    seconds: list[float] = []
    unassisted: np.ndarray | None = None
    fix_cov: Cov | None = job.fix_cov
    try:
        if fix_cov is None and "approx_localization" in kinds:
            fix_cov = helper_fix_cov(settings, cmap)
        for kind in kinds:
            values = np.full(m + 1, np.nan)
            voa[kind] = values
            if not steps:
                continue
            t0 = time.perf_counter()
            result = compute_voa(
                cmap,
                plan,
                job.noise,
                kind,
                steps,
                belief=belief,
                method=method,
                fixes=job.fixes,
                fix_cov=fix_cov if kind == "approx_localization" else None,
            )
            seconds.append(time.perf_counter() - t0)
            values[steps] = result.voa
            unassisted = result.unassisted
        if unassisted is None and job.step >= m:  # at the goal: nothing left to cost
            unassisted = np.zeros(m + 1)
        elif unassisted is None:  # no step left to assist: only the remaining cost is needed
            from coordinator.voa.engine import unassisted_costs

            unassisted = unassisted_costs(cmap, plan, job.noise, belief, fixes=job.fixes)
        predicted = predicted_beliefs(plan, job.noise, job.step, belief.cov, job.fixes)
    except ValueError as exc:  # ModelError / MapError are ValueErrors
        return TableResult(
            job.robot_id,
            job.plan_id,
            None,
            job.fill_of,
            job.piece,
            tuple(seconds),
            str(exc),
            after=job.after,
        )
    now = time.time()
    tid = hashlib.sha256(
        f"{job.robot_id}|{job.plan_id}|{job.step}|{job.seq}|{now:.6f}".encode()
    ).hexdigest()[:12]
    table = VoaTable(
        job.fill_of or "t-" + tid,
        job.robot_id,
        job.plan_id,
        job.step,
        job.seq,
        job.cov,
        now,
        method,
        predicted,
        unassisted,
        voa,
        job.fixes,
        fix_cov,
    )
    return TableResult(
        job.robot_id, job.plan_id, table, job.fill_of, job.piece, tuple(seconds), after=job.after
    )


def intercepts_of(
    settings: CoordinatorSettings,
    plan: Plan,
    step: int,
    speed: float,
    drone: DroneState | Sequence[DroneState] | None = None,
    max_candidates: int | None = None,
) -> list[Intercept]:
    """The candidates open to a robot at ``step`` now: with ``drone`` (one, or the drones free
    now: a step one of them serves) feasibility is drone/feasibility.py's, else the
    configured helper's (spec §10); among the plan's lattice of ``max_candidates`` steps (the
    settings' by default; ``plan.m``: every step)."""
    n = settings.max_candidates if max_candidates is None else max_candidates
    if drone is not None:
        return drone_intercepts(plan, step, speed, drone, n)
    helper = HelperConfig(settings.helper_home, settings.helper_speed, settings.helper_range)
    return feasible_intercepts(plan, step, speed, helper, n)


def intercept_at(
    settings: CoordinatorSettings,
    plan: Plan,
    step: int,
    speed: float,
    drone: DroneState | Sequence[DroneState] | None,
    l: int,
) -> Intercept | str:
    """Step ``l``'s intercept for a robot at ``step`` now, or why the helper cannot assist
    there (an operator's request: any step, on the lattice or not)."""
    if not step < l < plan.m:
        return f"step {l} is not ahead of the robot (it is at step {step} of {plan.m})"
    for i in intercepts_of(settings, plan, step, speed, drone, plan.m):
        if i.step == l:
            return i
    if isinstance(drone, Sequence) and len(drone) != 1:
        return f"none of the {len(drone)} free drones can reach step {l} in time on its battery"
    if isinstance(drone, Sequence):
        drone = drone[0]
    if drone is not None:
        f = feasibility(drone, step, plan.step_length / speed, [l], plan.points[[l]])
        if not f.in_time[0]:
            return (
                f"the drone cannot reach step {l} before the robot does "
                f"({f.flight_s[0]:.0f} s of flight, the robot {f.robot_s[0]:.0f} s)"
            )
        return f"not enough battery to assist at step {l} and return home with the reserve"
    return f"the helper cannot reach step {l} in time or within its range"


def score_table(
    settings: CoordinatorSettings,
    table: VoaTable,
    plan: Plan,
    step: int,
    intercepts: Sequence[Intercept],
) -> dict[Kind, KindScores]:
    """Normalisation now, VOA from ``table``: the scores at ``intercepts`` (from
    :func:`intercepts_of`, all in the table) of a robot at ``step`` (≥ ``table.step``, its
    belief following the table's prediction)."""
    steps = [i.step for i in intercepts]
    flights = [i.flight_s for i in intercepts]
    remaining = table.expected_cost(step)
    kinds: dict[Kind, KindScores] = {}
    # Only the kinds the table has: a policy that adds one makes the table stale, but a
    # belief may be scored before the pipeline has seen that.
    for kind in (k for k in settings.kinds if k in table.voa):
        voa = [float(table.voa[kind][l]) for l in steps]
        score = normalise(
            settings.normalisation,
            voa,
            path_length=plan.length,
            remaining_cost=remaining,
            flight_s=flights,
        )
        # Validated in one call from plain values: per belief, the cheapest way to the model.
        kinds[kind] = KindScores.model_validate(
            {
                "expected_cost": remaining,
                "path_length": plan.length,
                "candidates": [
                    {"step": st, "flight_s": f, "voa": v, "score": sc}
                    for st, f, v, sc in zip(steps, flights, voa, score, strict=True)
                ],
            }
        )
    return kinds


def after_relocation_job(job: TableJob, l1: int, steps: Iterable[int]) -> TableJob:
    """The job of a table of second assists (§13): ``job``'s plan, noise, policy and fixes,
    from the belief a relocation at ``l1`` leaves — at step ``l1``, covariance zero — at the
    ``steps`` after it."""
    zero: Cov = ((0.0, 0.0), (0.0, 0.0))
    return replace(
        job,
        step=l1,
        cov=zero,
        seq=0,
        steps=tuple(l for l in steps if l > l1),
        fill_of=None,
        piece=True,
        after=l1,
    )


def followup_scores(
    settings: CoordinatorSettings, table: VoaTable, plan: Plan, speed: float
) -> tuple[FollowUp, ...]:
    """Second assists after the relocation at ``table.step`` (a table from
    :func:`after_relocation_job`), scored by the policy: the path's length, the expected
    remaining cost from that zero belief, or the flight from the relocation's intercept (the
    drone is there), at the helper's ``speed``."""
    l1 = table.step
    steps = [l for l in range(l1 + 1, plan.m) if all(np.isfinite(v[l]) for v in table.voa.values())]
    if not steps:
        return ()
    p1 = plan.points[l1]
    flights = [float(np.hypot(*(plan.points[l] - p1))) / speed for l in steps]
    out: list[FollowUp] = []
    for kind in (k for k in settings.kinds if k in table.voa):
        voa = [float(table.voa[kind][l]) for l in steps]
        score = normalise(
            settings.normalisation,
            voa,
            path_length=plan.length,
            remaining_cost=table.expected_cost(l1),
            flight_s=flights,
        )
        out += [
            FollowUp(Scored(table.robot_id, kind, l, v, sc), l1)
            for l, v, sc in zip(steps, voa, score, strict=True)
        ]
    return tuple(out)


def best_candidate(scores: RobotScores, current_step: int, threshold: float) -> Scored | None:
    """The robot's candidate a decision would pick: the best one still ahead of it and
    strictly above ``threshold`` (what ``choose`` finds among this robot's candidates)."""
    if current_step == scores.belief.step:
        best = scores.best_ahead  # the usual case: scored from the robot's latest step
    else:
        best = next((c for c in scores.ranked if c.step > current_step), None)
    # Ranked by score: the first candidate ahead is the best one ahead.
    if best is None or best.score is None or not best.score > threshold:
        return None
    return best
