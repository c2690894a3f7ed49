"""``voa fleet-bench``: the fleet planner against today's greedy policy and no assistance,
by *realised* cost from paired simulations (docs/fleet-bench.md).

Pure and seeded, no processes, no bus. A :class:`Scenario` is a cost map (the paper's random
map with paper paths, or a floor plan with free-space paths), N robots with plans and motion
noise, and K drones. For each robot the VOA of relocation and localization at its candidate
steps is computed once (:func:`coordinator.voa.engine.compute_voa`; it does not depend on the
policy), scored by §10's ``path_length`` normalisation and turned into planner candidates:
step ``l`` is reached at ``t_l = l·s / v_robot`` at the intercept ``p_l``. Each policy gives a
plan — ``none`` (no flights), ``greedy`` (:mod:`coordinator.decide.planner`'s greedy baseline:
today's one-at-a-time choice applied repeatedly) and ``planner`` (``planner.plan``) — which
assigns each robot at most one assist.

**Paired runs.** Every robot draws its noise once per run (its own seeded stream), and every
policy is driven with the same draws (common random numbers): a robot's unassisted cost per
run and its cost when assisted by (kind, l) are computed on the same noise with the machinery
of the AECD (:mod:`coordinator.voa.aecd`, §8: relocation puts the robot on ``p_l`` before step
``l`` is counted; localization drives the corrective path, then the rest of the plan with the
same noise). A policy's cost in a run is the sum over robots of the cost of the option it gave
each robot, so a robot no policy assists costs exactly the same under all three, and the mean
assisted-minus-unassisted difference of one candidate is its AECD (whose expectation is its
VOA). Reductions are paired differences over runs, with Student-t intervals at
:data:`CONFIDENCE`; per drone flight hour and per battery cycle divide by the plan's flight
time (take-off to home) and battery used over capacity, which are fixed by the plan.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray
from scipy.stats import t as student_t

from coordinator.decide.planner import EXACT_MAX_VARS, Candidate, Drone, Flight, plan, plan_bench
from coordinator.settings import KindName
from coordinator.voa.aecd import _localized_cost, simulate_unassisted
from coordinator.voa.engine import Belief, compute_voa
from robots.model.costmap import CostMap
from robots.model.motion import MotionNoise, Plan, paper_candidates

FloatArray = NDArray[np.float64]
PolicyName = Literal["none", "greedy", "planner"]
POLICIES: tuple[PolicyName, ...] = ("none", "greedy", "planner")
KINDS: tuple[KindName, ...] = ("relocation", "localization")
#: Confidence level of every interval.
CONFIDENCE = 0.99
Option = tuple[KindName, int]  # (kind, step) of a robot's one assist


@dataclass(frozen=True)
class Robot:
    id: str
    plan: Plan
    noise: MotionNoise
    speed: float  # m/s along the plan


@dataclass(frozen=True)
class Scenario:
    name: str
    cmap: CostMap
    robots: tuple[Robot, ...]
    drones: tuple[Drone, ...]
    #: Full battery (s) of each drone, for battery cycles (the drones start full).
    capacity_s: tuple[float, ...]
    service_s: float
    threshold: float = 0.0


def paper_scenario(
    seed: int,
    robots: int = 8,
    drones: int = 2,
    *,
    delta_sigma: float = 0.2,
    robot_speed: tuple[float, float] = (0.4, 0.6),
    drone_speed: float = 5.0,
    battery_s: float = 300.0,
    reserve_s: float = 30.0,
    overhead_s: float = 5.0,
    service_s: float = 10.0,
) -> Scenario:
    """The paper's random map (100 × 100 cells of 1 m, seed ``seed``), robots on paper
    paths (1 m steps, ΔΣ = ``delta_sigma``), drones homed around the centre."""
    from robots.model.mapgen import paper_path, paper_random_map

    rng = np.random.default_rng([seed, 16])
    cmap = CostMap(paper_random_map(seed))
    fleet = []
    for i in range(robots):
        a, b = paper_path(rng)
        fleet.append(
            Robot(
                f"r{i + 1:02d}",
                Plan.from_waypoints([a, b], 1.0),
                MotionNoise.isotropic(delta_sigma),
                float(rng.uniform(*robot_speed)),
            )
        )
    helpers = _drones(rng, drones, (30.0, 70.0), drone_speed, battery_s, reserve_s, overhead_s)
    return Scenario(f"paper:{seed}", cmap, tuple(fleet), helpers, (battery_s,) * drones, service_s)


def floorplan_scenario(
    seed: int,
    robots: int = 8,
    drones: int = 2,
    *,
    size_m: float = 20.0,
    length_m: float = 20.0,
    step_length: float = 0.25,
    noise_per_m: float = 0.2,
    robot_speed: tuple[float, float] = (0.4, 0.6),
    drone_speed: float = 2.0,
    battery_s: float = 120.0,
    reserve_s: float = 10.0,
    overhead_s: float = 2.0,
    service_s: float = 4.0,
) -> Scenario:
    """A floor plan (``size_m`` square at 0.05 m, seed ``seed``, unknown outside = 0.5),
    robots on free-space paths ``length_m`` long (steps of ``step_length``, ΔΣ =
    ``noise_per_m`` per metre as robots/sim/scenario.py), drones homed inside it."""
    from robots.model.mapgen import FreeSpace, floorplan_map

    cmap = CostMap(floorplan_map(seed, (size_m, size_m)), 0.05, outside_cost=0.5)
    space = FreeSpace.of(cmap)
    rng = np.random.default_rng([seed, 17])
    fleet = []
    for i in range(robots):
        w = space.path(np.random.default_rng([seed, i]), length_m)
        fleet.append(
            Robot(
                f"r{i + 1:02d}",
                Plan.from_waypoints(w, step_length),
                MotionNoise.isotropic(noise_per_m * step_length),
                float(rng.uniform(*robot_speed)),
            )
        )
    lo, hi = 0.3 * size_m, 0.7 * size_m
    helpers = _drones(rng, drones, (lo, hi), drone_speed, battery_s, reserve_s, overhead_s)
    return Scenario(
        f"floorplan:{seed}", cmap, tuple(fleet), helpers, (battery_s,) * drones, service_s
    )


def _drones(
    rng: np.random.Generator,
    k: int,
    box: tuple[float, float],
    speed: float,
    battery_s: float,
    reserve_s: float,
    overhead_s: float,
) -> tuple[Drone, ...]:
    out = []
    for i in range(k):
        home = (float(rng.uniform(*box)), float(rng.uniform(*box)))
        out.append(Drone(f"d{i + 1}", home, home, speed, battery_s, reserve_s, overhead_s))
    return tuple(out)


# -- VOA, candidates, plans ----------------------------------------------------------------


@dataclass(frozen=True)
class RobotVoa:
    steps: list[int]
    voa: dict[KindName, FloatArray]
    expected_cost: float


def robot_voa(cmap: CostMap, robot: Robot) -> RobotVoa:
    """VOA of both kinds at the robot's paper candidate steps, from its start (step 0)."""
    steps = paper_candidates(robot.plan.m)
    voa: dict[KindName, FloatArray] = {}
    cost = math.nan
    for kind in KINDS:
        res = compute_voa(cmap, robot.plan, robot.noise, kind, steps)
        voa[kind] = res.voa
        cost = res.expected_cost
    return RobotVoa(steps, voa, cost)


