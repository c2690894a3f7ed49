"""The live robot with landmark fixes and approximate localization follows the model
(docs/model.md §11–§12) exactly: without fixes it is the robot it always was, its beliefs are
``robots.model.sensing.predict``'s, its deviations have that covariance, and approximate
localization with an exact fix is localization. Also the scenario's sensing, the plan message
and ``voa robot --landmarks``."""

from __future__ import annotations

import math
import os
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from processes import free_port, voa, wait_for
from scipy.stats import chi2

from robots.model.costmap import CostMap
from robots.model.mapgen import paper_random_map
from robots.model.motion import MotionNoise, Plan, belief_covariances, step_covariances
from robots.model.sensing import (
    Fixes,
    Landmarks,
    Sensing,
    SensingSpec,
    kalman_gain,
    load_landmarks,
    plan_fixes,
    predict,
    updated,
)
from robots.sim.scenario import (
    RobotSpec,
    Scenario,
    build_robots,
    load_scenario,
    plan_id_of,
    plan_message,
)
from robots.sim.simulator import REFUSALS, SimRobot
from robots.wire.bus import BusSettings, open_session
from robots.wire.protocol import AssistMsg, BeliefMsg, PlanMsg, decode, encode, encoding_of

ROOT = Path(__file__).resolve().parents[1]

# A tiny map whose value tells its cell: M = ix + 10·iy on 10 × 10 cells of 1 m.
TINY = CostMap(np.add.outer(10.0 * np.arange(10), np.arange(10.0)))
#: A fix covariance with a correlation, so that no axis is special.
R = np.array([[0.02, 0.005], [0.005, 0.04]])


def root(cov: np.ndarray) -> np.ndarray:
    """``F F^T = cov`` as the simulator takes it (eigen-decomposition)."""
    w, v = np.linalg.eigh(cov)
    return v * np.sqrt(np.clip(w, 0.0, None))


def plan_eps(plan: Plan, noise: MotionNoise, seed: int) -> np.ndarray:
    """The plan-step noise ``ε_k`` (row k, k = 1…m) of a robot's seed: its first stream."""
    z = np.random.default_rng(np.random.SeedSequence(seed).spawn(2)[0]).standard_normal((plan.m, 2))
    eps = np.einsum("kij,kj->ki", noise.factor(plan.step_directions()), z)
    return np.concatenate([np.zeros((1, 2)), eps])


def run(robot: SimRobot) -> list[tuple[object, ...]]:
    """Run to the end; per step everything the robot shows (belief and truth)."""
    seen = []
    while not robot.finished:
        robot.advance()
        b, t = robot.belief(), robot.truth()
        shown = (b.step, b.mean.tolist(), b.cov.tolist(), b.correcting, b.fixed)
        seen.append((*shown, t.position.tolist(), t.executed_cost))
    return seen


def line_plan(step_length: float = 1.0) -> Plan:
    return Plan.from_waypoints([(1.5, 1.5), (8.5, 1.5)], step_length=step_length)


def fixes_at(plan: Plan, steps: list[int], cov: np.ndarray = R) -> Fixes:
    """Landmarks on the planned points ``steps`` with a range that reaches no other step."""
    landmarks = Landmarks(plan.points[steps], Sensing(0.1 * plan.step_length, cov))
    fixes = plan_fixes(plan, landmarks, landmarks.sensing)
    assert fixes is not None and fixes.indices == steps
    return fixes


# --- without landmarks: the robot it always was -----------------------------------------------


def test_no_fix_in_range_is_the_robot_without_landmarks() -> None:
    scenario = Scenario(
        robots=[
            RobotSpec(id="a", waypoints=[(1.5, 2.5), (8.5, 6.5)], noise={"delta_sigma": 0.3}),
            RobotSpec(
                id="b",
                waypoints=[(1.0, 1.0), (6.0, 1.0), (6.0, 7.0)],
                step_length=0.5,
                noise={"q": [[0.03, 0.0], [0.0, 0.01]], "frame": "path"},
            ),
        ]
    )
    far = Landmarks(np.array([[50.0, 50.0], [-40.0, 3.0]]), Sensing.of(2.0, [0.01, 0.0, 0.01]))
    for seed in range(5):
        for assist in [None, ("relocation", 4), ("localization", 4), ("localization", 6)]:
            plain = build_robots(scenario, TINY, seed)
            sensing = build_robots(scenario, TINY, seed, landmarks=far)
            for a, b in zip(plain, sensing, strict=True):
                assert b.fixes is None and b.sensing is not None and a.sensing is None
                if assist is not None:
                    assert a.request_assist(*assist).accepted
                    assert b.request_assist(*assist).accepted
                assert run(a) == run(b)  # positions, beliefs and costs, exactly


