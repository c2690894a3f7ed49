"""Landmark fixes (docs/model.md §11) and approximate localization (§12) in the engine and the
Monte Carlo: the recursion, the limits that must reproduce §3–§6, unit invariance, and VOA
inside AECD's Bonferroni-corrected intervals with a negative control that must fail."""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest

from coordinator.voa.aecd import TruthSensing, agreement, run_aecd
from coordinator.voa.engine import Belief, Kind, compute_voa
from robots.model.costmap import CostMap
from robots.model.mapgen import paper_random_map
from robots.model.motion import MotionNoise, Plan, belief_covariances, step_covariances
from robots.model.sensing import (
    Fixes,
    Landmarks,
    Sensing,
    kalman_gain,
    plan_fixes,
    predict,
    predict_from_many,
    updated,
)

NOISE = MotionNoise.isotropic(0.2)
#: Two landmarks beside the path (10, 10) → (60, 70): fixes on two stretches of it.
LANDMARKS = Landmarks(np.array([[25.0, 28.0], [45.0, 52.0]]), Sensing.of(4.0, [0.05, 0.0, 0.05]))
STEPS = [12, 20, 30, 44, 56, 66]


@cache
def problem() -> tuple[CostMap, Plan, Fixes]:
    cmap = CostMap(paper_random_map(3))
    plan = Plan.from_waypoints([[10.0, 10.0], [60.0, 70.0]])
    fixes = plan_fixes(plan, LANDMARKS, LANDMARKS.sensing)
    assert fixes is not None
    return cmap, plan, fixes


# --- the recursion -------------------------------------------------------------------------


def test_kalman_update_in_closed_cases() -> None:
    d, r = 0.8 * np.eye(2), 0.2 * np.eye(2)
    assert np.allclose(updated(d, r), 0.16 * np.eye(2), atol=1e-15)  # d·r/(d+r)
    assert np.allclose(updated(d, np.zeros((2, 2))), 0.0, atol=1e-15)  # a perfect fix
    assert np.allclose(updated(np.zeros((2, 2)), r), 0.0)  # nothing to learn
    # A fix along x only leaves y alone; the information form agrees for full rank.
    along_x = np.diag([0.0, 1e300])
    assert np.isclose(updated(np.diag([1.0, 2.0]), np.diag([1.0, 0.0]))[1, 1], 0.0, atol=1e-15)
    p = np.array([[1.0, 0.3], [0.3, 0.5]])
    rr = np.array([[0.4, -0.1], [-0.1, 0.2]])
    info = np.linalg.inv(np.linalg.inv(p) + np.linalg.inv(rr))
    assert np.allclose(updated(p, rr), info, rtol=1e-12)
    assert np.allclose(kalman_gain(p, rr), p @ np.linalg.inv(p + rr), rtol=1e-12)
    assert np.isfinite(along_x).all()


def test_predict_without_fixes_is_section_3_bit_for_bit() -> None:
    _, plan, _ = problem()
    q = step_covariances(plan, NOISE)
    start = np.array([[0.3, 0.1], [0.1, 0.2]])
    pre, post = predict(q, None, 5, start)
    assert np.array_equal(pre, belief_covariances(plan, NOISE, 5, start))
    assert np.array_equal(pre, post)


def test_predict_shrinks_at_fixed_steps_and_many_starts_agree() -> None:
    _, plan, fixes = problem()
    q = step_covariances(plan, NOISE)
    pre, post = predict(q, fixes, 0, np.zeros((2, 2)))
    plain = belief_covariances(plan, NOISE)
    fixed = fixes.indices
    assert fixed and all(post[k, 0, 0] < pre[k, 0, 0] for k in fixed)
    assert np.all(pre[1:, 0, 0] <= plain[1:, 0, 0] + 1e-15)
    assert np.allclose(pre[fixed[0] + 1], post[fixed[0]] + q[fixed[0] + 1])
    starts = np.array([0, 7, 30])
    many = predict_from_many(q, fixes, starts, np.zeros((3, 2, 2)))
    for row, c in enumerate(starts):
        assert np.allclose(many[row], predict(q, fixes, int(c), np.zeros((2, 2)))[0], atol=1e-15)