def candidates(scenario: Scenario, voas: Sequence[RobotVoa]) -> list[Candidate]:
    """§10 ``path_length`` scores with the intercept ``p_l`` and ``t_l = l·s / v``."""
    out = []
    for robot, rv in zip(scenario.robots, voas, strict=True):
        pace = robot.plan.step_length / robot.speed
        for kind in KINDS:
            for l, v in zip(rv.steps, rv.voa[kind].tolist(), strict=True):
                p = robot.plan.points[l]
                out.append(
                    Candidate(
                        robot.id,
                        kind,
                        l,
                        v / robot.plan.length,
                        v,
                        (float(p[0]), float(p[1])),
                        l * pace,
                        scenario.service_s,
                    )
                )
    return out


def policy_flights(
    scenario: Scenario,
    cands: Sequence[Candidate],
    *,
    max_assists: int | None = None,
    time_budget_s: float = 0.5,
    exact_max_vars: int | None = None,
    seed: int = 0,
) -> tuple[dict[PolicyName, tuple[Flight, ...]], dict[str, Any]]:
    """Each policy's flights (``none``: empty), and what the planner reported."""
    res = plan(
        scenario.drones,
        cands,
        scenario.threshold,
        max_assists=max_assists,
        time_budget_s=time_budget_s,
        seed=seed,
        exact_max_vars=EXACT_MAX_VARS if exact_max_vars is None else exact_max_vars,
    )
    empty = tuple(Flight(d.id, (), 0.0, 0.0, 0.0, 0.0) for d in scenario.drones)
    info: dict[str, Any] = {
        "solver": res.solver,
        "optimal": res.optimal,
        "objective": res.objective,
        "greedy_objective": res.greedy_objective,
        "n_candidates": res.n_candidates,
        "n_vars": res.n_vars,
        "plan_s": res.elapsed_s,
    }
    return {"none": empty, "greedy": res.greedy, "planner": res.flights}, info