def test_plan_noise_and_corrective_noise_are_the_first_two_streams() -> None:
    """The streams a robot without landmarks always had: children 0 and 1 of its seed."""
    plan, noise = line_plan(), MotionNoise.isotropic(0.3)
    z = np.random.default_rng(np.random.SeedSequence(9).spawn(2)[0]).standard_normal(2)
    for fixes in (None, fixes_at(plan, [3])):
        robot = SimRobot("r1", plan, noise, TINY, seed=9, fixes=fixes)
        robot.advance()
        expected = plan.points[0] + (plan.points[1] - plan.points[0]) + root(noise.q) @ z
        np.testing.assert_allclose(robot.truth().position, expected, rtol=0, atol=1e-15)


def test_a_robot_with_fixes_nowhere_draws_as_one_without() -> None:
    plan, noise = line_plan(0.5), MotionNoise.path_frame(0.05, 0.02)
    nowhere = Fixes(np.zeros(plan.m + 1, dtype=bool), R)
    for assist in [None, ("relocation", 5), ("localization", 7)]:
        a = SimRobot("r1", plan, noise, TINY, seed=3)
        b = SimRobot("r1", plan, noise, TINY, seed=3, fixes=nowhere)
        if assist is not None:
            assert a.request_assist(*assist).accepted and b.request_assist(*assist).accepted
        assert run(a) == run(b)


# --- with fixes: the model's beliefs ------------------------------------------------------------


@pytest.mark.parametrize("frame", ["world", "path"])
def test_beliefs_at_and_between_fixed_steps_are_predicts(frame: str) -> None:
    plan = Plan.from_waypoints([(1.0, 1.0), (6.0, 1.0), (6.0, 7.0)], step_length=0.5)
    noise = (
        MotionNoise(np.array([[0.03, 0.01], [0.01, 0.02]]))
        if frame == "world"
        else MotionNoise.path_frame(0.03, 0.01)
    )
    fixes = fixes_at(plan, [3, 4, 9, 15])
    q = step_covariances(plan, noise)
    pre, post = predict(q, fixes, 0, np.zeros((2, 2)))
    robot = SimRobot("r1", plan, noise, TINY, seed=5, fixes=fixes)
    # The fix noise is the third stream of the seed, draw k for step k.
    w = np.random.default_rng(np.random.SeedSequence(5).spawn(3)[2]).standard_normal(
        (plan.m + 1, 2)
    )
    v = w @ root(R).T
    eps = plan_eps(plan, noise, 5)
    estimate = plan.points[0]
    for k in range(1, plan.m + 1):
        x_before = robot.truth().position
        robot.advance()
        b, x = robot.belief(), robot.truth().position
        assert b.step == k and not b.correcting
        assert b.fixed == (k in fixes.indices)
        # It steers from its estimate to p_k: x_k = x_{k−1} + (p_k − x̂_{k−1}) + ε_k.
        np.testing.assert_allclose(x - x_before, plan.points[k] - estimate + eps[k], atol=1e-12)
        np.testing.assert_allclose(b.cov, post[k], rtol=0, atol=1e-12)
        if b.fixed:
            gain = kalman_gain(pre[k], R)
            expected = plan.points[k] + gain @ (x + v[k] - plan.points[k])
            np.testing.assert_allclose(b.mean, expected, atol=1e-12)
            np.testing.assert_allclose(b.cov, updated(pre[k], R), atol=1e-12)
        else:
            np.testing.assert_array_equal(b.mean, plan.points[k])
        estimate = b.mean
    assert robot.finished


def test_the_step_after_a_fix_drives_from_the_estimate() -> None:
    plan, noise = line_plan(), MotionNoise.isotropic(0.2)
    fixes = fixes_at(plan, [3])
    free = SimRobot("r1", plan, noise, TINY, seed=21)
    robot = SimRobot("r1", plan, noise, TINY, seed=21, fixes=fixes)
    for _ in range(3):
        free.advance()
        robot.advance()
    np.testing.assert_array_equal(free.truth().position, robot.truth().position)
    estimate = robot.belief().mean
    assert not np.array_equal(estimate, plan.points[3])
    free.advance()
    robot.advance()
    # Same ε_4; the fixed robot's displacement is p_4 − x̂_3 instead of p_4 − p_3.
    np.testing.assert_allclose(
        robot.truth().position - free.truth().position, plan.points[3] - estimate, atol=1e-12
    )
    np.testing.assert_array_equal(robot.belief().mean, plan.points[4])


