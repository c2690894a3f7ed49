"""From raw VOA to one decision (spec voa-model.md §10): feasibility, normalisation, choice.

Pure functions, no I/O: the service calls them with what it knows, and a test (or an
operator explaining a decision) calls them again with the inputs stored in the decision
record and gets the same answer.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from coordinator.settings import KindName, Strategy
from drone.feasibility import DroneState, feasibility
from robots.model.motion import Plan

STRATEGIES: tuple[Strategy, ...] = ("none", "path_length", "remaining_cost", "per_flight_second")
#: ``per_flight_second`` divides by at least this many seconds, so that a helper already at
#: the intercept does not turn a tiny VOA into an infinite score.
MIN_FLIGHT_S = 1.0


@dataclass(frozen=True)
class HelperConfig:
    """The assisting drone as the decision sees it: where it waits, how fast and how far
    it flies (``range_m`` is an out-and-back budget: it must come home)."""

    home: tuple[float, float]
    speed: float
    range_m: float


@dataclass(frozen=True)
class Intercept:
    step: int
    flight_s: float


def candidate_lattice(m: int, max_candidates: int) -> list[int]:
    """The steps of a plan of ``m`` steps that may be candidates: every interior step when
    there are at most ``max_candidates``, else that many spread evenly from step 1 to m − 1.

    Fixed by the plan, not by where the robot is now (as the paper's 15 candidates are): the
    candidates of a later belief are the same steps, minus those passed or out of reach, so the
    robot's VOA table computed once at the lattice serves every belief that follows it."""
    if m - 1 <= max_candidates:
        return list(range(1, m))
    if max_candidates == 1:
        return [m // 2]
    return sorted({1 + round(i * (m - 2) / (max_candidates - 1)) for i in range(max_candidates)})


def _on_lattice(out: list[Intercept], m: int, max_candidates: int) -> list[Intercept]:
    if m - 1 <= max_candidates:
        return out
    lattice = set(candidate_lattice(m, max_candidates))
    return [i for i in out if i.step in lattice]


def feasible_intercepts(
    plan: Plan, current_step: int, robot_speed: float, helper: HelperConfig, max_candidates: int
) -> list[Intercept]:
    """Future steps ``l`` with ``c < l < m`` that the helper reaches no later than the robot
    (flight time to ``p_l`` ≤ robot time to step ``l``) and within its range, among the
    plan's :func:`candidate_lattice` of ``max_candidates`` steps (the engine's cost grows with
    their number)."""
    step_s = plan.length / plan.m / robot_speed
    home = np.asarray(helper.home, dtype=np.float64)
    steps = np.arange(current_step + 1, plan.m)
    dist = np.hypot(*(plan.points[steps] - home).T)
    flight = dist / helper.speed
    ok = (flight <= (steps - current_step) * step_s) & (2.0 * dist <= helper.range_m)
    out = [Intercept(int(l), float(f)) for l, f in zip(steps[ok], flight[ok], strict=True)]
    return _on_lattice(out, plan.m, max_candidates)


def drone_intercepts(
    plan: Plan,
    current_step: int,
    robot_speed: float,
    drone: DroneState | Sequence[DroneState],
    max_candidates: int,
) -> list[Intercept]:
    """Like :func:`feasible_intercepts`, from the drones' real state: steps ``c < l < m``
    whose ``p_l`` a drone reaches from where it is before the robot reaches step ``l``, and
    within its battery (drone/feasibility.py), among the plan's :func:`candidate_lattice`.
    With several drones a step is open when one of them can serve it, its flight time the
    shortest of theirs (docs/model.md §13).  The robot's step takes ``step_length / speed``
    simulated seconds, the clock the drones fly on too."""
    drones = [drone] if isinstance(drone, DroneState) else list(drone)
    steps = np.arange(current_step + 1, plan.m, dtype=np.int64)
    if steps.size == 0 or not drones:
        return []
    best = np.full(steps.size, np.inf)
    for d in drones:
        f = feasibility(d, current_step, plan.step_length / robot_speed, steps, plan.points[steps])
        best = np.where(f.eligible, np.minimum(best, f.flight_s), best)
    out = [Intercept(int(l), float(t)) for l, t in zip(steps, best, strict=True) if np.isfinite(t)]
    return _on_lattice(out, plan.m, max_candidates)


def normalise(
    strategy: Strategy,
    voa: Sequence[float],
    *,
    path_length: float,
    remaining_cost: float,
    flight_s: Sequence[float],
) -> list[float | None]:
    """Normalised scores per candidate; ``None`` where the strategy is undefined
    (``remaining_cost`` when the expected remaining cost is not positive)."""
    if strategy == "none":
        return [float(v) for v in voa]
    if strategy == "path_length":
        return [float(v) / path_length for v in voa]
    if strategy == "remaining_cost":
        if not remaining_cost > 0:
            return [None for _ in voa]
        return [float(v) / remaining_cost for v in voa]
    if strategy == "per_flight_second":
        return [float(v) / max(float(t), MIN_FLIGHT_S) for v, t in zip(voa, flight_s, strict=True)]
    raise ValueError(f"unknown normalisation {strategy!r} (use one of {', '.join(STRATEGIES)})")


@dataclass(frozen=True)
class Scored:
    """One (robot, kind, candidate step) with its raw VOA and normalised score."""

    robot_id: str
    kind: KindName
    step: int
    voa: float
    score: float | None


def choice_key(c: Scored) -> tuple[float, str, int, str]:
    # Highest score first; ties to the lowest robot id (string order: ids are opaque), then
    # the earliest step, then the kind name so the choice never depends on input order.
    assert c.score is not None
    return (-c.score, c.robot_id, c.step, c.kind)


def choose(
    candidates: Iterable[Scored],
    threshold: float,
    busy_robots: Iterable[str] = (),
    helpers_free: int = 1,
) -> Scored | None:
    """The candidate with the highest score strictly above ``threshold`` among robots without
    an active decision, or ``None`` (also when no helper is free)."""
    if helpers_free < 1:
        return None
    busy = set(busy_robots)
    eligible = [
        c
        for c in candidates
        if c.robot_id not in busy
        and c.score is not None
        and math.isfinite(c.score)
        and c.score > threshold
    ]
    return min(eligible, key=choice_key) if eligible else None
