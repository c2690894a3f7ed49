"""The Fourier rule for isotropic localization (coordinator/voa/localization_fourier.py) against
the engine's polar rules and the direct-summation oracle, and its parts against their
definitions."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import integrate
from scipy.special import j0

from coordinator.voa import engine, oracle
from coordinator.voa import localization_fourier as lf
from coordinator.voa.engine import OUTER_SIGMAS, Belief, compute_voa
from robots.model.costmap import CostMap
from robots.model.motion import MotionNoise, Plan

#: The accuracy asked of the rule: 1e-9 of max(max|VOA|, max|M|).
RTOL = 1e-9


def fourier_voa(
    cmap: CostMap, plan: Plan, noise: MotionNoise, steps: list[int], belief: Belief
) -> np.ndarray:
    """VOA_L by the Fourier rule, from the engine's own step-unit set-up."""
    s = engine._setup(*engine.in_step_units(cmap, plan, noise, belief))[0]
    q = float(s.noise.q[0, 0])
    var = [float(s.sigma[l][0, 0]) for l in steps]
    radii = [OUTER_SIGMAS * math.sqrt(v) + 0.5 for v in var]
    after = lf.expected_after(s.cmap, s.plan.points, q, steps, var, radii)
    return np.array([s.unassisted[l + 1 :].sum() for l in steps]) - after


def polar_voa(
    cmap: CostMap,
    plan: Plan,
    noise: MotionNoise,
    steps: list[int],
    belief: Belief,
    monkeypatch: pytest.MonkeyPatch,
) -> np.ndarray:
    """VOA_L by the engine's polar rules (the Fourier rule switched off), refined tightly."""
    monkeypatch.setattr(engine, "FOURIER_ISOTROPIC", False, raising=False)
    voa = compute_voa(cmap, plan, noise, "localization", steps, belief=belief, rtol=1e-11).voa
    monkeypatch.undo()
    return voa


def scale_of(cmap: CostMap, voa: np.ndarray) -> float:
    return max(float(np.abs(voa).max()), float(np.abs(cmap.values).max()), abs(cmap.outside_cost))