def test_relocation_at_a_fixed_step_takes_no_fix() -> None:
    plan, noise = line_plan(), MotionNoise.isotropic(0.2)
    robot = SimRobot("r1", plan, noise, TINY, seed=2, fixes=fixes_at(plan, [3, 5]))
    assert robot.request_assist("relocation", 3).accepted
    for _ in range(3):
        robot.advance()
    b = robot.belief()
    np.testing.assert_array_equal(b.mean, plan.points[3])
    np.testing.assert_array_equal(b.cov, np.zeros((2, 2)))
    assert not b.fixed
    np.testing.assert_array_equal(robot.truth().position, plan.points[3])
    q = step_covariances(plan, noise)
    post = predict(q, robot.fixes, 3, np.zeros((2, 2)))[1]
    for k in (4, 5, 6):
        robot.advance()
        np.testing.assert_allclose(robot.belief().cov, post[k], atol=1e-12)
        assert robot.belief().fixed == (k == 5)


def test_no_fix_on_the_corrective_path_and_none_at_a_localized_step() -> None:
    plan, noise = line_plan(), MotionNoise.isotropic(0.5)
    fixes = fixes_at(plan, [3, 6])
    seed = next(i for i in range(200) if _offset(plan, noise, i, 3, fixes) > 2.0)
    robot = SimRobot("r1", plan, noise, TINY, seed=seed, fixes=fixes)
    assert robot.request_assist("localization", 3).accepted
    for _ in range(3):
        robot.advance()
    assert robot.correcting and not robot.belief().fixed
    np.testing.assert_array_equal(robot.belief().mean, robot.truth().position)
    steps = 0
    while robot.correcting:
        robot.advance()
        steps += 1
        assert not robot.belief().fixed and robot.belief().step == 3
    assert steps >= 2
    b0 = robot.belief().cov
    q = step_covariances(plan, noise)
    post = predict(q, fixes, 3, b0)[1]
    for k in range(4, plan.m + 1):
        robot.advance()
        assert robot.belief().fixed == (k == 6)
        np.testing.assert_allclose(robot.belief().cov, post[k], atol=1e-12)


def _offset(plan: Plan, noise: MotionNoise, seed: int, l: int, fixes: Fixes | None) -> float:
    robot = SimRobot("r1", plan, noise, TINY, seed=seed, fixes=fixes)
    for _ in range(l):
        robot.advance()
    return float(np.linalg.norm(robot.truth().position - plan.points[l]))


def _wishart_stat(samples: np.ndarray, cov: np.ndarray) -> float:
    """``n/2 · tr((S − I)²)`` of the whitened sample second moment ``S`` (mean known to be
    zero): asymptotically χ² with 3 degrees of freedom when ``samples ~ N(0, cov)``."""
    white = samples @ np.linalg.inv(np.linalg.cholesky(cov)).T
    s = white.T @ white / len(white)
    d = s - np.eye(2)
    return float(len(white) / 2 * np.trace(d @ d))


@pytest.mark.slow  # 4000 live robots, 2–4 s
def test_deviation_covariances_match_the_prediction_statistically() -> None:
    """4000 robots: ``x_k − p_k`` at the fixed step (before its fix), the estimation error
    there, and ``x_{k+1} − p_{k+1}`` have the covariances ``D_k``, ``P_k`` and ``D_{k+1}``
    of :func:`predict`, and less spread than without the landmark."""
    plan = Plan.from_waypoints([(2.0, 2.0), (8.0, 2.0)])
    noise = MotionNoise.path_frame(0.3, 0.1)
    fix_cov = np.array([[0.05, 0.02], [0.02, 0.1]])
    fixes = fixes_at(plan, [3], fix_cov)
    q = step_covariances(plan, noise)
    pre, post = predict(q, fixes, 0, np.zeros((2, 2)))
    n = 4000
    at, err, after = np.empty((n, 2)), np.empty((n, 2)), np.empty((n, 2))
    for i in range(n):
        robot = SimRobot("r1", plan, noise, TINY, seed=i, fixes=fixes)
        for _ in range(3):
            robot.advance()
        x = robot.truth().position
        at[i], err[i] = x - plan.points[3], x - robot.belief().mean
        robot.advance()
        after[i] = robot.truth().position - plan.points[4]
    limit = chi2.ppf(1 - 1e-6, 3)  # the seeds are fixed: this bounds a false failure's odds
    for samples, cov in ((at, pre[3]), (err, post[3]), (after, pre[4])):
        assert _wishart_stat(samples, cov) < limit
        mean_stat = n * samples.mean(0) @ np.linalg.solve(cov, samples.mean(0))
        assert mean_stat < chi2.ppf(1 - 1e-6, 2)
    without = belief_covariances(plan, noise)[4]
    assert np.trace(pre[4]) < np.trace(without) - 0.1
    spread = np.cov(after.T)
    assert np.all(np.linalg.eigvalsh(without - spread) > 0)
    assert _wishart_stat(after, without) > 10 * limit  # the test tells the two apart


# --- approximate localization ------------------------------------------------------------------


