"""The fleet planner (coordinator/decide/planner.py, docs/model.md §13): exact against
brute force, the heuristic never above the optimum, every flight feasible, and one drone with
one job at a time is today's choice (normalise.choose) exactly."""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

import numpy as np
import pytest

from coordinator.decide.normalise import Scored, choose
from coordinator.decide.planner import (
    Candidate,
    Drone,
    Flight,
    PlanResult,
    plan,
    plan_bench,
    random_instance,
)
from coordinator.settings import KindName
from drone.feasibility import DroneState, feasibility

KINDS: tuple[KindName, ...] = ("relocation", "localization")


def small_instance(
    seed: int, n: int = 6, drones: int = 2
) -> tuple[list[Drone], list[Candidate], float]:
    """A tight little site where batteries, windows and robots all bind: ≤ ``n`` candidates
    over a few robots, scores on a coarse grid (ties), some at or below the threshold."""
    rng = np.random.default_rng(seed)
    robots = [f"r{i}" for i in range(int(rng.integers(2, 5)))]
    cands = []
    for _ in range(n):
        score: float | None = float(np.round(rng.uniform(0, 1), 1))
        if rng.uniform() < 0.1:
            score = None
        cands.append(
            Candidate(
                str(rng.choice(robots)),
                KINDS[int(rng.integers(2))],
                int(rng.integers(1, 30)),
                score,
                float(rng.uniform(0, 5)),
                (float(rng.uniform(0, 100)), float(rng.uniform(0, 100))),
                float(rng.uniform(0, 150)),
                float(rng.choice([0.0, 5.0, 15.0])),
            )
        )
    fleet = [
        Drone(
            f"d{i + 1}",
            (float(rng.uniform(0, 100)), float(rng.uniform(0, 100))),
            (50.0, 50.0),
            float(rng.uniform(2, 6)),
            float(rng.uniform(80, 300)),
            float(rng.uniform(0, 40)),
            float(rng.uniform(0, 10)),
            float(rng.choice([0.0, 0.0, 20.0])),
            bool(rng.uniform() < 0.3),
        )
        for i in range(drones)
    ]
    return fleet, cands, 0.15


def flight_ok(drone: Drone, seq: Sequence[Candidate], tol: float = 1e-9) -> bool:
    """The flight model written out leg by leg, independently of the planner's arrays."""
    if not seq:
        return True
    first = seq[0]
    fly = math.dist(first.point, drone.position) / drone.speed + drone.takeoff_overhead_s
    if fly > first.time_s - drone.available_from_s + tol:
        return False
    used = max(fly, first.time_s - drone.available_from_s) if drone.wait_in_air else fly
    clock = first.time_s + first.service_s
    for prev, cur in itertools.pairwise(seq):
        if clock + math.dist(prev.point, cur.point) / drone.speed > cur.time_s + tol:
            return False
        clock = cur.time_s + cur.service_s
    used += clock - first.time_s + math.dist(seq[-1].point, drone.home) / drone.speed
    return used + drone.reserve_s <= drone.battery_s + tol


def who(c: Candidate) -> tuple[str, bool]:
    """Whose assist it is: a robot's first, or its second (after a relocation)."""
    return (c.robot_id, c.after is not None)


def parents_planned(chosen: Sequence[Candidate]) -> bool:
    """Every second assist has its relocation in the plan."""
    firsts = {(c.robot_id, c.step) for c in chosen if c.after is None and c.kind == "relocation"}
    return all(c.after is None or (c.robot_id, c.after) in firsts for c in chosen)


def brute_force(
    drones: Sequence[Drone],
    cands: Sequence[Candidate],
    threshold: float,
    max_assists: int | None = None,
) -> float:
    """Every sequence of every subset for every drone, then every combination with at most
    one first and one second assist per robot, each second with its relocation."""
    good = [c for c in cands if c.score is not None and c.score > threshold]
    best_per_drone = []
    for d in drones:
        best: dict[frozenset[int], float] = {frozenset(): 0.0}
        top = len(good) if max_assists is None else min(max_assists, len(good))
        for k in range(1, top + 1):
            for perm in itertools.permutations(range(len(good)), k):
                if len({who(good[i]) for i in perm}) < k:
                    continue
                if flight_ok(d, [good[i] for i in perm]):
                    key = frozenset(perm)
                    best[key] = sum(good[i].score or 0.0 for i in perm)
        best_per_drone.append(best)

    def robots(s: frozenset[int]) -> set[tuple[str, bool]]:
        return {who(good[i]) for i in s}

    out = 0.0
    for combo in itertools.product(*(b.items() for b in best_per_drone)):
        seen: set[tuple[str, bool]] = set()
        ok = True
        for s, _ in combo:
            r = robots(s)
            if r & seen:
                ok = False
                break
            seen |= r
        if ok and parents_planned([good[i] for s, _ in combo for i in s]):
            out = max(out, sum(v for _, v in combo))
    return out


