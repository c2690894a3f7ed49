"""One robot's VOA scores: what the service computes per belief (pure, picklable).

A :class:`ScoreJob` is everything the engine needs about one robot — its plan, noise, speed,
current step and covariance, and the helper's state when a drone is attached — and nothing
the engine does not (no bus, no lock), so it can be scored in this process or shipped to a
worker process (``coordinator/voa_pool.py``) alike.  :func:`score_job` turns it into
:class:`KindScores` per assistance kind; the service wraps those in :class:`RobotScores`
with the belief they came from.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np

from coordinator.costmap import CostMap
from coordinator.fleet import RobotView
from coordinator.normalise import (
    Helper,
    Intercept,
    Scored,
    choice_key,
    drone_intercepts,
    feasible_intercepts,
    normalise,
)
from coordinator.settings import CoordinatorSettings
from drone.feasibility import Helper as DroneHelper
from robots.motion import MotionNoise, Plan


@dataclass(frozen=True)
class KindScores:
    expected_cost: float
    path_length: float
    steps: list[int]
    flight_s: list[float]
    voa: list[float]
    score: list[float | None]


@dataclass(frozen=True)
class RobotScores:
    robot_id: str
    plan_id: str
    belief: dict[str, Any]
    computed_at: float
    kinds: dict[str, KindScores]
    #: This robot's part of a decision record, as JSON (``coordinator/records.py``).
    fragment: bytes = b""

    @cached_property
    def ranked(self) -> tuple[Scored, ...]:
        """Every candidate with a finite score, best first in the order of
        :func:`coordinator.normalise.choose` (score, then robot id, step, kind)."""
        out = [
            Scored(self.robot_id, kind, step, v, sc)
            for kind, ks in self.kinds.items()
            for step, v, sc in zip(ks.steps, ks.voa, ks.score, strict=True)
            if sc is not None and math.isfinite(sc)
        ]
        return tuple(sorted(out, key=choice_key))

    @cached_property
    def best_ahead(self) -> Scored | None:
        """The best-ranked candidate beyond the step these scores were computed at."""
        step = self.belief.get("step", -1)
        return next((c for c in self.ranked if c.step > step), None)


@dataclass(frozen=True)
class ScoreJob:
    robot_id: str
    plan_id: str
    plan: Plan
    noise: MotionNoise
    speed: float
    step: int
    cov: tuple[tuple[float, float], tuple[float, float]]
    #: The drone's real state; None: the configured helper decides feasibility.
    drone: DroneHelper | None = None


@dataclass(frozen=True)
class ScoreResult:
    robot_id: str
    plan_id: str
    kinds: dict[str, KindScores] | None
    #: Engine seconds per kind computed (for the histogram).
    seconds: tuple[float, ...] = ()
    #: Why no scores came back: the engine refused the inputs (a ModelError or MapError)
    #: or, with ``worker_died``, the process scoring it died; None on success.
    error: str | None = None
    worker_died: bool = False


def job_of(view: RobotView, drone: DroneHelper | None = None) -> ScoreJob | None:
    """The job for a robot's latest belief (None without a plan or a belief)."""
    if view.plan is None or view.belief is None:
        return None
    b, cov = view.belief, view.belief.cov
    return ScoreJob(
        view.robot_id,
        view.plan.msg.plan_id,
        view.plan.plan,
        view.plan.noise,
        view.plan.msg.speed,
        b.step,
        ((cov[0][0], cov[0][1]), (cov[1][0], cov[1][1])),
        drone,
    )


def score_job(settings: CoordinatorSettings, cmap: CostMap, job: ScoreJob) -> ScoreResult:
    """VOA of every enabled kind over the feasible candidates of one robot.  With
    ``job.drone`` feasibility is drone/feasibility.py's; else the configured helper's.

    The engine takes the belief as centred on the plan (spec §3: x_c ~ N(p_c, Σ_c)); the
    reported mean is recorded with the decision but does not enter the VOA."""
    from coordinator.engine import Belief, compute_voa

    intercepts: list[Intercept]
    if job.drone is not None:
        intercepts = drone_intercepts(
            job.plan, job.step, job.speed, job.drone, settings.max_candidates
        )
    else:
        helper = Helper(settings.helper_home, settings.helper_speed, settings.helper_range)
        intercepts = feasible_intercepts(
            job.plan, job.step, job.speed, helper, settings.max_candidates
        )
    steps = [i.step for i in intercepts]
    flights = [i.flight_s for i in intercepts]
    kinds: dict[str, KindScores] = {}
    seconds: list[float] = []
    belief = Belief(job.step, np.asarray(job.cov, dtype=np.float64))
    for kind in settings.kinds:
        if not steps:
            kinds[kind] = KindScores(0.0, job.plan.length, [], [], [], [])
            continue
        t0 = time.perf_counter()
        try:
            result = compute_voa(
                cmap,
                job.plan,
                job.noise,
                kind,
                steps,
                belief=belief,
                method=settings.localization_method,
            )
        except ValueError as exc:  # ModelError / MapError are ValueErrors
            return ScoreResult(job.robot_id, job.plan_id, None, tuple(seconds), str(exc))
        seconds.append(time.perf_counter() - t0)
        voa = [float(v) for v in result.voa]
        score = normalise(
            settings.normalisation,
            voa,
            path_length=job.plan.length,
            remaining_cost=result.expected_cost,
            flight_s=flights,
        )
        kinds[kind] = KindScores(result.expected_cost, job.plan.length, steps, flights, voa, score)
    return ScoreResult(job.robot_id, job.plan_id, kinds, tuple(seconds))


def same_inputs(scores: RobotScores, view: RobotView) -> bool:
    """Whether ``view``'s belief gives the very VOA ``scores`` holds: same plan, step and
    covariance (the mean, seq and stamp do not enter the VOA)."""
    b, plan = view.belief, view.plan
    if b is None or plan is None or scores.plan_id != plan.msg.plan_id:
        return False
    return bool(
        scores.belief.get("step") == b.step
        and scores.belief.get("cov") == b.model_dump(by_alias=True)["cov"]
    )


def best_candidate(scores: RobotScores, current_step: int, threshold: float) -> Scored | None:
    """The robot's candidate a decision would pick: the best one still ahead of it and
    strictly above ``threshold`` (what ``choose`` finds among this robot's candidates)."""
    if current_step == scores.belief.get("step"):
        best = scores.best_ahead  # the usual case: scored from the robot's latest step
    else:
        best = next((c for c in scores.ranked if c.step > current_step), None)
    # Ranked by score: the first candidate ahead is the best one ahead.
    if best is None or best.score is None or not best.score > threshold:
        return None
    return best