@pytest.mark.parametrize("fixed_l", [False, True])
def test_approx_with_an_exact_fix_is_localization(fixed_l: bool) -> None:
    plan, noise = line_plan(0.5), MotionNoise.path_frame(0.3, 0.1)
    fixes = fixes_at(plan, [6, 9] if fixed_l else [9])
    l = 6
    seeds = [i for i in range(60) if _offset(plan, noise, i, l, fixes) > 1.2][:5]
    assert len(seeds) == 5
    for seed in seeds:
        loc = SimRobot("r1", plan, noise, TINY, seed=seed, fixes=fixes)
        approx = SimRobot("r1", plan, noise, TINY, seed=seed, fixes=fixes)
        assert loc.request_assist("localization", l).accepted
        assert approx.request_assist("approx_localization", l, fix_cov=np.zeros((2, 2))).accepted
        assert approx.pending == ("approx_localization", l)
        a, b = run(loc), run(approx)
        assert a == b  # truth, beliefs and cost, exactly
        assert any(row[3] for row in a)  # it did correct


def test_approx_at_the_current_step_is_applied_at_once() -> None:
    plan, noise = line_plan(0.5), MotionNoise.path_frame(0.3, 0.1)
    seed = next(i for i in range(100) if _offset(plan, noise, i, 4, None) > 1.2)
    loc = SimRobot("r1", plan, noise, TINY, seed=seed)
    approx = SimRobot("r1", plan, noise, TINY, seed=seed)
    for _ in range(4):
        loc.advance()
        approx.advance()
    assert loc.request_assist("localization", 4).accepted
    out = approx.request_assist("approx_localization", 4, fix_cov=np.zeros((2, 2)))
    assert out.accepted and "now" in out.detail and approx.pending is None
    assert approx.correcting
    assert run(loc) == run(approx)


@pytest.mark.parametrize("fixed_l", [False, True])
def test_approx_fix_updates_the_belief_and_corrects_from_the_estimate(fixed_l: bool) -> None:
    s = 0.5
    plan, noise = line_plan(s), MotionNoise.path_frame(0.3, 0.1)
    fixes = fixes_at(plan, [6, 9] if fixed_l else [9])
    l, r_h = 6, np.array([[0.1, -0.03], [-0.03, 0.2]])
    seed = next(i for i in range(100) if _offset(plan, noise, i, l, fixes) > 1.5)
    robot = SimRobot("r1", plan, noise, TINY, seed=seed, fixes=fixes)
    assert robot.request_assist("approx_localization", l, fix_cov=r_h.tolist()).accepted
    for _ in range(l - 1):
        robot.advance()
    q = step_covariances(plan, noise)
    pre, post = predict(q, fixes, 0, np.zeros((2, 2)))
    x_prev = robot.truth().position
    robot.advance()
    x_l = robot.truth().position
    # The prior: the belief of step l after its landmark fix, if any.
    w = np.random.default_rng(np.random.SeedSequence(seed).spawn(3)[2]).standard_normal(
        (plan.m + 1, 2)
    )
    if fixed_l:
        g = kalman_gain(pre[l], R)
        prior_mean = plan.points[l] + g @ (x_l + root(R) @ w[l] - plan.points[l])
    else:
        prior_mean = plan.points[l]
    prior_cov = post[l]
    eps = plan_eps(plan, noise, seed)
    np.testing.assert_allclose(
        x_l - x_prev, plan.points[l] - plan.points[l - 1] + eps[l], atol=1e-12
    )
    # The helper's fix: drawn from the fourth stream against the true position.
    z = x_l + root(r_h) @ np.random.default_rng(
        np.random.SeedSequence(seed).spawn(4)[3]
    ).standard_normal(2)
    gain = kalman_gain(prior_cov, r_h)
    estimate = prior_mean + gain @ (z - prior_mean)
    p0 = updated(prior_cov, r_h, gain)
    b = robot.belief()
    assert b.correcting and not b.fixed and b.step == l
    np.testing.assert_allclose(b.mean, estimate, atol=1e-12)
    np.testing.assert_allclose(b.cov, p0, atol=1e-12)
    d = float(np.linalg.norm(plan.points[l] - estimate))
    m_corr, u = round(d / s), (plan.points[l] - estimate) / d
    assert m_corr >= 2
    q_u = noise.cov(u)
    corr_rng = np.random.default_rng(np.random.SeedSequence(seed).spawn(2)[1])
    y, cost = x_l, robot.truth().executed_cost
    for j in range(1, m_corr + 1):
        robot.advance()
        y = y + s * u + noise.factor(u) @ corr_rng.standard_normal(2)
        cost += float(TINY.lookup(y))
        np.testing.assert_allclose(robot.truth().position, y, atol=1e-12)
        b = robot.belief()
        if j < m_corr:
            assert b.correcting
            np.testing.assert_allclose(b.mean, estimate + j * s * u, atol=1e-12)
            np.testing.assert_allclose(b.cov, p0 + j * q_u, atol=1e-12)
    b = robot.belief()
    assert not b.correcting and b.step == l
    np.testing.assert_array_equal(b.mean, plan.points[l])
    np.testing.assert_allclose(b.cov, p0 + m_corr * q_u, atol=1e-12)
    assert robot.truth().executed_cost == pytest.approx(cost)
    # It resumes believing p_l: the next step drives p_{l+1} − p_l from where it is.
    resumed = predict(q, fixes, l, p0 + m_corr * q_u)[1]
    robot.advance()
    np.testing.assert_allclose(robot.belief().cov, resumed[l + 1], atol=1e-12)
    step = robot.truth().position - y
    np.testing.assert_allclose(step, plan.points[l + 1] - plan.points[l] + eps[l + 1], atol=1e-12)