def assert_valid(res: PlanResult, drones: Sequence[Drone], threshold: float) -> None:
    seen: set[tuple[str, bool]] = set()
    for flights in (res.flights, res.greedy):
        assert [f.drone_id for f in flights] == [d.id for d in drones]
    for f, d in zip(res.flights, drones, strict=True):
        seq = [v.candidate for v in f.visits]
        assert flight_ok(d, seq), (d, seq)
        for v in f.visits:
            c = v.candidate
            assert c.score is not None and c.score > threshold
            assert v.arrive_s <= c.time_s + 1e-9
            assert v.depart_s == c.time_s + c.service_s
            assert who(c) not in seen, "one first and one second assist per robot per plan"
            seen.add(who(c))
        if f.visits:
            assert f.battery_used_s + d.reserve_s <= d.battery_s + 1e-9
    for flights in (res.flights, res.greedy):
        assert parents_planned([v.candidate for f in flights for v in f.visits])
    for f, d in zip(res.greedy, drones, strict=True):
        assert flight_ok(d, [v.candidate for v in f.visits])
    total = sum(v.candidate.score or 0.0 for f in res.flights for v in f.visits)
    assert res.objective == pytest.approx(total, rel=1e-12, abs=1e-12)
    assert res.objective >= res.greedy_objective - 1e-12


@pytest.mark.parametrize("seed", range(60))
def test_milp_equals_brute_force(seed: int) -> None:
    fleet, cands, thr = small_instance(seed)
    res = plan(fleet, cands, thr, solver="milp")
    assert_valid(res, fleet, thr)
    assert res.solver in ("milp", "none") and res.optimal
    assert res.objective == pytest.approx(brute_force(fleet, cands, thr), rel=1e-9, abs=1e-12)


@pytest.mark.parametrize("seed", range(20))
def test_milp_equals_brute_force_with_a_flight_cap(seed: int) -> None:
    fleet, cands, thr = small_instance(1000 + seed)
    res = plan(fleet, cands, thr, solver="milp", max_assists=2)
    assert_valid(res, fleet, thr)
    assert all(len(f.visits) <= 2 for f in res.flights)
    assert res.objective == pytest.approx(brute_force(fleet, cands, thr, 2), rel=1e-9, abs=1e-12)


@pytest.mark.parametrize("seed", range(40))
def test_heuristic_is_feasible_and_never_beats_the_optimum(seed: int) -> None:
    fleet, cands, thr = small_instance(2000 + seed)
    heur = plan(fleet, cands, thr, solver="heuristic", time_budget_s=0.02, seed=seed)
    exact = plan(fleet, cands, thr, solver="milp")
    assert_valid(heur, fleet, thr)
    assert heur.solver in ("heuristic", "none")
    assert heur.objective <= exact.objective + 1e-12
    assert heur.greedy_objective == exact.greedy_objective


@pytest.mark.parametrize("seed", range(5))
def test_auto_on_medium_instances(seed: int) -> None:
    fleet, cands, thr = random_instance(seed, robots=6, per_robot=5, drones=2)
    res = plan(fleet, cands, thr)
    assert_valid(res, fleet, thr)
    exact = plan(fleet, cands, thr, solver="milp")
    assert res.objective <= exact.objective + 1e-12
    if res.solver == "milp" and res.optimal:
        assert res.objective == pytest.approx(exact.objective, rel=1e-9)


def test_fleet_size_instance_is_planned_feasibly() -> None:
    # 50 robots × 15 candidates × 3 drones: feasible and at least the greedy plan; timing is
    # measured by plan_bench, not asserted here.
    fleet, cands, thr = random_instance(7)
    res = plan(fleet, cands, thr, seed=7)
    assert res.solver == "heuristic" and not res.optimal
    assert_valid(res, fleet, thr)
    assert res.objective > 0


def test_plan_bench_prints_the_planner_against_the_greedy_baseline(
    capsys: pytest.CaptureFixture[str],
) -> None:
    out = plan_bench(seeds=2, robots=10, per_robot=5, drones=2)
    printed = capsys.readouterr().out
    assert "p99" in printed and "× greedy" in printed, printed
    assert out["p99_over_greedy"] == pytest.approx(out["p99_ms"] / out["greedy_p99_ms"])
    assert 0 < out["greedy_p99_ms"] and out["p50_ms"] <= out["p99_ms"] <= out["max_ms"]
    assert out["objective_over_greedy"] >= 1.0 - 1e-9  # never below the greedy plan