def assignment(flights: Sequence[Flight]) -> dict[str, Option]:
    """Robot id → its one assist (kind, step) in these flights."""
    out: dict[str, Option] = {}
    for f in flights:
        for v in f.visits:
            c = v.candidate
            if c.robot_id in out:
                raise ValueError(f"robot {c.robot_id} is assisted twice")
            out[c.robot_id] = (c.kind, c.step)
    return out


# -- paired simulation ---------------------------------------------------------------------


def simulate_robot(
    cmap: CostMap, robot: Robot, options: Sequence[Option], runs: int, seed: Sequence[int]
) -> tuple[FloatArray, dict[Option, FloatArray]]:
    """Per run (one noise draw, stream ``seed``) the robot's executed cost of steps 1…m
    unassisted, and with each option (§8's paired runs: the same noise for all)."""
    plan_, noise = robot.plan, robot.noise
    rng = np.random.default_rng(list(seed))
    z = rng.standard_normal((runs, plan_.m, 2))
    z0 = rng.standard_normal((runs, 2))
    x = simulate_unassisted(plan_, noise, z, Belief(), z0)
    offset = float(np.linalg.norm(x - plan_.points[None], axis=2).max())
    longest = int(np.ceil(offset / plan_.step_length)) + 1
    zc = rng.standard_normal((runs, longest, 2))  # drawn whatever the options: same streams
    cost = cmap.lookup(x)  # (runs, m+1)
    before = np.concatenate([np.zeros((runs, 1)), np.cumsum(cost, axis=1)], axis=1)
    unassisted = before[:, -1] - cost[:, 0]  # steps 1…m
    out: dict[Option, FloatArray] = {}
    for kind, l in options:
        if kind == "relocation":
            after = cmap.lookup(x[:, l:] - (x[:, l] - plan_.points[l])[:, None]).sum(axis=1)
            out[(kind, l)] = before[:, l] - cost[:, 0] + after
        elif kind == "localization":
            after = _localized_cost(cmap, noise, plan_.points[l], plan_.step_length, x[:, l:], zc)
            out[(kind, l)] = before[:, l + 1] - cost[:, 0] + after
        else:
            raise ValueError(f"fleet-bench simulates relocation and localization, not {kind}")
    return unassisted, out


@dataclass(frozen=True)
class Interval:
    mean: float
    lo: float
    hi: float
    stderr: float

    @classmethod
    def of(cls, samples: FloatArray, scale: float = 1.0) -> Interval:
        n = samples.size
        mean = float(samples.mean())
        se = float(samples.std(ddof=1) / math.sqrt(n)) if n > 1 else math.inf
        half = float(student_t.ppf(0.5 + CONFIDENCE / 2, n - 1)) * se if n > 1 else math.inf
        return cls(mean * scale, (mean - half) * scale, (mean + half) * scale, se * abs(scale))

    def text(self, digits: int = 3) -> str:
        return f"{self.mean:.{digits}f} [{self.lo:.{digits}f}, {self.hi:.{digits}f}]"


def _ratio(a: float, b: float) -> float:
    return a / b if b != 0 else math.nan


@dataclass
class PolicyResult:
    name: PolicyName
    assists: int
    planned_voa: float  # Σ VOA of the planned assists (the expected reduction)
    flight_s: float
    battery_cycles: float
    cost: Interval
    reduction: Interval  # cost(none) − cost(policy), paired
    per_flight_hour: Interval
    per_cycle: Interval