def test_approx_uses_the_fix_the_assist_gives() -> None:
    plan, noise = line_plan(), MotionNoise.isotropic(0.2)
    l, r_h = 4, np.diag([0.05, 0.05])
    given = plan.points[l] + np.array([1.2, -2.3])
    robot = SimRobot("r1", plan, noise, TINY, seed=1)
    assert robot.request_assist("approx_localization", l, fix_cov=r_h, fix=tuple(given)).accepted
    for _ in range(l):
        robot.advance()
    prior = belief_covariances(plan, noise)[l]
    gain = kalman_gain(prior, r_h)
    estimate = plan.points[l] + gain @ (given - plan.points[l])
    b = robot.belief()
    np.testing.assert_allclose(b.mean, estimate, atol=1e-12)
    np.testing.assert_allclose(b.cov, updated(prior, r_h, gain), atol=1e-12)
    # An exact fix given by the assist is the estimate itself.
    exact = SimRobot("r1", plan, noise, TINY, seed=1)
    assert exact.request_assist(
        "approx_localization", l, fix_cov=np.zeros((2, 2)), fix=given
    ).accepted
    for _ in range(l):
        exact.advance()
    np.testing.assert_array_equal(exact.belief().mean, given)
    np.testing.assert_array_equal(exact.belief().cov, np.zeros((2, 2)))


def test_approx_without_a_corrective_step_believes_p_l_at_once() -> None:
    plan, noise = line_plan(), MotionNoise.isotropic(1e-4)
    r_h = np.diag([1e-3, 2e-3])
    robot = SimRobot("r1", plan, noise, TINY, seed=4, fixes=fixes_at(plan, [3]))
    assert robot.request_assist("approx_localization", 3, fix_cov=r_h).accepted
    for _ in range(3):
        robot.advance()
    b = robot.belief()
    prior = predict(step_covariances(plan, noise), robot.fixes, 0, np.zeros((2, 2)))[1][3]
    assert not b.correcting and not b.fixed and robot.pending is None
    np.testing.assert_array_equal(b.mean, plan.points[3])
    np.testing.assert_allclose(b.cov, updated(prior, r_h), atol=1e-15)


def test_approx_refusals_name_their_reason() -> None:
    plan, noise = line_plan(), MotionNoise.isotropic(0.1)
    robot = SimRobot("r1", plan, noise, TINY, plan_id="p1")
    assert {"no_fix_cov", "bad_fix"} <= set(REFUSALS)
    out = robot.request_assist("approx_localization", 3)
    assert (out.accepted, out.reason) == (False, "no_fix_cov") and "fix covariance" in out.detail
    out = robot.request_assist("approx_localization", 3, fix=(1.0, 2.0))
    assert out.reason == "no_fix_cov"
    assert robot.request_assist("localization", 3, fix_cov=np.eye(2)).reason == "bad_fix"
    assert robot.request_assist("relocation", 3, fix=(1.0, 2.0)).reason == "bad_fix"
    bad = robot.request_assist("approx_localization", 3, fix_cov=[[1.0, 0.0], [0.0, -1.0]])
    assert bad.reason == "bad_fix" and "semi-definite" in bad.detail
    assert robot.request_assist("approx_localization", 3, fix_cov=[1.0]).reason == "bad_fix"
    nan_fix = robot.request_assist("approx_localization", 3, fix_cov=np.eye(2), fix=(math.nan, 0))
    assert nan_fix.reason == "bad_fix"
    assert robot.pending is None
    for _ in range(3):
        robot.advance()
    passed = robot.request_assist("approx_localization", 2, fix_cov=np.eye(2))
    assert passed.reason == "passed"
    ok = robot.request_assist("approx_localization", 5, plan_id="p1", fix_cov=np.eye(2))
    assert ok.accepted and robot.pending == ("approx_localization", 5)


