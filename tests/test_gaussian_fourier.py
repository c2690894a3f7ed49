"""The Fourier rule for isotropic Gaussians (coordinator/voa/gaussian_fourier.py) against the
real-space rule (gaussian_cost), the direct-summation oracle, and relocation VOA."""

from __future__ import annotations

import numpy as np
import pytest

from coordinator.voa import engine, gaussian_cost, oracle
from coordinator.voa import gaussian_fourier as gf
from coordinator.voa.engine import Belief, compute_voa
from robots.model.costmap import CostMap
from robots.model.mapfiles import load_map
from robots.model.mapgen import free_space_path
from robots.model.motion import MotionNoise, Plan

#: The accuracy asked: 1e-9 of max|M| per Gaussian (the rule's bound is TOL = 1e-10).
RTOL = 1e-9


@pytest.fixture
def always_fourier(monkeypatch: pytest.MonkeyPatch) -> None:
    """Switch the cost model off, so small maps take the Fourier rule too."""
    monkeypatch.setattr(gf, "FIXED_NS", 0.0)
    monkeypatch.setattr(gf, "REAL_NS_PER_WINDOW_CELL", 1e30)
    monkeypatch.setattr(gf, "REAL_NS_PER_GRID_CELL", 1e30)


def scale_of(cmap: CostMap) -> float:
    return max(float(np.abs(cmap.values).max()), abs(cmap.outside_cost))


def random_map(rng: np.random.Generator) -> CostMap:
    """Negative values, non-unit cells, a non-zero origin and outside cost."""
    ny, nx = rng.integers(6, 13, size=2)
    return CostMap(
        rng.random((ny, nx)) - 0.3,
        resolution=float(rng.choice([0.3, 0.5, 1.7])),
        origin=(float(rng.uniform(-4, 4)), float(rng.uniform(-4, 4))),
        outside_cost=float(rng.uniform(-0.5, 0.9)),
    )


def random_gaussians(
    cmap: CostMap, rng: np.random.Generator, n: int
) -> tuple[np.ndarray, np.ndarray]:
    """Means over the grid and up to a third of its size beyond it; σ from a fifth of a cell
    to twice the grid."""
    ny, nx = cmap.shape
    r = cmap.resolution
    lo = np.array(cmap.origin) - 0.3 * r * np.array([nx, ny])
    hi = np.array(cmap.origin) + 1.3 * r * np.array([nx, ny])
    means = lo + rng.random((n, 2)) * (hi - lo)
    sd = r * np.exp(rng.uniform(np.log(0.2), np.log(2.0 * max(nx, ny)), size=n))
    return means, sd * sd


@pytest.mark.parametrize("seed", range(6))
def test_isotropic_costs_match_the_oracle_and_the_real_space_rule(
    seed: int, always_fourier: None
) -> None:
    rng = np.random.default_rng(seed)
    cmap = random_map(rng)
    means, var = random_gaussians(cmap, rng, 40)
    values, covered = gf.isotropic_costs(cmap, means, var)
    assert covered.all()
    covs = var[:, None, None] * np.eye(2)
    real = gaussian_cost.expected_costs(cmap, means, covs)
    scale = scale_of(cmap)
    assert np.abs(values - real).max() <= RTOL * scale
    for g in range(0, 40, 5):
        want = oracle.oracle_expected_cost(cmap, means[g], covs[g])
        assert abs(values[g] - want) <= RTOL * scale


@pytest.mark.parametrize("tol", [1e-3, 1e-5, 1e-7])
def test_a_loose_tolerance_stays_within_its_bound(tol: float, always_fourier: None) -> None:
    """The stated bound holds at any tolerance (and the rule does use its slack: the error
    is not far below it at the loosest one, so the test could catch a bound too tight)."""
    rng = np.random.default_rng(11)
    cmap = random_map(rng)
    means, var = random_gaussians(cmap, rng, 200)
    values, covered = gf.isotropic_costs(cmap, means, var, tol=tol)
    assert covered.all()
    real = gaussian_cost.expected_costs(cmap, means, var[:, None, None] * np.eye(2))
    err = np.abs(values - real).max() / scale_of(cmap)
    assert err <= tol
    if tol == 1e-3:
        assert err > 1e-9


def test_far_off_gaussians_cost_the_outside_cost_and_others_fall_back(
    always_fourier: None,
) -> None:
    rng = np.random.default_rng(3)
    cmap = random_map(rng)
    far = np.array(cmap.origin) - 100 * cmap.resolution
    values, covered = gf.isotropic_costs(cmap, far[None, :], np.array([0.5]))
    assert covered.all() and values[0] == cmap.outside_cost
    # zero, anisotropic and correlated covariances: the real-space rule, value for value
    means = np.array(cmap.origin) + rng.random((3, 2)) * 3
    covs = np.array([np.zeros((2, 2)), np.diag([0.2, 0.5]), [[0.3, 0.1], [0.1, 0.2]]])
    got = gf.expected_costs(cmap, means, covs)
    np.testing.assert_array_equal(got, gaussian_cost.expected_costs(cmap, means, covs))
    with pytest.raises(ValueError, match="positive"):
        gf.isotropic_costs(cmap, means[:1], np.array([0.0]))