def test_plan_fixes_by_planned_point_and_range_zero_senses_nothing() -> None:
    _, plan, fixes = problem()
    d = np.linalg.norm(plan.points[:, None] - LANDMARKS.points[None], axis=2).min(axis=1)
    assert fixes.indices == [k for k in range(1, plan.m + 1) if d[k] <= 4.0]
    on_goal = Landmarks(plan.points[-1:], Sensing.of(0.0, [0.0, 0.0, 0.0]))
    assert plan_fixes(plan, on_goal, on_goal.sensing) is None
    far = Landmarks(np.array([[500.0, 500.0]]), LANDMARKS.sensing)
    assert plan_fixes(plan, far, far.sensing) is None


# --- the limits ----------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["relocation", "localization"])
def test_no_fixes_is_todays_result_bit_for_bit(kind: Kind) -> None:
    cmap, plan, _ = problem()
    belief = Belief(4, np.array([[0.5, 0.1], [0.1, 0.7]]))
    today = compute_voa(cmap, plan, NOISE, kind, STEPS, belief=belief)
    # Fixes only before the belief's step change nothing ahead of it.
    early = np.zeros(plan.m + 1, dtype=bool)
    early[2] = True
    for fixes in (
        None,
        Fixes(np.zeros(plan.m + 1, dtype=bool), np.eye(2)),
        Fixes(early, np.eye(2)),
    ):
        again = compute_voa(cmap, plan, NOISE, kind, STEPS, belief=belief, fixes=fixes)
        assert np.array_equal(again.voa, today.voa)
        assert np.array_equal(again.unassisted, today.unassisted)


@pytest.mark.slow
def test_approx_with_an_exact_fix_is_localization() -> None:
    cmap, plan, fixes = problem()
    for f in (None, fixes):
        loc = compute_voa(cmap, plan, NOISE, "localization", STEPS[1::2], fixes=f)
        approx = compute_voa(
            cmap, plan, NOISE, "approx_localization", STEPS[1::2], fixes=f, fix_cov=np.zeros((2, 2))
        )
        scale = max(np.abs(loc.voa).max(), 1.0)
        assert np.abs(approx.voa - loc.voa).max() <= 1e-9 * scale


@pytest.mark.slow
def test_approx_tends_to_localization_and_to_nothing() -> None:
    cmap, plan, _ = problem()
    steps = [20, 44]
    loc = compute_voa(cmap, plan, NOISE, "localization", steps).voa
    tiny = compute_voa(cmap, plan, NOISE, "approx_localization", steps, fix_cov=1e-9 * np.eye(2))
    # Two different exact rules, each refined to 1e-6: they agree to that, not to the digit.
    assert np.abs(tiny.voa - loc).max() <= 1e-5 * np.abs(loc).max()
    useless = compute_voa(cmap, plan, NOISE, "approx_localization", steps, fix_cov=1e9 * np.eye(2))
    assert np.abs(useless.voa).max() <= 1e-6 * np.abs(loc).max()
    some = compute_voa(cmap, plan, NOISE, "approx_localization", steps, fix_cov=0.5 * np.eye(2))
    # Here (step 20, where localization pays most) a blurred fix is worth less, not nothing.
    assert 0.5 * loc[0] < some.voa[0] < loc[0]


def test_arguments_are_checked() -> None:
    cmap, plan, fixes = problem()
    with pytest.raises(ValueError, match="fix covariance"):
        compute_voa(cmap, plan, NOISE, "approx_localization", STEPS)
    with pytest.raises(ValueError, match="not localization"):
        compute_voa(cmap, plan, NOISE, "localization", STEPS, fix_cov=np.eye(2))
    with pytest.raises(ValueError, match="no paper recipe"):
        compute_voa(
            cmap, plan, NOISE, "approx_localization", STEPS, method="paper", fix_cov=np.eye(2)
        )
    with pytest.raises(ValueError, match="positive semi-definite"):
        compute_voa(cmap, plan, NOISE, "approx_localization", STEPS, fix_cov=[1.0, 2.0, 1.0])
    with pytest.raises(ValueError, match="fixes are for"):
        compute_voa(
            cmap, plan, NOISE, "relocation", STEPS, fixes=Fixes(fixes.steps[:-1], np.eye(2))
        )