def test_a_pending_approx_sent_again_is_pending() -> None:
    plan, noise = line_plan(), MotionNoise.isotropic(0.1)
    robot = SimRobot("r1", plan, noise, TINY)
    first = robot.request_assist("approx_localization", 4, decision_id="d1", fix_cov=np.eye(2))
    again = robot.request_assist("approx_localization", 4, decision_id="d1", fix_cov=np.eye(2))
    assert first.reason == "accepted" and again.reason == "pending"
    for _ in range(4):
        robot.advance()
    assert robot.pending is None
    replay = robot.request_assist("approx_localization", 5, decision_id="d1", fix_cov=np.eye(2))
    assert replay.reason == "replayed"


@pytest.mark.slow  # live robot pairs against 20 000 AECD runs, a few seconds each
@pytest.mark.parametrize(
    ("kind", "fix_cov"),
    [
        ("relocation", None),
        ("localization", None),
        ("approx_localization", [[0.3, 0.0], [0.0, 0.3]]),
    ],
)
def test_live_cost_difference_with_fixes_agrees_with_aecd(
    kind: str, fix_cov: list[list[float]] | None
) -> None:
    from coordinator.voa.aecd import run_aecd

    cmap = CostMap(paper_random_map(3))
    plan = Plan.from_waypoints([(20.0, 20.0), (60.0, 45.0)])
    noise = MotionNoise.isotropic(0.2)
    landmarks = Landmarks(plan.points[[8, 14, 26, 33]] + 0.4, Sensing.of(1.0, [0.1, 0.0, 0.1]))
    fixes = plan_fixes(plan, landmarks, landmarks.sensing)
    assert fixes is not None and 20 not in fixes.indices and len(fixes.indices) >= 4
    l, runs = 20, 1000
    diffs = np.empty(runs)
    for i in range(runs):
        free = SimRobot("r1", plan, noise, cmap, seed=i, fixes=fixes)
        helped = SimRobot("r1", plan, noise, cmap, seed=i, fixes=fixes)
        assert helped.request_assist(kind, l, fix_cov=fix_cov).accepted  # type: ignore[arg-type]
        run(free)
        run(helped)
        diffs[i] = free.truth().executed_cost - helped.truth().executed_cost
    ref = run_aecd(
        cmap,
        plan,
        noise,
        kind,
        [l],
        runs=20_000,
        seed=1,
        fixes=fixes,
        fix_cov=fix_cov,  # type: ignore[arg-type]
    )
    stderr = math.hypot(diffs.std(ddof=1) / math.sqrt(runs), float(ref.stderr[0]))
    assert abs(diffs.mean() - float(ref.aecd[0])) <= 4 * stderr, (diffs.mean(), ref.aecd[0])
    assert float(ref.aecd[0]) > 2 * stderr  # the check is not vacuous: a visible effect


# --- the scenario and the plan message ----------------------------------------------------------

SCENARIO = """\
robots:
  - id: plain
    waypoints: [[1.5, 1.5], [8.5, 1.5]]
  - id: keen
    waypoints: [[1.5, 1.5], [8.5, 1.5]]
    sensing: {range: 0.6, cov: [0.01, 0.0, 0.02]}
"""


def test_scenario_sensing_overrides_the_fleets(tmp_path: Path) -> None:
    path = tmp_path / "fleet.yaml"
    path.write_text(SCENARIO)
    scenario, _ = load_scenario(path)
    assert scenario.robots[0].sensing is None
    assert scenario.robots[1].sensing == SensingSpec(range=0.6, cov=[0.01, 0.0, 0.02])
    # p_k = (1.5 + k, 1.5): the first landmark is 0.3 from p_3, the second 0.4 from p_6.
    landmarks = Landmarks(np.array([[4.2, 1.5], [7.5, 1.9]]), Sensing.of(0.35, [0.05, 0.0, 0.05]))
    plain, keen = build_robots(scenario, TINY, 0, landmarks)
    assert plain.fixes is not None and keen.fixes is not None
    assert plain.fixes.indices == [3] and keen.fixes.indices == [3, 6]
    np.testing.assert_array_equal(plain.fixes.cov, np.diag([0.05, 0.05]))
    np.testing.assert_array_equal(keen.fixes.cov, np.diag([0.01, 0.02]))
    assert plain.sensing is landmarks.sensing and keen.sensing is not None
    assert keen.sensing.range == 0.6
    # Without landmarks nobody takes a fix, and the robot without sensing is today's.
    bare_plain, bare_keen = build_robots(scenario, TINY, 0)
    assert bare_plain.fixes is None and bare_keen.fixes is None
    assert bare_plain.sensing is None and bare_keen.sensing is not None
    assert bare_plain.plan_id == plan_id_of(scenario.robots[0])
    # A landmarks file without sensing: the robots without their own sense nothing.
    mute = Landmarks(landmarks.points)
    mute_plain, mute_keen = build_robots(scenario, TINY, 0, mute)
    assert mute_plain.fixes is None and mute_plain.sensing is not None
    assert mute_plain.sensing.range == 0 and not mute_plain.sensing.cov.any()
    assert mute_keen.fixes is not None and mute_keen.fixes.indices == [3, 6]
    # Range 0 senses nothing, even a landmark right on a planned point.
    on_point = Landmarks(np.array([[4.5, 1.5]]), Sensing.of(0.0, [0.0, 0.0, 0.0]))
    assert build_robots(scenario, TINY, 0, on_point)[0].fixes is None


