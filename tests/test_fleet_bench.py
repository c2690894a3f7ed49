"""voa fleet-bench (coordinator/bench/fleet_bench.py): paired runs across policies, the
one-drone one-job reduction to the greedy policy, finite intervals, and a planned assist's
realised reduction against its VOA and its AECD."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest

from coordinator.bench import fleet_bench as fb
from coordinator.voa.aecd import run_aecd


@pytest.fixture(scope="module")
def paper4() -> tuple[fb.Scenario, list[fb.RobotVoa]]:
    sc = fb.paper_scenario(0, robots=4, drones=2)
    return sc, [fb.robot_voa(sc.cmap, r) for r in sc.robots]


def test_policies_share_noise(paper4: tuple[fb.Scenario, list[fb.RobotVoa]]) -> None:
    sc, voas = paper4
    res = fb.evaluate(sc, runs=300, seed=3, voas=voas)
    flights = fb.policy_flights(sc, fb.candidates(sc, voas), seed=3)[0]
    assigned = {p: fb.assignment(flights[p]) for p in fb.POLICIES}
    never = [i for i, r in enumerate(sc.robots) if all(r.id not in a for a in assigned.values())]
    assert never, "the scenario should leave some robot unassisted"
    for p in fb.POLICIES:
        for i, r in enumerate(sc.robots):
            if r.id not in assigned[p]:
                np.testing.assert_array_equal(
                    res.robot_costs[p][:, i], res.robot_costs["none"][:, i]
                )
            if assigned[p].get(r.id) == assigned["greedy"].get(r.id):
                np.testing.assert_array_equal(
                    res.robot_costs[p][:, i], res.robot_costs["greedy"][:, i]
                )
    assert res.policies["none"].reduction.mean == 0.0
    # A policy's total is the sum over robots, and the planner's objective never below greedy's.
    assert res.planner["objective"] >= res.planner["greedy_objective"] - 1e-12


def test_one_drone_one_job_greedy_equals_planner(
    paper4: tuple[fb.Scenario, list[fb.RobotVoa]],
) -> None:
    sc, voas = paper4
    one = replace(sc, drones=sc.drones[:1], capacity_s=sc.capacity_s[:1])
    res = fb.evaluate(one, runs=200, seed=1, max_assists=1, voas=voas)
    assert res.policies["planner"].assists == res.policies["greedy"].assists == 1
    np.testing.assert_array_equal(res.robot_costs["planner"], res.robot_costs["greedy"])
    assert res.planner_minus_greedy.mean == 0.0
    assert res.ratios["reduction"] == pytest.approx(1.0)


def test_intervals_are_finite_and_the_result_prints(
    paper4: tuple[fb.Scenario, list[fb.RobotVoa]],
) -> None:
    sc, voas = paper4
    res = fb.evaluate(sc, runs=100, seed=0, voas=voas)
    for p in ("greedy", "planner"):
        pr = res.policies[p]
        assert pr.assists > 0 and pr.flight_s > 0 and pr.battery_cycles > 0
        for iv in (pr.cost, pr.reduction, pr.per_flight_hour, pr.per_cycle):
            assert all(math.isfinite(v) for v in (iv.mean, iv.lo, iv.hi, iv.stderr))
            assert iv.lo <= iv.mean <= iv.hi
    iv = res.planner_minus_greedy
    assert all(math.isfinite(v) for v in (iv.mean, iv.lo, iv.hi))
    text = fb.format_result(res)
    assert "ratios planner / greedy" in text and "planner − greedy" in text
    json.dumps(res.as_dict())


def test_planned_assist_reduces_cost_by_its_voa() -> None:
    sc = fb.paper_scenario(0, robots=1, drones=1)
    voas = [fb.robot_voa(sc.cmap, sc.robots[0])]
    runs = 4000
    res = fb.evaluate(sc, runs=runs, seed=5, voas=voas)
    flights = fb.policy_flights(sc, fb.candidates(sc, voas), seed=5)[0]
    ((kind, step),) = fb.assignment(flights["planner"]).values()
    voa = float(voas[0].voa[kind][voas[0].steps.index(step)])
    red = res.policies["planner"].reduction
    assert res.policies["planner"].planned_voa == pytest.approx(voa)
    assert abs(red.mean - voa) <= 4 * red.stderr + 0.05 * abs(voa), (red, voa)
    robot = sc.robots[0]
    aecd = run_aecd(sc.cmap, robot.plan, robot.noise, kind, [step], runs=runs, seed=11)
    gap = abs(red.mean - float(aecd.aecd[0]))
    assert gap <= 4 * math.hypot(red.stderr, float(aecd.stderr[0])), (red, aecd)
