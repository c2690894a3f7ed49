"""The flight planner's inputs from the service's state, and its answer as records (§13).

Pure functions over snapshots the deciding code takes under the lock: the drones as
:class:`~coordinator.decide.planner.Drone` (a free one from where it is now; a busy one from
the intercept of its job, once the robot gets there; a charging one from home, once full),
and the fleet's scored candidates as :class:`~coordinator.decide.planner.Candidate` (the
time a robot reaches a step from its latest belief, on the clock the drones fly on).  The
planner itself (``coordinator/decide/planner.py``) knows nothing of the service.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, replace

from coordinator.decide.normalise import Scored, choice_key
from coordinator.decide.planner import Candidate, Drone, Flight, PlanResult
from coordinator.decide.scoring import RobotScores
from coordinator.service.fleet import RobotView
from coordinator.service.shared import HelperView
from coordinator.settings import CoordinatorSettings
from drone.feasibility import DroneState
from robots.wire.protocol import FlightPlanParams, PlannedVisit

#: A landed drone this close to its home (map metres) is on its charger.
HOME_TOL_M = 2.0


@dataclass(frozen=True)
class Availability:
    """When a drone can start its next flight (seconds from now) and the flight time its
    battery then holds; ``charging``: landed at home, charging to full first."""

    from_s: float
    battery_s: float
    charging: bool = False


def availability(state: DroneState, settings: CoordinatorSettings) -> Availability:
    """A free drone's availability: now with the battery it reports, or — landed at home
    below ``helper_recharge_pct`` with a charge rate configured — once charged to full
    (``helper_charge_rate`` percent per simulated minute)."""
    capacity = settings.helper_battery_s
    pct = 100.0 * state.battery_left_s / capacity
    home = math.dist(state.position, state.home) <= HOME_TOL_M
    rate = settings.helper_charge_rate
    if state.landed and home and rate > 0 and pct < settings.helper_recharge_pct:
        return Availability(60.0 * (100.0 - pct) / rate, capacity, charging=True)
    return Availability(0.0, state.battery_left_s)


def step_seconds(view: RobotView) -> float:
    """Simulated seconds the robot takes per step of its plan."""
    assert view.plan is not None
    return view.plan.plan.step_length / view.plan.msg.speed


def planner_drone(
    helper: HelperView, settings: CoordinatorSettings, job_robot: RobotView | None
) -> tuple[Drone, bool] | None:
    """``helper`` for the planner, and whether it can be sent now (free and not charging);
    None when it has no state (no link or position) or its job's robot is not known.

    A busy drone is planned from its job's intercept ``p_l``, free once the robot reaches
    step ``l``, with the battery it will have left after hovering until then."""
    state = helper.state
    if state is None:
        return None
    drone = Drone.from_state(helper.id, state)
    if helper.busy is None:
        a = availability(state, settings)
        if a.charging:  # at home, full once charged
            charged = replace(
                drone, position=state.home, battery_s=a.battery_s, available_from_s=a.from_s
            )
            return charged, False
        return drone, True
    d = helper.busy
    if job_robot is None or job_robot.plan is None or job_robot.belief is None:
        return None
    points = job_robot.plan.plan.points
    if not 0 <= d.step < len(points):
        return None
    wait = max(0, d.step - job_robot.belief.step) * step_seconds(job_robot)
    x, y = (float(v) for v in points[d.step])
    free_at = max(wait, math.dist(state.position, (x, y)) / state.cruise_speed_mps)
    drone = replace(
        drone,
        position=(x, y),
        battery_s=max(0.0, state.battery_left_s - free_at),
        takeoff_overhead_s=0.0,  # in the air already
        available_from_s=free_at,
    )
    return drone, False


def planner_candidates(
    entries: Iterable[tuple[RobotScores, RobotView]], threshold: float
) -> list[Candidate]:
    """Each robot's scored candidates ahead of its latest belief and strictly above
    ``threshold``, one per step — the best-ranked kind there: a plan assists a robot at most
    once (and once more after a relocation), so the other kind at the same step and time
    could never be the better choice — and its second assists after its best relocation
    candidate (§13), one per step likewise."""
    out: list[Candidate] = []
    for scores, view in entries:
        assert view.plan is not None and view.belief is not None
        step, step_s = view.belief.step, step_seconds(view)
        points = view.plan.plan.points
        seen: set[int] = set()
        for c in scores.ranked:  # best first
            if c.step <= step or c.step in seen or c.score is None or not c.score > threshold:
                continue
            seen.add(c.step)
            x, y = (float(v) for v in points[c.step])
            out.append(
                Candidate(
                    c.robot_id, c.kind, c.step, c.score, c.voa, (x, y), (c.step - step) * step_s
                )
            )
        seconds = sorted(
            (f for f in scores.followups if f.after > step), key=lambda f: choice_key(f.scored)
        )
        taken: set[int] = set()
        for f in seconds:
            c = f.scored
            if c.step in taken or c.score is None or not c.score > threshold:
                continue
            taken.add(c.step)
            x, y = (float(v) for v in points[c.step])
            out.append(
                Candidate(
                    c.robot_id,
                    c.kind,
                    c.step,
                    c.score,
                    c.voa,
                    (x, y),
                    (c.step - step) * step_s,
                    after=f.after,
                )
            )
    return out


def first_visits(result: PlanResult, sendable: dict[str, bool]) -> list[tuple[Flight, Scored]]:
    """The first assist of each flight whose drone can be sent now, in drone order — not a
    second assist: its robot's relocation has not happened yet (the plan after it will
    send it, from the belief the robot then reports)."""
    out = []
    for flight in result.flights:
        if flight.visits and flight.visits[0].candidate.after is not None:
            continue
        if flight.visits and sendable.get(flight.drone_id, False):
            out.append((flight, flight.visits[0].candidate.scored()))
    return out


def flight_params(result: PlanResult, flight: Flight, drones: int) -> FlightPlanParams:
    """What a decision record says of the plan its assist came from."""
    return FlightPlanParams(
        sequence=[
            PlannedVisit(
                robot_id=v.candidate.robot_id,
                kind=v.candidate.kind,
                step=v.candidate.step,
                voa=v.candidate.voa,
                score=v.candidate.score,
                time_s=v.candidate.time_s,
                after=v.candidate.after,
            )
            for v in flight.visits
        ],
        objective=result.objective,
        greedy_objective=result.greedy_objective,
        solver=result.solver,
        optimal=result.optimal,
        drones=drones,
        candidates=result.n_candidates,
        elapsed_s=result.elapsed_s,
    )


def sendable_helpers(helpers: Iterable[HelperView], held: Iterable[str]) -> list[HelperView]:
    """The drones that can take a job now: free, with a state, and not held by a decision
    chosen but not handed over yet (``held``: their ids)."""
    taken = set(held)
    return [h for h in helpers if h.free is not None and h.id not in taken]


def serving_drone(
    helpers: Iterable[HelperView], view: RobotView, step: int, settings: CoordinatorSettings
) -> str | None:
    """Of ``helpers`` (free), the one that reaches step ``step`` of ``view``'s robot soonest,
    in time and on its battery (None: none can)."""
    from coordinator.decide.scoring import intercepts_of

    assert view.plan is not None and view.belief is not None
    best: tuple[float, str] | None = None
    for h in helpers:
        assert h.free is not None
        plan, b = view.plan, view.belief
        for i in intercepts_of(settings, plan.plan, b.step, plan.msg.speed, h.free, plan.plan.m):
            if i.step == step and (best is None or i.flight_s < best[0]):
                best = (i.flight_s, h.id)
    return None if best is None else best[1]