def _one_drone_case(seed: int) -> tuple[DroneState, list[Candidate], float, list[Scored]]:
    """Candidates of several robots scored on a coarse grid (ties), the drone's state, and the
    candidates drone/feasibility.py finds eligible (what choose sees today)."""
    rng = np.random.default_rng(seed)
    state = DroneState(
        (float(rng.uniform(0, 60)), float(rng.uniform(0, 60))),
        (30.0, 30.0),
        float(rng.uniform(1, 6)),
        float(rng.uniform(30, 200)),
        float(rng.uniform(0, 10)),
        float(rng.uniform(0, 40)),
        bool(rng.uniform() < 0.5),
    )
    cands: list[Candidate] = []
    eligible: list[Scored] = []
    for robot in ["a", "b", "c", "10", "9"][: int(rng.integers(1, 6))]:
        c = int(rng.integers(0, 5))
        steps = np.arange(c + 1, c + 1 + int(rng.integers(1, 8)))
        points = rng.uniform(0, 60, (steps.size, 2))
        step_s = float(rng.uniform(0.5, 4))
        f = feasibility(state, c, step_s, steps, points)
        for i, l in enumerate(steps.tolist()):
            kind = KINDS[int(rng.integers(2))]
            score = None if rng.uniform() < 0.1 else float(np.round(rng.uniform(-0.2, 1), 1))
            voa = float(rng.uniform(0, 3))
            cands.append(
                Candidate(
                    robot,
                    kind,
                    l,
                    score,
                    voa,
                    (float(points[i, 0]), float(points[i, 1])),
                    float(f.robot_s[i]),
                )
            )
            if f.eligible[i]:
                eligible.append(Scored(robot, kind, l, voa, score))
    return state, cands, float(rng.choice([0.0, 0.3])), eligible


@pytest.mark.parametrize("solver", ["milp", "heuristic", "auto"])
@pytest.mark.parametrize("seed", range(80))
def test_one_drone_one_job_is_todays_choice(seed: int, solver: str) -> None:
    state, cands, thr, eligible = _one_drone_case(seed)
    today = choose(eligible, thr)
    res = plan(
        [Drone.from_state("d1", state)],
        cands,
        thr,
        max_assists=1,
        solver=solver,
        time_budget_s=0.02,
    )  # type: ignore[arg-type]
    (flight,) = res.flights
    got = [v.candidate.scored() for v in flight.visits]
    assert got == ([] if today is None else [today])
    # The greedy plan's first pick is today's choice too.
    assert [v.candidate.scored() for v in res.greedy[0].visits][:1] == got


@pytest.mark.parametrize("seed", range(40))
def test_one_drone_single_candidate_is_todays_choice(seed: int) -> None:
    state, cands, thr, eligible = _one_drone_case(seed)
    one = cands[:1]
    today = choose([s for s in eligible if s == one[0].scored()], thr)
    res = plan([Drone.from_state("d1", state)], one, thr)
    assert [v.candidate.scored() for v in res.flights[0].visits] == (
        [] if today is None else [today]
    )


def test_input_order_never_matters() -> None:
    fleet, cands, thr = small_instance(5, n=6)
    a = plan(fleet, cands, thr, solver="milp")
    b = plan(fleet, list(reversed(cands)), thr, solver="milp")
    assert a.flights == b.flights


def test_threshold_and_undefined_scores_are_never_planned() -> None:
    d = Drone("d1", (0.0, 0.0), (0.0, 0.0), 5.0, 1000.0)
    cands = [
        Candidate("a", "relocation", 3, 0.5, 1.0, (10.0, 0.0), 100.0),
        Candidate("b", "relocation", 3, None, 1.0, (10.0, 0.0), 100.0),
        Candidate("c", "relocation", 3, float("nan"), 1.0, (10.0, 0.0), 100.0),
    ]
    for solver in ("milp", "heuristic"):
        res = plan([d], cands, 0.5, solver=solver)  # type: ignore[arg-type]
        assert res.flights[0].visits == () and res.objective == 0.0 and res.solver == "none"


