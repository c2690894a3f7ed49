"""The live robot simulator follows the motion model and the assistance rules of the spec
(voa-model.md §3–6), and its cost differences agree with the AECD of coordinator.voa.aecd."""

from __future__ import annotations

import math

import numpy as np
import pytest

from coordinator.voa.aecd import run_aecd
from robots.model.costmap import CostMap
from robots.model.mapgen import paper_random_map
from robots.model.motion import MotionNoise, Plan, belief_covariances
from robots.sim.simulator import SimRobot

# A tiny map whose value tells its cell: M = ix + 10·iy on 10 × 10 cells of 1 m.
TINY = CostMap(np.add.outer(10.0 * np.arange(10), np.arange(10.0)))


def tiny_value(x: np.ndarray) -> float:
    """M(x) of TINY by hand (inside the grid)."""
    return math.floor(x[0]) + 10 * math.floor(x[1])


def drive(robot: SimRobot) -> list[np.ndarray]:
    """Run to the end; the true position after every step."""
    seen = []
    while not robot.finished:
        robot.advance()
        seen.append(robot.truth().position)
    return seen


def straight(noise: float = 0.05) -> tuple[Plan, MotionNoise]:
    return Plan.from_waypoints([(1.5, 2.5), (8.5, 2.5)]), MotionNoise.isotropic(noise)


def test_belief_covariance_grows_as_sigma_k() -> None:
    plan = Plan.from_waypoints([(1.0, 1.0), (6.0, 1.0), (6.0, 7.0)], step_length=0.5)
    noise = MotionNoise.path_frame(0.03, 0.01)
    robot = SimRobot("r1", plan, noise, TINY, seed=4)
    expected = belief_covariances(plan, noise)
    for k in range(1, plan.m + 1):
        robot.advance()
        b = robot.belief()
        assert b.step == k and not b.correcting
        np.testing.assert_allclose(b.cov, expected[k], atol=1e-12)
        np.testing.assert_allclose(b.mean, plan.points[k])
    assert robot.finished and robot.belief().finished


def test_steps_take_step_length_over_speed_and_start_after_the_delay() -> None:
    plan = Plan.from_waypoints([(1.0, 1.0), (5.0, 1.0)], step_length=0.5)
    robot = SimRobot("r1", plan, MotionNoise.isotropic(0.0), TINY, speed=2.0, start_delay=3.0)
    assert robot.next_time == 3.0
    robot.advance()
    assert robot.time == 3.0 and robot.next_time == pytest.approx(3.25)


def test_relocation_resets_to_p_l_and_cost_matches_hand_computation() -> None:
    plan, noise = straight(0.05)
    l = 3
    free = drive(SimRobot("r1", plan, noise, TINY, seed=11))
    robot = SimRobot("r1", plan, noise, TINY, seed=11)
    assert robot.request_assist("relocation", l).accepted
    for _ in range(l):
        robot.advance()
    b = robot.belief()
    assert b.step == l
    np.testing.assert_array_equal(b.mean, plan.points[l])
    np.testing.assert_array_equal(b.cov, np.zeros((2, 2)))
    np.testing.assert_array_equal(robot.truth().position, plan.points[l])
    rest = drive(robot)
    # Same noise after l (common random numbers): the free run shifted by its error at l.
    shift = free[l - 1] - plan.points[l]
    for got, was in zip(rest, free[l:], strict=True):
        np.testing.assert_allclose(got, was - shift, atol=1e-12)
    hand = sum(tiny_value(x) for x in free[: l - 1]) + tiny_value(plan.points[l])
    hand += sum(tiny_value(x - shift) for x in free[l:])
    assert robot.truth().executed_cost == pytest.approx(hand)
    np.testing.assert_allclose(robot.belief().cov, belief_covariances(plan, noise, l)[-1])