def random_case(seed: int) -> tuple[CostMap, Plan, MotionNoise, list[int], Belief]:
    """A random map with negative values, non-unit cells, a non-zero origin and outside
    cost; a path from near one edge (partly off the grid) at a step length ≠ 1; an isotropic
    non-zero belief Σ_c."""
    rng = np.random.default_rng(seed)
    ny, nx = rng.integers(9, 15, size=2)
    res = float(rng.choice([0.35, 0.5, 0.8]))
    origin = (float(rng.uniform(-3, 3)), float(rng.uniform(-3, 3)))
    cmap = CostMap(
        rng.random((ny, nx)) - 0.3,
        resolution=res,
        origin=origin,
        outside_cost=float(rng.uniform(-0.4, 0.9)),
    )
    x0, y0 = origin
    start = [x0 + rng.uniform(-0.3, 0.6), y0 + rng.uniform(0.2, 1.0) * res]
    end = [x0 + 0.8 * nx * res, y0 + rng.uniform(0.5, 0.9) * ny * res]
    step = float(rng.choice([0.5, 0.7, 1.0]))
    plan = Plan.from_waypoints([start, end], step_length=step)
    noise = MotionNoise.isotropic(float(rng.uniform(0.05, 0.25)) * step)
    c = int(rng.integers(0, 2))
    belief = Belief(c, float(rng.uniform(0.0, 0.3)) * np.eye(2))
    steps = sorted({max(c + 1, 1), plan.m // 2, plan.m - 1})
    return cmap, plan, noise, steps, belief


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4])
def test_agrees_with_the_polar_rule_on_random_maps(
    seed: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    cmap, plan, noise, steps, belief = random_case(seed)
    new = fourier_voa(cmap, plan, noise, steps, belief)
    ref = polar_voa(cmap, plan, noise, steps, belief, monkeypatch)
    assert np.abs(new - ref).max() <= RTOL * scale_of(cmap, ref)


@pytest.mark.slow  # the oracle's polar rule node by node: ~8 s
def test_agrees_with_the_oracle() -> None:
    rng = np.random.default_rng(4)
    cmap = CostMap(rng.random((8, 9)) - 0.3, resolution=0.6, origin=(-0.5, 0.3), outside_cost=0.6)
    plan = Plan.from_waypoints([[0.4, 0.9], [3.4, 3.0]], step_length=0.6)
    noise = MotionNoise.isotropic(0.1)
    belief = Belief(1, 0.05 * np.eye(2))
    l = 2
    new = fourier_voa(cmap, plan, noise, [l], belief)
    slow = oracle.oracle_localization_exact(
        cmap, plan, noise, l, belief, radial_nodes=10, angular_nodes=64
    )
    assert abs(new[0] - slow) <= RTOL * scale_of(cmap, new)


def test_agrees_with_the_polar_rule_on_the_fine_room(
    fine_floor_map: CostMap, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The 6 m × 5 m room at 0.05 m, a 5.4 m path at 0.25 m steps, ΔΣ = 0.02 m² per step."""
    plan = Plan.from_waypoints([[-0.6, -1.4], [3.8, 1.7]], step_length=0.25)
    noise = MotionNoise.isotropic(0.02)
    steps = [3, 8, plan.m // 2, plan.m - 3]
    belief = Belief(0, np.zeros((2, 2)))
    new = fourier_voa(fine_floor_map, plan, noise, steps, belief)
    ref = polar_voa(fine_floor_map, plan, noise, steps, belief, monkeypatch)
    assert np.abs(new - ref).max() <= RTOL * scale_of(fine_floor_map, ref)


def test_constant_map_is_the_closed_form() -> None:
    """On a map equal to its outside cost c everywhere only the masses count:
    E[G] = c·(E[m'] + (m − l)·P(ρ < R)) with the annulus masses of the truncated density."""
    c = 0.7
    cmap = CostMap(np.full((6, 7), c), resolution=0.5, outside_cost=c)
    points = np.stack([np.linspace(0, 4, 11), np.linspace(0, 2, 11)], axis=1)
    var, radius, l = 3.2, 6.5 * math.sqrt(3.2) + 0.5, 4
    got = lf.expected_after(cmap, points, 0.4, [l], [var], [radius])[0]
    n_max = math.floor(radius)
    top = min(radius, n_max + 0.5)
    lo = np.maximum(np.arange(n_max + 1) - 0.5, 0)
    hi = np.minimum(np.arange(n_max + 1) + 0.5, top)
    p = np.exp(-(lo**2) / (2 * var)) - np.exp(-(hi**2) / (2 * var))
    want = c * (float(np.arange(n_max + 1) @ p) + (10 - l) * p.sum())
    assert got == pytest.approx(want, rel=1e-13)


def test_radial_transforms_match_their_integrals() -> None:
    """ĥ_l and r̂_l by the rule's quadrature (including the truncated last annulus) against
    adaptive quadrature of their defining integrals, at κ = 0 and inside the band."""
    q, var = 0.6, 5.0
    radius = 6.5 * math.sqrt(var) + 0.5
    outer = lf._Outer.of(7, var, radius)
    pieces = lf._pieces(outer, lf._gauss_order(outer, q, 60.0, 1e-14))
    kappa = np.array([0.0, 0.7, 2.3, 5.0])
    table = j0(kappa[:, None, None] * (np.arange(outer.n_max)[:, None] + pieces.eta)[None])
    h_hat, r_hat = lf._radial_values(outer, pieces, q, kappa, table)

    def f(rho: float) -> float:
        return math.exp(-rho * rho / (2 * var)) / var * rho

    for i, k in enumerate(kappa):
        want_r = sum(
            math.exp(-n * q * k * k / 2)
            * integrate.quad(
                lambda x, n=n, k=k: f(x) * j0(k * (x - n)),
                max(n - 0.5, 0),
                min(n + 0.5, outer.radius),
                epsabs=1e-15,
                epsrel=1e-13,
            )[0]
            for n in range(outer.n_max + 1)
        )
        want_h = sum(
            math.exp(-j * q * k * k / 2)
            * integrate.quad(
                lambda x, j=j, k=k: f(x) * j0(k * (x - j)),
                j - 0.5,
                outer.radius,
                epsabs=1e-15,
                epsrel=1e-13,
                limit=400,
            )[0]
            for j in range(1, outer.n_max + 1)
        )
        assert r_hat[i] == pytest.approx(want_r, abs=1e-12)
        assert h_hat[i] == pytest.approx(want_h, abs=1e-12)


def test_map_spectrum_is_the_continuous_transform() -> None:
    """The lattice values the rule builds (DFT × cell phase × r² sinc sinc) equal the exact
    transform ∫ M'(x) e^{−ik·x} dx summed cell by cell, also beyond the DFT's band."""
    rng = np.random.default_rng(3)
    cmap = CostMap(rng.random((5, 4)) - 0.5, resolution=0.7, origin=(-1.1, 0.4), outside_cost=0.2)
    n = 8
    spec = lf.map_spectrum(cmap, n)
    assert lf.map_spectrum(cmap, n) is spec  # kept on the map
    big_l = n * cmap.resolution
    r = cmap.resolution
    ox, oy = cmap.origin
    for nx_, ny_ in [(0, 0), (1, -2), (3, 5), (11, -9)]:
        kx, ky = 2 * np.pi * nx_ / big_l, 2 * np.pi * ny_ / big_l
        got = (
            spec[ny_ % n, nx_ % n]
            * r
            * r
            * np.sinc(kx * r / 2 / np.pi)
            * np.sinc(ky * r / 2 / np.pi)
            * np.exp(-1j * (kx * (ox + r / 2) + ky * (oy + r / 2)))
        )
        want = 0j
        for iy in range(5):
            for ix in range(4):
                x0, y0 = ox + ix * r, oy + iy * r
                ax = (
                    r
                    if kx == 0
                    else (np.exp(-1j * kx * (x0 + r)) - np.exp(-1j * kx * x0)) / (-1j * kx)
                )
                ay = (
                    r
                    if ky == 0
                    else (np.exp(-1j * ky * (y0 + r)) - np.exp(-1j * ky * y0)) / (-1j * ky)
                )
                want += (cmap.values[iy, ix] - 0.2) * ax * ay
        assert abs(got - want) <= 1e-13


def test_tighter_tolerance_changes_nothing_beyond_the_bound() -> None:
    """The stated bound holds against the same rule at a 1000× tighter tolerance (larger
    period, more frequencies, more nodes)."""
    cmap, plan, noise, steps, belief = random_case(7)
    s = engine._setup(*engine.in_step_units(cmap, plan, noise, belief))[0]
    q = float(s.noise.q[0, 0])
    var = [float(s.sigma[l][0, 0]) for l in steps]
    radii = [OUTER_SIGMAS * math.sqrt(v) + 0.5 for v in var]
    loose = lf.expected_after(s.cmap, s.plan.points, q, steps, var, radii)
    tight = lf.expected_after(s.cmap, s.plan.points, q, steps, var, radii, tol=1e-14)
    bound = lf.TOL * max(float(np.abs(cmap.values).max()), abs(cmap.outside_cost))
    assert np.abs(loose - tight).max() <= bound


def test_bad_inputs_are_refused() -> None:
    cmap = CostMap(np.zeros((3, 3)))
    points = np.zeros((4, 2))
    with pytest.raises(ValueError, match="per-step variance"):
        lf.expected_after(cmap, points, 0.0, [1], [1.0], [3.0])
    with pytest.raises(ValueError, match="positive variance"):
        lf.expected_after(cmap, points, 0.5, [1], [0.0], [3.0])


def test_the_engine_takes_the_rule_for_isotropic_inputs(monkeypatch: pytest.MonkeyPatch) -> None:
    """compute_voa's default exact localization is this rule (polar rules forbidden) and
    agrees with the polar rules; with too many frequencies it falls back to them."""
    cmap, plan, noise, steps, belief = random_case(2)
    ref = polar_voa(cmap, plan, noise, steps, belief, monkeypatch)

    def forbidden(*_: object) -> None:
        raise AssertionError("a polar rule was used")

    with monkeypatch.context() as mp:
        mp.setattr(engine, "expected_after", forbidden)
        mp.setattr(engine, "_localization_level", forbidden)
        got = compute_voa(cmap, plan, noise, "localization", steps, belief=belief).voa
    assert np.abs(got - ref).max() <= RTOL * scale_of(cmap, ref)
    monkeypatch.setattr(lf, "MAX_LATTICE_POINTS", 10)
    fallback = compute_voa(cmap, plan, noise, "localization", steps, belief=belief).voa
    assert np.abs(fallback - ref).max() <= 1e-6 * scale_of(cmap, ref)