def test_a_drone_chains_assists_and_greedy_does_not() -> None:
    # The best single assist is late and far; two nearer ones in sequence are worth more, and
    # after the late one there is no time for anything: the plan takes the two, greedy the one.
    d = Drone("d1", (0.0, 0.0), (0.0, 0.0), 10.0, 10_000.0, reserve_s=0.0)
    cands = [
        Candidate("far", "relocation", 9, 1.0, 1.0, (500.0, 0.0), 60.0),
        Candidate("x", "relocation", 2, 0.6, 1.0, (100.0, 0.0), 20.0, 5.0),
        Candidate("y", "localization", 4, 0.6, 1.0, (150.0, 0.0), 40.0, 5.0),
    ]
    res = plan([d], cands, 0.0, solver="milp")
    assert [v.candidate.robot_id for v in res.flights[0].visits] == ["x", "y"]
    assert res.objective == pytest.approx(1.2)
    assert res.greedy_objective == pytest.approx(1.0)
    assert isinstance(res.flights[0], Flight)


def with_second_assists(
    seed: int, n: int = 4, drones: int = 2
) -> tuple[list[Drone], list[Candidate], float]:
    """:func:`small_instance` and, after some of its relocations, second assists of the same
    robot later on (valued from the belief each relocation leaves: scores of their own)."""
    fleet, cands, thr = small_instance(seed, n, drones)
    rng = np.random.default_rng(1000 + seed)
    firsts = {(c.robot_id, c.kind, c.step): c for c in cands}  # one per (robot, kind, step)
    out = list(firsts.values())
    for c in [c for c in out if c.kind == "relocation"]:
        for _ in range(int(rng.integers(0, 3))):
            if len(out) >= 7:  # brute force stays a fraction of a second
                break
            out.append(
                Candidate(
                    c.robot_id,
                    KINDS[int(rng.integers(2))],
                    c.step + int(rng.integers(1, 10)),
                    float(np.round(rng.uniform(0, 1), 1)),
                    float(rng.uniform(0, 5)),
                    (float(rng.uniform(0, 100)), float(rng.uniform(0, 100))),
                    c.time_s + float(rng.uniform(0, 60)),
                    float(rng.choice([0.0, 5.0])),
                    after=c.step,
                )
            )
    return fleet, out, thr


@pytest.mark.parametrize("seed", range(60))
def test_second_assists_after_a_relocation_milp_equals_brute_force(seed: int) -> None:
    drones, cands, thr = with_second_assists(seed)
    res = plan(drones, cands, thr, solver="milp")
    assert_valid(res, drones, thr)
    assert res.optimal
    assert res.objective == pytest.approx(brute_force(drones, cands, thr), abs=1e-9)


@pytest.mark.parametrize("seed", range(60))
def test_second_assists_the_heuristic_is_feasible_and_never_above_the_optimum(seed: int) -> None:
    drones, cands, thr = with_second_assists(seed)
    res = plan(drones, cands, thr, solver="heuristic", time_budget_s=0.02, seed=seed)
    assert_valid(res, drones, thr)
    assert res.objective <= brute_force(drones, cands, thr) + 1e-9


def test_a_second_assist_comes_only_with_its_relocation() -> None:
    """One drone: the robot's relocation at step 10 is worth little alone, its second assist
    at step 20 (valued from the belief the relocation leaves) a lot — planned together; with
    the relocation out of reach, the second assist is never planned alone; and a second
    assist before its relocation is refused."""
    drone = Drone("d1", (0.0, 0.0), (0.0, 0.0), 5.0, 1000.0, 0.0)
    reloc = Candidate("r", "relocation", 10, 0.1, 0.1, (10.0, 0.0), 20.0)
    second = Candidate("r", "localization", 20, 0.9, 0.9, (20.0, 0.0), 40.0, after=10)
    # Another robot's, far away: no flight serves it together with either of r's.
    other = Candidate("q", "relocation", 12, 0.5, 0.5, (-100.0, 0.0), 24.0)
    for solver in ("milp", "heuristic"):
        res = plan([drone], [reloc, second, other], 0.0, solver=solver)  # type: ignore[arg-type]
        assert [v.candidate for v in res.flights[0].visits] == [reloc, second], solver
        late = Candidate("r", "relocation", 10, 0.1, 0.1, (10.0, 0.0), 0.5)  # out of reach
        res = plan([drone], [late, second, other], 0.0, solver=solver)  # type: ignore[arg-type]
        assert [v.candidate for v in res.flights[0].visits] == [other], solver
        orphan = Candidate("r", "relocation", 30, 0.9, 0.9, (30.0, 0.0), 60.0, after=4)
        res = plan([drone], [orphan, other], 0.0, solver=solver)  # type: ignore[arg-type]
        assert [v.candidate for v in res.flights[0].visits] == [other], solver
    with pytest.raises(ValueError, match="must follow its relocation"):
        plan([drone], [Candidate("r", "relocation", 5, 0.5, 0.5, (1.0, 0.0), 9.0, after=7)], 0.0)