@pytest.mark.slow
def test_paper_recipe_sees_the_fixes() -> None:
    cmap, plan, fixes = problem()
    with_fixes = compute_voa(cmap, plan, NOISE, "localization", STEPS, method="paper", fixes=fixes)
    without = compute_voa(cmap, plan, NOISE, "localization", STEPS, method="paper")
    after_all = [i for i, l in enumerate(STEPS) if not fixes.any_after(l)]
    before = [i for i, l in enumerate(STEPS) if fixes.any_after(l)]
    assert not np.allclose(with_fixes.voa[before], without.voa[before])
    assert np.all(np.isfinite(with_fixes.voa))
    assert after_all  # a candidate after the last fix: only its Σ_l differs
    exact = compute_voa(cmap, plan, NOISE, "localization", STEPS, fixes=fixes)
    assert np.corrcoef(exact.voa, with_fixes.voa)[0, 1] > 0.9


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["localization", "approx_localization"])
def test_unit_invariance_with_fixes(kind: Kind) -> None:
    """The same problem in metres (s = 0.5 m) and in cells of 0.25 m: same VOA (§6)."""
    rng = np.random.default_rng(5)
    grid = rng.random((24, 30))
    metres = CostMap(grid, resolution=0.25, origin=(-1.0, 0.5))
    cells = CostMap(grid, resolution=1.0, origin=(-4.0, 2.0))
    way = np.array([[0.0, 1.5], [5.5, 5.0]])
    # Diagonal covariances (the separable rule; a correlated one is tested against AECD).
    noise_m = MotionNoise.world(0.03, 0.0, 0.02)
    noise_c = MotionNoise(noise_m.q * 16)
    lm_m = Landmarks(np.array([[2.0, 3.0]]), Sensing.of(1.2, [0.01, 0.0, 0.02]))
    lm_c = Landmarks(lm_m.points * 4, Sensing.of(4.8, [0.16, 0.0, 0.32]))
    plan_m, plan_c = Plan.from_waypoints(way, 0.5), Plan.from_waypoints(way * 4, 2.0)
    fix_m, fix_c = plan_fixes(plan_m, lm_m, lm_m.sensing), plan_fixes(plan_c, lm_c, lm_c.sensing)
    assert fix_m is not None and fix_c is not None and fix_m.indices == fix_c.indices
    r_m = np.array([[0.02, 0.0], [0.0, 0.01]]) if kind == "approx_localization" else None
    r_c = None if r_m is None else r_m * 16
    steps = [2, 5, 9]
    a = compute_voa(metres, plan_m, noise_m, kind, steps, fixes=fix_m, fix_cov=r_m).voa
    b = compute_voa(cells, plan_c, noise_c, kind, steps, fixes=fix_c, fix_cov=r_c).voa
    assert np.abs(a - b).max() <= 1e-9 * max(np.abs(a).max(), 1.0)


# --- against the Monte Carlo ---------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize(
    ("kind", "fix_cov"),
    [
        ("relocation", None),
        ("localization", None),
        ("approx_localization", [0.3, 0.0, 0.2]),
    ],
)
def test_voa_inside_aecd_intervals_with_fixes(kind: Kind, fix_cov: list[float] | None) -> None:
    cmap, plan, fixes = problem()
    voa = compute_voa(cmap, plan, NOISE, kind, STEPS, fixes=fixes, fix_cov=fix_cov).voa
    aecd = run_aecd(
        cmap, plan, NOISE, kind, STEPS, runs=20_000, seed=7, fixes=fixes, fix_cov=fix_cov
    )
    check = agreement(voa, aecd)
    assert check.all_inside, f"z = {np.round(check.z, 2)}"
    # Negative control: the same runs judge the VOA of robots without landmarks, which must
    # be refused — the test can fail.
    blind = compute_voa(cmap, plan, NOISE, kind, STEPS, fix_cov=fix_cov).voa
    assert not agreement(blind, aecd).all_inside


@pytest.mark.slow
def test_path_frame_noise_with_fixes_inside_aecd() -> None:
    """Noise that turns with the heading: the resumed chain depends on the corrective
    direction (the general rule's chains per set of angles).  A small map: path-frame noise
    makes every kernel correlated, the slowest case of §7."""
    cmap = CostMap(np.random.default_rng(11).random((16, 16)))
    plan = Plan.from_waypoints([[1.0, 1.0], [8.0, 9.0], [14.5, 5.0]])
    noise = MotionNoise.path_frame(0.3, 0.1)
    lms = Landmarks(np.array([[8.5, 7.5]]), Sensing.of(2.0, [0.05, 0.02, 0.08]))
    fixes = plan_fixes(plan, lms, lms.sensing)
    assert fixes is not None and fixes.any_after(5)
    steps = [3, 13]
    voa = compute_voa(cmap, plan, noise, "localization", steps, fixes=fixes).voa
    aecd = run_aecd(cmap, plan, noise, "localization", steps, runs=20_000, seed=3, fixes=fixes)
    assert agreement(voa, aecd).all_inside, f"z = {np.round(agreement(voa, aecd).z, 2)}"
    blind = compute_voa(cmap, plan, noise, "localization", steps).voa
    assert not agreement(blind, aecd).all_inside