@dataclass
class BenchResult:
    scenario: str
    robots: int
    drones: int
    runs: int
    planner: dict[str, Any]
    policies: dict[PolicyName, PolicyResult]
    planner_minus_greedy: Interval  # cost(greedy) − cost(planner), paired
    ratios: dict[str, float]
    elapsed_s: float
    #: Per policy, each run's cost per robot (runs, N) — kept for tests, not printed.
    robot_costs: dict[PolicyName, FloatArray] = field(default_factory=dict, repr=False)

    def as_dict(self) -> dict[str, object]:
        def iv(i: Interval) -> dict[str, float]:
            return {"mean": i.mean, "lo": i.lo, "hi": i.hi, "stderr": i.stderr}

        return {
            "scenario": self.scenario,
            "robots": self.robots,
            "drones": self.drones,
            "runs": self.runs,
            "confidence": CONFIDENCE,
            "planner": self.planner,
            "policies": {
                n: {
                    "assists": p.assists,
                    "planned_voa": p.planned_voa,
                    "flight_s": p.flight_s,
                    "battery_cycles": p.battery_cycles,
                    "cost": iv(p.cost),
                    "reduction": iv(p.reduction),
                    "per_flight_hour": iv(p.per_flight_hour),
                    "per_cycle": iv(p.per_cycle),
                }
                for n, p in self.policies.items()
            },
            "planner_minus_greedy": iv(self.planner_minus_greedy),
            "ratios": self.ratios,
            "elapsed_s": self.elapsed_s,
        }


def evaluate(
    scenario: Scenario,
    runs: int = 2000,
    seed: int = 0,
    *,
    max_assists: int | None = None,
    time_budget_s: float = 0.5,
    exact_max_vars: int | None = None,
    log: Callable[[str], None] | None = None,
    voas: Sequence[RobotVoa] | None = None,
) -> BenchResult:
    """Plan with each policy and simulate ``runs`` paired runs (module docstring)."""
    if runs < 2:
        raise ValueError(f"runs must be ≥ 2, got {runs}")
    say = log or (lambda _m: None)
    t0 = time.perf_counter()
    if voas is None:
        voas = []
        for i, r in enumerate(scenario.robots):
            say(
                f"{scenario.name}: VOA of robot {r.id} ({i + 1}/{len(scenario.robots)}, "
                f"m = {r.plan.m})"
            )
            voas.append(robot_voa(scenario.cmap, r))
    cands = candidates(scenario, voas)
    flights, info = policy_flights(
        scenario,
        cands,
        max_assists=max_assists,
        time_budget_s=time_budget_s,
        exact_max_vars=exact_max_vars,
        seed=seed,
    )
    say(f"{scenario.name}: planned ({info['solver']}, {info['n_candidates']} candidates)")
    assigned = {p: assignment(flights[p]) for p in POLICIES}
    n = len(scenario.robots)
    costs = {p: np.zeros((runs, n)) for p in POLICIES}
    for i, r in enumerate(scenario.robots):
        options = sorted({a[r.id] for a in assigned.values() if r.id in a})
        unassisted, assisted = simulate_robot(scenario.cmap, r, options, runs, (seed, i))
        for p in POLICIES:
            opt = assigned[p].get(r.id)
            costs[p][:, i] = unassisted if opt is None else assisted[opt]
        say(f"{scenario.name}: simulated robot {r.id} ({i + 1}/{n}, {runs} runs)")
    total = {p: costs[p].sum(axis=1) for p in POLICIES}
    voa_of = {
        (r.id, kind, l): float(v)
        for r, rv in zip(scenario.robots, voas, strict=True)
        for kind in KINDS
        for l, v in zip(rv.steps, rv.voa[kind], strict=True)
    }
    results: dict[PolicyName, PolicyResult] = {}
    for p in POLICIES:
        fl = flights[p]
        flight_s = float(sum(f.home_s - f.takeoff_s for f in fl if f.visits))
        cycles = float(
            sum(f.battery_used_s / c for f, c in zip(fl, scenario.capacity_s, strict=True))
        )
        diff = total["none"] - total[p]
        results[p] = PolicyResult(
            p,
            len(assigned[p]),
            float(sum(voa_of[(rid, k, l)] for rid, (k, l) in assigned[p].items())),
            flight_s,
            cycles,
            Interval.of(total[p]),
            Interval.of(diff),
            Interval.of(diff, _ratio(3600.0, flight_s)),
            Interval.of(diff, _ratio(1.0, cycles)),
        )
    g, pl = results["greedy"], results["planner"]
    ratios = {
        "reduction": _ratio(pl.reduction.mean, g.reduction.mean),
        "per_flight_hour": _ratio(pl.per_flight_hour.mean, g.per_flight_hour.mean),
        "per_cycle": _ratio(pl.per_cycle.mean, g.per_cycle.mean),
    }
    return BenchResult(
        scenario.name,
        n,
        len(scenario.drones),
        runs,
        info,
        results,
        Interval.of(total["greedy"] - total["planner"]),
        ratios,
        time.perf_counter() - t0,
        costs,
    )