def test_plan_id_changes_with_the_sensing_only_for_robots_that_report_one() -> None:
    spec = RobotSpec(id="r1", waypoints=[(1.0, 1.0), (5.0, 1.0)])
    today = plan_id_of(spec)
    assert plan_id_of(spec, None) == today
    assert today == "r1-" + today.split("-")[1]  # unchanged form
    a = plan_id_of(spec, Sensing.of(1.0, [0.01, 0.0, 0.01]))
    b = plan_id_of(spec, Sensing.of(1.5, [0.01, 0.0, 0.01]))
    c = plan_id_of(spec, Sensing.of(1.0, [0.02, 0.0, 0.01]))
    assert len({today, a, b, c}) == 4
    scenario = Scenario(robots=[spec])
    lm = Landmarks(np.array([[3.0, 1.0]]), Sensing.of(1.0, [0.01, 0.0, 0.01]))
    assert build_robots(scenario, TINY, 0)[0].plan_id == today
    assert build_robots(scenario, TINY, 0, lm)[0].plan_id == a


def test_plan_message_carries_the_sensing_when_the_robot_reports_one() -> None:
    spec = RobotSpec(id="r1", waypoints=[(1.0, 1.0), (5.0, 1.0)])
    scenario = Scenario(robots=[spec])
    [bare] = build_robots(scenario, TINY, 0)
    msg = plan_message(bare)
    assert msg.sensing is None and b'"sensing"' not in encode(msg)
    lm = Landmarks(np.array([[3.0, 1.0]]), Sensing.of(1.0, [0.01, 0.002, 0.03]))
    [seeing] = build_robots(scenario, TINY, 0, lm)
    msg = decode(encode(plan_message(seeing)), PlanMsg)
    assert msg.sensing is not None and msg.sensing.range == 1.0
    assert msg.sensing.cov == ((0.01, 0.002), (0.002, 0.03))
    [mute] = build_robots(scenario, TINY, 0, Landmarks(lm.points))
    msg = decode(encode(plan_message(mute)), PlanMsg)
    assert msg.sensing is not None and msg.sensing.range == 0.0
    assert msg.sensing.cov == ((0.0, 0.0), (0.0, 0.0))


def test_a_rotated_map_turns_landmarks_and_sensing_into_its_frame(tmp_path: Path) -> None:
    yaw = 0.5
    rotated = CostMap(np.zeros((40, 40)), resolution=0.5, origin=(-10.0, -10.0), yaw=yaw)
    file_points = [(1.0, 1.0), (7.0, 4.0)]
    path = tmp_path / "landmarks.yaml"
    # A landmark at the plan's third point, in the file's frame; an anisotropic fleet R.
    plan_file = Plan.from_waypoints(file_points)
    target = plan_file.points[3]
    path.write_text(
        f"landmarks: [{{x: {float(target[0])!r}, y: {float(target[1])!r}}}]\n"
        "sensing: {range: 0.2, cov: [0.04, 0.0, 0.01]}\n"
    )
    landmarks = load_landmarks(path, rotated)
    spec = RobotSpec(
        id="r1", waypoints=file_points, sensing=SensingSpec(range=0.2, cov=[0.04, 0.0, 0.01])
    )
    other = RobotSpec(id="r2", waypoints=file_points)
    own, fleet = build_robots(Scenario(robots=[spec, other]), rotated, 0, landmarks)
    for robot in (own, fleet):
        assert robot.fixes is not None and robot.fixes.indices == [3]
        np.testing.assert_allclose(
            robot.fixes.cov, rotated.cov_to_map_frame(np.diag([0.04, 0.01])), atol=1e-15
        )
        assert robot.fixes.cov[0, 1] != 0.0  # turned
        np.testing.assert_allclose(robot.plan.points[3], landmarks.points[0], atol=1e-12)


# --- voa robot --landmarks -----------------------------------------------------------------------