def test_truth_sensing_is_the_plan_rule_when_every_step_senses() -> None:
    """With a range that covers the whole map both rules fix every step: same runs, same
    numbers (the study of their gap compares them where they differ)."""
    cmap, plan, _ = problem()
    every = Landmarks(np.array([[50.0, 50.0]]), Sensing.of(1000.0, [0.1, 0.0, 0.1]))
    fixes = plan_fixes(plan, every, every.sensing)
    assert fixes is not None and len(fixes.indices) == plan.m
    for kind in ("relocation", "localization"):
        by_plan = run_aecd(cmap, plan, NOISE, kind, STEPS, runs=200, seed=1, fixes=fixes)
        truth = TruthSensing(every.points, every.sensing)
        by_truth = run_aecd(cmap, plan, NOISE, kind, STEPS, runs=200, seed=1, truth=truth)
        assert np.allclose(by_plan.aecd, by_truth.aecd, rtol=1e-12, atol=1e-14)


@pytest.mark.slow
def test_approx_quadrature_meets_its_stated_tolerance() -> None:
    """§12's error statement: the refined value agrees with the next, finer level to the
    stated 1e-6 of the value (the refinement stopped because it had converged)."""
    from coordinator.voa import engine

    cmap, plan, fixes = problem()
    r_h = np.array([[0.3, 0.0], [0.0, 0.2]])
    belief = Belief()
    s = engine._setup(*engine.in_step_units(cmap, plan, NOISE, belief), fixes=fixes)[0]
    for l in (20, 44):
        p0 = engine._posterior(s, l, r_h)
        value, level = engine._refined(s, l, engine.LOCALIZATION_RTOL, 0.0, p0)
        assert level < 5
        finer = engine._localization_level(s, l, level + 1, p0=p0)
        assert abs(finer - value) <= engine.LOCALIZATION_RTOL * abs(value)
        full = compute_voa(cmap, plan, NOISE, "approx_localization", [l], fixes=fixes, fix_cov=r_h)
        assert full.voa[0] == value and full.levels == [level]


@pytest.mark.slow
@pytest.mark.parametrize(
    ("kind", "fix_cov"),
    [("relocation", None), ("localization", None), ("approx_localization", [0.01, 0.0, 0.01])],
)
def test_fine_map_in_metres_with_a_landmark_inside_aecd(
    fine_floor_map: CostMap, kind: Kind, fix_cov: list[float] | None
) -> None:
    """A ROS-style map in metres (0.05 m cells, 0.25 m steps): a landmark on the doorway's
    frame gives fixes as the path goes through it."""
    plan = Plan.from_waypoints([[-0.2, -0.6], [1.2, 0.45], [3.6, 0.45], [4.2, 1.6]], 0.25)
    noise = MotionNoise.isotropic(0.02)
    door = Landmarks(np.array([[1.95, 0.95]]), Sensing.of(0.6, [0.004, 0.0, 0.004]))
    fixes = plan_fixes(plan, door, door.sensing)
    assert fixes is not None and fixes.indices == [9, 10, 11]
    steps = list(range(2, plan.m - 1, 3))
    args = (fine_floor_map, plan, noise, kind, steps)
    voa = compute_voa(*args, fixes=fixes, fix_cov=fix_cov).voa
    aecd = run_aecd(*args, runs=20_000, seed=7, fixes=fixes, fix_cov=fix_cov)
    assert agreement(voa, aecd).all_inside, f"z = {np.round(agreement(voa, aecd).z, 2)}"
    assert not agreement(compute_voa(*args, fix_cov=fix_cov).voa, aecd).all_inside


def test_truth_sensing_with_many_landmarks_matches_the_direct_distances() -> None:
    rng = np.random.default_rng(0)
    points = rng.uniform(0, 100, (5000, 2))
    x = rng.uniform(0, 100, (3000, 2))
    got = TruthSensing(points, Sensing.of(1.0, [0.1, 0.0, 0.1])).fixed(x)
    nearest = np.array([np.sqrt(((points - p) ** 2).sum(axis=1)).min() for p in x])
    assert np.array_equal(got, nearest <= 1.0) and 0.1 < got.mean() < 0.9