@pytest.mark.parametrize("step_length", [1.0, 0.4])
def test_localization_drives_m_prime_corrective_steps_then_resumes(step_length: float) -> None:
    # §6: m' = round(d / s) corrective steps of the plan's step length s along u, each
    # taking s / speed, as the plan's own steps do.
    s = step_length
    plan = Plan.from_waypoints([(1.5, 1.5), (7.5, 1.5)], step_length=s)  # 6 m: whole steps
    noise = MotionNoise.path_frame(0.6 * s, 0.2 * s)  # large, so x_l is far off and m' > 1
    l = round(4 / s)
    seed = next(k for k in range(100) if _offset(plan, noise, k, l) >= 2.5 * s)
    free = drive(SimRobot("r1", plan, noise, TINY, seed=seed))
    robot = SimRobot("r1", plan, noise, TINY, seed=seed, speed=2.0)
    assert robot.request_assist("localization", l).accepted
    for _ in range(l):
        robot.advance()
    x_l = robot.truth().position
    np.testing.assert_array_equal(x_l, free[l - 1])
    p_l = plan.points[l]
    d = float(np.linalg.norm(p_l - x_l))
    m_corr, u = round(d / s), (p_l - x_l) / d
    assert m_corr >= 2
    q_u = noise.cov(u)
    assert robot.correcting and robot.belief().step == l
    cost_at_l = robot.truth().executed_cost
    corr_cost = 0.0
    # The corrective noise is the second stream of the robot's seed (module docstring).
    corr_rng = np.random.default_rng(np.random.SeedSequence(seed).spawn(2)[1])
    y = x_l
    for j in range(1, m_corr + 1):
        assert robot.request_assist("relocation", l + 2).reason == "correcting"
        assert robot.step_duration() == pytest.approx(s / 2.0)
        robot.advance()
        b = robot.belief()
        assert b.step == l
        # Each corrective step moves s along u plus its own noise ε ~ N(0, Q_u).
        y = y + s * u + noise.factor(u) @ corr_rng.standard_normal(2)
        np.testing.assert_allclose(robot.truth().position, y, atol=1e-12)
        corr_cost += tiny_value(y)
        if j < m_corr:
            assert b.correcting
            np.testing.assert_allclose(b.mean, x_l + j * s * u)
            np.testing.assert_allclose(b.cov, j * q_u)
    b = robot.belief()
    assert not b.correcting
    np.testing.assert_allclose(b.mean, p_l)
    np.testing.assert_allclose(b.cov, m_corr * q_u)
    y_end = robot.truth().position
    rest = drive(robot)
    for got, was in zip(rest, free[l:], strict=True):
        np.testing.assert_allclose(got, was - x_l + y_end, atol=1e-12)
    expected_cov = m_corr * q_u + belief_covariances(plan, noise, l)[-1]
    np.testing.assert_allclose(robot.belief().cov, expected_cov, atol=1e-12)
    total = cost_at_l + corr_cost + sum(tiny_value(x) for x in rest)
    assert robot.truth().executed_cost == pytest.approx(total)


def _offset(plan: Plan, noise: MotionNoise, seed: int, l: int) -> float:
    x = drive(SimRobot("r1", plan, noise, TINY, seed=seed))[l - 1]
    return float(np.linalg.norm(plan.points[l] - x))


def test_refusals_name_their_reason() -> None:
    plan, noise = straight()
    robot = SimRobot("r1", plan, noise, TINY, plan_id="p1")
    for _ in range(3):
        robot.advance()
    assert robot.request_assist("relocation", 3).reason == "passed"
    assert robot.request_assist("localization", 2).reason == "passed"
    assert robot.request_assist("relocation", plan.m).reason == "beyond_plan"
    assert robot.request_assist("relocation", 5, robot_id="r2").reason == "wrong_robot"
    assert robot.request_assist("relocation", 5, plan_id="p0").reason == "wrong_plan"
    assert robot.pending is None
    ok = robot.request_assist("relocation", 5, robot_id="r1", plan_id="p1")
    assert ok.accepted and robot.pending == ("relocation", 5)
    drive(robot)
    assert robot.request_assist("relocation", 5).reason == "finished"
    assert robot.advance() == []


def test_deterministic_for_a_seed() -> None:
    plan, noise = straight(0.3)
    a = drive(SimRobot("r1", plan, noise, TINY, seed=7))
    b = drive(SimRobot("r1", plan, noise, TINY, seed=7))
    c = drive(SimRobot("r1", plan, noise, TINY, seed=8))
    np.testing.assert_array_equal(np.array(a), np.array(b))
    assert not np.array_equal(np.array(a), np.array(c))


@pytest.mark.slow  # a Monte Carlo of 1000–2000 live robot pairs against 20 000 AECD runs: 5–10 s
@pytest.mark.parametrize(
    ("kind", "runs", "resolution"),
    [("relocation", 2000, 1.0), ("localization", 1000, 1.0), ("localization", 1000, 0.5)],
)
def test_live_cost_difference_agrees_with_aecd(kind: str, runs: int, resolution: float) -> None:
    # At resolution 0.5 every length is halved and the step is 0.5 m: the corrective path
    # has round(d / 0.5) steps of 0.5 m (an s ≠ 1 case for the live robot).
    r = resolution
    cmap = CostMap(paper_random_map(3), resolution=r)
    plan = Plan.from_waypoints([(20.0 * r, 20.0 * r), (60.0 * r, 45.0 * r)], step_length=r)
    noise = MotionNoise.isotropic(0.2 * r * r)
    l = 20
    diffs = np.empty(runs)
    for i in range(runs):
        free = SimRobot("r1", plan, noise, cmap, seed=i)
        helped = SimRobot("r1", plan, noise, cmap, seed=i)
        assert helped.request_assist(kind, l).accepted  # type: ignore[arg-type]
        drive(free)
        drive(helped)
        diffs[i] = free.truth().executed_cost - helped.truth().executed_cost
    ref = run_aecd(cmap, plan, noise, kind, [l], runs=20_000, seed=1)  # type: ignore[arg-type]
    stderr = math.hypot(diffs.std(ddof=1) / math.sqrt(runs), float(ref.stderr[0]))
    assert abs(diffs.mean() - float(ref.aecd[0])) <= 4 * stderr, (diffs.mean(), ref.aecd[0])
    assert float(ref.aecd[0]) > 2 * stderr  # the check is not vacuous: a visible effect