# -- the command ---------------------------------------------------------------------------


def format_result(r: BenchResult) -> str:
    pct = f"{CONFIDENCE:.0%}"
    lines = [
        f"fleet-bench {r.scenario}: {r.robots} robots, {r.drones} drones, {r.runs} paired runs, "
        f"planner {r.planner['solver']}"
        f"{' (optimal)' if r.planner['optimal'] else ''}, {r.elapsed_s:.1f} s",
        f"{'policy':<8} {'assists':>7} {'ΣVOA':>7} {'flight s':>8} {'cycles':>6} "
        f"{'cost':>8}  {'reduction [' + pct + ' CI]':<26} {'per flight h':<28} "
        f"{'per cycle':<26}",
    ]
    for p in r.policies.values():
        lines.append(
            f"{p.name:<8} {p.assists:>7d} {p.planned_voa:>7.3f} {p.flight_s:>8.1f} "
            f"{p.battery_cycles:>6.3f} {p.cost.mean:>8.3f}  {p.reduction.text():<26} "
            f"{p.per_flight_hour.text(1):<28} {p.per_cycle.text(2):<26}"
        )
    lines.append(f"planner − greedy (paired): {r.planner_minus_greedy.text()}")
    lines.append(
        "ratios planner / greedy (both against none): "
        f"reduction {r.ratios['reduction']:.3f}, per flight hour "
        f"{r.ratios['per_flight_hour']:.3f}, per battery cycle {r.ratios['per_cycle']:.3f}"
    )
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--map",
        choices=("paper", "floorplan", "both"),
        default="both",
        help="which scenario family (default both)",
    )
    parser.add_argument("--seed", type=int, default=0, help="scenario and noise seed")
    parser.add_argument("--robots", type=int, default=8, help="robots N (default 8)")
    parser.add_argument("--drones", type=int, default=2, help="drones K (default 2)")
    parser.add_argument("--runs", type=int, default=2000, help="paired runs (default 2000)")
    parser.add_argument(
        "--max-assists",
        type=int,
        default=None,
        help="cap on assists per flight for both greedy and planner",
    )
    parser.add_argument(
        "--time-budget", type=float, default=0.5, help="planner time budget, s (default 0.5)"
    )
    parser.add_argument("--quick", action="store_true", help="a smoke test: 4 robots, 200 runs")
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")


def run(args: argparse.Namespace) -> int:
    robots, runs = (4, 200) if args.quick else (args.robots, args.runs)
    maps = ("paper", "floorplan") if args.map == "both" else (args.map,)

    def log(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    out = []
    for m in maps:
        make = paper_scenario if m == "paper" else floorplan_scenario
        sc = make(args.seed, robots, args.drones)
        res = evaluate(
            sc,
            runs,
            args.seed,
            max_assists=args.max_assists,
            time_budget_s=args.time_budget,
            log=log,
        )
        out.append(res)
        if not args.json:
            print(format_result(res), flush=True)
    # The service's planning time at fleet scale (docs/model.md §13: 50 ms budget).
    log("planning time: 50 robots × 15 candidates × 3 drones …")
    timing = plan_bench(seeds=5 if args.quick else 30, quiet=args.json)
    if args.json:
        print(json.dumps({"scenarios": [r.as_dict() for r in out], "planning": timing}, indent=2))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="voa fleet-bench", description=__doc__.split("\n")[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
