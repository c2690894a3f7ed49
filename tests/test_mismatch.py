"""The differential-drive robot and the model-mismatch study (the paper's lab experiment)."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from coordinator.evaluation.mismatch import (
    FloorMaps,
    MismatchResult,
    fit_growth,
    markdown,
    run_mismatch_study,
    visit_difference,
)
from robots.model.costmap import CostMap
from robots.model.diffdrive import (
    LAB_COURSE,
    Course,
    DiffDriveNoise,
    draw,
    position_errors,
    simulate,
)
from robots.model.motion import Plan


@pytest.fixture(scope="module")
def small_study() -> MismatchResult:
    return run_mismatch_study(maps=20, runs=200, seed=3)


def _runs(runs: int = 400, seed: int = 1, noise: DiffDriveNoise | None = None):
    draws = draw(np.random.default_rng(seed), runs, LAB_COURSE)
    return draws, simulate(LAB_COURSE, noise or DiffDriveNoise(), draws)


def test_lab_course_matches_the_plan() -> None:
    plan = Plan.from_waypoints(LAB_COURSE.waypoints, step_length=0.1)
    assert LAB_COURSE.m == plan.m == 60
    assert LAB_COURSE.waypoint_steps.tolist() == [0, 10, 25, 35, 50, 60]
    np.testing.assert_allclose(LAB_COURSE.planned_points(), plan.points, atol=1e-12)
    np.testing.assert_allclose(np.abs(LAB_COURSE.turn_angles), [0, *[np.pi / 2] * 4])
    # 4 quarter turns at 0.2 rad/s plus 60 s of driving.
    assert LAB_COURSE.duration == pytest.approx(60 + 2 * np.pi / 0.2)


def test_course_refuses_segments_off_the_sample_grid() -> None:
    with pytest.raises(ValueError, match="whole number of samples"):
        Course(np.array([[0.0, 0.0], [1.05, 0.0]]))
    with pytest.raises(ValueError, match="≥ 2"):
        Course(np.array([[0.0, 0.0]]))


def test_zero_noise_follows_the_plan_and_relocation_changes_nothing() -> None:
    draws, x = _runs(50, noise=DiffDriveNoise.zero())
    np.testing.assert_allclose(x, np.broadcast_to(LAB_COURSE.planned_points(), x.shape), atol=1e-12)
    for i in range(1, 5):
        relocated = simulate(LAB_COURSE, DiffDriveNoise.zero(), draws, relocate_at=i)
        np.testing.assert_allclose(relocated, x, atol=1e-12)


def test_error_grows_with_distance() -> None:
    _, x = _runs()
    spread = (position_errors(LAB_COURSE, x) ** 2).sum(axis=2).mean(axis=0)
    at_waypoints = spread[LAB_COURSE.waypoint_steps]
    assert at_waypoints[0] == 0.0
    assert np.all(np.diff(at_waypoints) > 0)
    # Defaults: a few cm to a dm or two by the end (s.d. per axis).
    assert 0.03 < np.sqrt(spread[-1] / 2) < 0.3


def test_relocation_resets_position_and_heading() -> None:
    draws, x = _runs()
    for i in range(1, 5):
        l = int(LAB_COURSE.waypoint_steps[i])
        relocated = simulate(LAB_COURSE, DiffDriveNoise(), draws, relocate_at=i)
        np.testing.assert_array_equal(relocated[:, :l], x[:, :l])
        np.testing.assert_allclose(
            relocated[:, l], np.broadcast_to(LAB_COURSE.waypoints[i], (400, 2))
        )
        after = position_errors(LAB_COURSE, relocated)[:, -1]
        before = position_errors(LAB_COURSE, x)[:, -1]
        assert (after**2).sum(axis=1).mean() < (before**2).sum(axis=1).mean()
    # Only heading noise before l: relocation there undoes it all, so the rest is on the plan.
    only_early = DiffDriveNoise(turn_sd=0.0, turn_rel_sd=0.0, heading_sd=0.01, speed_sd=0.0)
    draws.heading[:, 25:] = 0.0
    relocated = simulate(LAB_COURSE, only_early, draws, relocate_at=2)
    np.testing.assert_allclose(
        relocated[:, 25:],
        np.broadcast_to(LAB_COURSE.planned_points()[25:], (400, 36, 2)),
        atol=1e-12,
    )
    with pytest.raises(ValueError, match="interior waypoint"):
        simulate(LAB_COURSE, DiffDriveNoise(), draws, relocate_at=5)


def test_fit_recovers_a_linear_isotropic_random_walk() -> None:
    rng = np.random.default_rng(0)
    steps = rng.normal(0.0, np.sqrt(4e-4), size=(20_000, 60, 2))
    errors = np.concatenate([np.zeros((20_000, 1, 2)), np.cumsum(steps, axis=1)], axis=1)
    fit = fit_growth(errors)
    assert fit.delta_sigma == pytest.approx(4e-4, rel=0.03)
    assert fit.exponent == pytest.approx(1.0, abs=0.05)
    assert fit.relative_residual < 0.05
    assert fit.isotropy_min > 0.8


def test_fitted_delta_sigma_is_positive_and_matches_the_robot() -> None:
    _, x = _runs(2000)
    fit = fit_growth(position_errors(LAB_COURSE, x))
    k = np.arange(61)
    assert fit.delta_sigma > 0
    # Close to the measured growth: at the end of the path within a factor of 2 ...
    assert 0.5 < fit.delta_sigma * 60 / fit.per_axis_var[-1] < 2
    # ... and is its best linear summary: no other slope has a smaller squared error.
    loss = [
        float(((fit.per_axis_var - s * k) ** 2).sum())
        for s in fit.delta_sigma * np.array([0.9, 1.0, 1.1])
    ]
    assert loss[1] < min(loss[0], loss[2])
    # Honest mismatch: heading errors make the real growth super-linear and anisotropic.
    assert fit.exponent > 1.3 and fit.isotropy_min < 0.5


def test_visit_counts_give_the_cost_map_lookup_cost() -> None:
    floor = FloorMaps()
    draws, x = _runs(100)
    relocated = simulate(LAB_COURSE, DiffDriveNoise(), draws, relocate_at=3)
    grid = floor.draw(np.random.default_rng(5), 1)[0]
    cmap = CostMap(grid, resolution=floor.resolution, origin=floor.origin)
    direct = cmap.lookup(x[:, 35:]).sum(axis=1) - cmap.lookup(relocated[:, 35:]).sum(axis=1)
    counts = visit_difference(floor, x, relocated, 35)
    np.testing.assert_allclose(counts @ np.append(grid.ravel(), 0.0), direct, atol=1e-12)
    # Far off the grid counts as outside.
    assert floor.cells(np.array([[-10.0, 1.0], [1.0, 99.0]])).tolist() == [35 * 50] * 2


def test_zero_noise_study_has_zero_aecd_and_voa() -> None:
    result = run_mismatch_study(maps=3, runs=10, seed=0, noise=DiffDriveNoise.zero())
    assert result.fit.delta_sigma < 1e-25  # rounding of the driven path only
    assert result.fit.exponent == 0.0 and result.fit.isotropy_end == 1.0
    np.testing.assert_array_equal(result.aecd, 0.0)
    np.testing.assert_array_equal(result.sd, 0.0)
    np.testing.assert_allclose(result.voa, 0.0, atol=1e-12)
    assert result.within_sd_share == result.within_ci_share == 1.0


def test_small_study_agrees_within_one_sd(small_study: MismatchResult) -> None:
    r = small_study
    assert r.voa.shape == r.aecd.shape == r.sd.shape == (20, 4)
    assert r.steps == [10, 25, 35, 50]
    assert 0.0 <= r.within_ci_share <= r.within_sd_share <= 1.0
    # The paper's lab finding (3999 of 4000) survives the model mismatch ...
    assert r.within_sd_share >= 0.9
    # ... and VOA tracks AECD, though not to within the Monte Carlo error everywhere.
    assert np.corrcoef(r.voa.ravel(), r.aecd.ravel())[0, 1] > 0.6
    assert r.wall_time_s < 10


def test_report_is_plain_and_complete(small_study: MismatchResult) -> None:
    d = small_study.to_dict()
    text = json.dumps(d, allow_nan=False)
    assert json.loads(text)["pairs"] == 80
    assert d["within_sd"] == round(d["within_sd_share"] * 80)
    assert d["delta_sigma_m2_per_step"] > 0
    paragraph = markdown(small_study)
    assert f"{d['within_sd']} of 80" in paragraph and "3999 of 4000" in paragraph


def test_study_is_deterministic_by_seed(small_study: MismatchResult) -> None:
    again = run_mismatch_study(maps=20, runs=200, seed=3)
    for name in ("voa", "aecd", "sd", "ci_half"):
        np.testing.assert_array_equal(getattr(again, name), getattr(small_study, name))
    other = run_mismatch_study(maps=20, runs=200, seed=4)
    assert not np.array_equal(other.aecd, small_study.aecd)


def test_study_refuses_bad_sizes() -> None:
    with pytest.raises(ValueError, match="maps"):
        run_mismatch_study(maps=0)
    with pytest.raises(ValueError, match="runs"):
        run_mismatch_study(maps=1, runs=1)


def test_default_study_is_fast_enough() -> None:
    started = time.perf_counter()
    result = run_mismatch_study(maps=100, runs=500, seed=0)
    # A tenth of the default maps; the full study is budgeted at 20 s.
    assert time.perf_counter() - started < 4
    assert result.within_sd_share >= 0.9