@pytest.mark.process  # starts `voa robot`, which refuses the file before it connects
@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("landmarks: [{x: 1.0, y: nope}]\n", "landmarks.0.y"),
        ("landmarks: [{x: 1.0, y: 2.0}]\nsensing: {range: 1, cov: [1, 2, 1]}\n", "sensing"),
        (None, "No such file"),
    ],
)
def test_voa_robot_refuses_a_bad_landmarks_file(
    tmp_path: Path, text: str | None, expected: str
) -> None:
    path = tmp_path / "marks.yaml"
    if text is not None:
        path.write_text(text)
    env = {k: v for k, v in os.environ.items() if not k.startswith("VOA_")}
    flags = ("--landmarks", str(path), "--connect", "tcp/127.0.0.1:9")
    done = subprocess.run(
        [sys.executable, "-m", "coordinator.cli.main", "robot", *("--robots", "1"), *flags],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 2, done.stderr
    assert f"voa: error: {path}" in done.stderr and expected in done.stderr


LIVE_SCENARIO = """\
robots:
  - id: r1
    waypoints: [[10.0, 10.0], [50.0, 10.0]]
    noise: {delta_sigma: 0.2}
"""


@pytest.mark.process  # a router and `voa robot --landmarks` on 127.0.0.1, 10–20 s
def test_voa_robot_with_landmarks_publishes_fixes_and_takes_an_approx_fix(tmp_path: Path) -> None:
    (tmp_path / "fleet.yaml").write_text(LIVE_SCENARIO)
    marks = tmp_path / "marks.json"
    marks.write_text(
        '{"landmarks": [{"x": 15.2, "y": 10.0}, {"x": 20.0, "y": 10.3}],'
        ' "sensing": {"range": 0.5, "cov": [0.05, 0.0, 0.05]}}'
    )
    port, fleet = free_port(), "voa/t-landmarks"
    lock = threading.Lock()
    plans: list[PlanMsg] = []
    beliefs: list[BeliefMsg] = []

    def on_plan(sample: Any) -> None:
        with lock:
            plans.append(decode(sample.payload.to_bytes(), PlanMsg))

    def on_belief(sample: Any) -> None:
        with lock:
            beliefs.append(decode(sample.payload.to_bytes(), BeliefMsg))

    endpoint = f"tcp/127.0.0.1:{port}"
    with (
        voa("router", "--listen", endpoint, log=tmp_path / "router.log"),
        open_session(BusSettings(connect=(endpoint,), fleet=fleet)) as bus,
    ):
        bus.subscribe(bus.keys.plan("r1"), on_plan)
        bus.subscribe(bus.keys.belief("r1"), on_belief)
        with voa(
            "robot", "--connect", endpoint, "--fleet", fleet, "--scenario",
            str(tmp_path / "fleet.yaml"), "--landmarks", str(marks), "--time-scale", "10",
            log=tmp_path / "robot.log",
        ):  # fmt: skip
            wait_for(lambda: plans and beliefs, 20, "the robot's plan and beliefs")
            plan_msg = plans[-1]
            assert plan_msg.sensing is not None and plan_msg.sensing.range == 0.5
            plan = Plan.from_waypoints(plan_msg.waypoints, plan_msg.step_length)
            noise = MotionNoise.isotropic(0.2)
            fixes = plan_fixes(plan, load_landmarks(marks), Sensing.of(0.5, [0.05, 0.0, 0.05]))
            assert fixes is not None and fixes.indices == [5, 10]
            with lock:
                c = beliefs[-1].step
            l = max(c + 8, 12)
            z, r_h = (float(plan.points[l][0]) + 2.0, 10.0), ((0.1, 0.0), (0.0, 0.1))
            assist = AssistMsg(
                robot_id="r1", decision_id="d1", kind="approx_localization", step=l,
                plan_id=plan_msg.plan_id, fix_cov=r_h, fix=z,
            )  # fmt: skip
            bus.session.put(bus.keys.assist("r1"), encode(assist), encoding=encoding_of(assist))
            wait_for(lambda: beliefs[-1].step > l, 20, f"the robot past step {l}")
    with lock:
        seen = list(beliefs)
    q = step_covariances(plan, noise)
    post = predict(q, fixes, 0, np.zeros((2, 2)))[1]
    for b in seen:
        if not b.correcting and b.step < l:
            assert b.fixed == (b.step in (5, 10)), b
            np.testing.assert_allclose(b.cov, post[b.step], atol=1e-12)
    gain = kalman_gain(post[l], np.array(r_h))
    estimate = plan.points[l] + gain @ (np.array(z) - plan.points[l])
    first = next(b for b in seen if b.step == l and b.correcting)
    assert not first.fixed
    np.testing.assert_allclose(first.mean, estimate, atol=1e-12)
    np.testing.assert_allclose(first.cov, updated(post[l], np.array(r_h), gain), atol=1e-12)
    assert "approximately localized at step" in (tmp_path / "robot.log").read_text()