def test_fft_sizes_come_from_the_ladder() -> None:
    for need in [1, 9, 11, 130, 400, 641, 1000, 5000]:
        n = gf.fft_size(need)
        assert n >= need and n < 1.2 * need + 8
        e = 0
        while n >> e << e == n and (n >> e) not in gf._LADDER:
            e += 1
        assert (n >> e) in gf._LADDER and (n >> e) << e == n


def random_relocation_case(seed: int) -> tuple[CostMap, Plan, MotionNoise, list[int], Belief]:
    """A path from beyond one edge of the grid across it, a step length ≠ 1, isotropic Q and
    an isotropic Σ_c ≠ 0 at c ≥ 0."""
    rng = np.random.default_rng(seed)
    cmap = random_map(rng)
    ny, nx = cmap.shape
    r = cmap.resolution
    x0, y0 = cmap.origin
    start = [x0 - rng.uniform(0.5, 2.0) * r, y0 + rng.uniform(0.1, 0.5) * ny * r]
    end = [x0 + rng.uniform(0.6, 0.9) * nx * r, y0 + rng.uniform(0.6, 1.2) * ny * r]
    plan = Plan.from_waypoints([start, end], step_length=float(rng.choice([0.4, 0.7])) * r)
    noise = MotionNoise.isotropic(float(rng.uniform(0.05, 0.3)) * r * r)
    c = int(rng.integers(0, 3))
    belief = Belief(c, float(rng.uniform(0.05, 0.5)) * r * r * np.eye(2))
    steps = sorted({c + 1, plan.m // 2, plan.m - 1})
    return cmap, plan, noise, steps, belief


@pytest.mark.parametrize("seed", range(4))
def test_relocation_matches_todays_rule_and_the_oracle(
    seed: int, always_fourier: None, monkeypatch: pytest.MonkeyPatch
) -> None:
    cmap, plan, noise, steps, belief = random_relocation_case(seed)
    fourier = compute_voa(cmap, plan, noise, "relocation", steps, belief=belief)
    monkeypatch.setattr(engine, "FOURIER_RELOCATION", False)
    today = compute_voa(cmap, plan, noise, "relocation", steps, belief=belief)
    # every term is within RTOL·max|M|, so VOA (2(m − l + 1) terms) within that many
    terms = 2 * (plan.m + 1 - np.array(steps))
    scale = scale_of(cmap)
    assert (np.abs(fourier.voa - today.voa) <= RTOL * scale * terms).all()
    assert np.abs(fourier.unassisted - today.unassisted).max() <= RTOL * scale
    want = [oracle.oracle_relocation(cmap, plan, noise, l, belief) for l in steps]
    assert (np.abs(fourier.voa - want) <= RTOL * scale * terms).all()


def test_relocation_on_the_fine_floor_plan(monkeypatch: pytest.MonkeyPatch) -> None:
    """Issue 11's setting: 400×400 cells of 0.05 m, a 20 m path at 0.25 m steps, Q = 0.05 m²
    per step, 15 candidates — most of its Gaussians taken by the Fourier rule (the cost model
    leaves the narrowest to the real-space one), values as today's rule's."""
    cmap = load_map("example:floorplan_7")
    plan = Plan.from_waypoints(free_space_path(cmap, np.random.default_rng(1), 20.0), 0.25)
    noise = MotionNoise.isotropic(0.05)
    steps = sorted(set(np.linspace(1, plan.m - 1, 15).round().astype(int).tolist()))
    _, ls, ks = engine._relocation_terms(plan.m, steps)
    var = 0.05 * (ks - ls)[ks > ls]  # the assisted terms (Σ_{l→k} = (k − l)·Q)
    _, covered = gf.isotropic_costs(cmap, plan.points[ks[ks > ls]], var)
    assert covered.mean() > 0.9
    for belief in [Belief(), Belief(0, 0.02 * np.eye(2))]:
        fourier = compute_voa(cmap, plan, noise, "relocation", steps, belief=belief)
        monkeypatch.setattr(engine, "FOURIER_RELOCATION", False)
        today = compute_voa(cmap, plan, noise, "relocation", steps, belief=belief)
        monkeypatch.undo()
        scale = max(float(np.abs(cmap.values).max()), float(np.abs(today.voa).max()))
        assert np.abs(fourier.voa - today.voa).max() <= RTOL * scale
        assert np.abs(fourier.unassisted - today.unassisted).max() <= RTOL * scale
