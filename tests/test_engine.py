"""The fast engine against the direct-summation oracle, and bad inputs."""

from __future__ import annotations

import itertools
import zlib

import numpy as np
import pytest
from scipy import integrate
from scipy.stats import norm

from coordinator.voa import engine, oracle
from coordinator.voa.engine import Belief, compute_voa
from coordinator.voa.gaussian_cost import expected_costs
from robots.model.costmap import CostMap, MapError
from robots.model.motion import ModelError, MotionNoise, Plan, paper_candidates, resolve_candidates

RTOL = 1e-9


def random_map(seed: int, shape: tuple[int, int] = (12, 14), outside: float = 0.7) -> CostMap:
    rng = np.random.default_rng(seed)
    return CostMap(rng.random(shape) - 0.3, resolution=1.0, origin=(0.0, 0.0), outside_cost=outside)


def random_cov(rng: np.random.Generator, kind: str) -> np.ndarray:
    if kind == "diagonal":
        return np.diag(rng.uniform(0.01, 6.0, 2))
    if kind == "full":
        a = rng.normal(size=(2, 2))
        return a @ a.T + 0.01 * np.eye(2)
    if kind == "correlated":
        rho = rng.choice([0.95, -0.999, 0.99999])
        s = rng.uniform(0.3, 3.0, 2)
        return np.array([[s[0] ** 2, rho * s[0] * s[1]], [rho * s[0] * s[1], s[1] ** 2]])
    if kind == "axis-degenerate":
        return np.diag([0.0, rng.uniform(0.1, 2.0)])
    return np.zeros((2, 2))


@pytest.mark.parametrize("kind", ["diagonal", "full", "correlated", "axis-degenerate", "zero"])
def test_expected_cost_matches_oracle(kind: str) -> None:
    # A seed fixed by the kind's name: ``hash`` of a str is salted per process (PYTHONHASHSEED),
    # so seeding with it drew different data on every run.
    rng = np.random.default_rng(zlib.crc32(kind.encode()))
    cmap = CostMap(rng.random((9, 11)) - 0.4, resolution=0.7, origin=(-2.0, 1.0), outside_cost=0.4)
    # Means inside, near and beyond the map edge, so the outside cost matters.
    means = rng.uniform([-5.0, -2.0], [9.0, 10.0], size=(12, 2))
    covs = np.array([random_cov(rng, kind) for _ in means])
    fast = expected_costs(cmap, means, covs)
    slow = np.array(
        [oracle.oracle_expected_cost(cmap, m, c) for m, c in zip(means, covs, strict=True)]
    )
    np.testing.assert_allclose(fast, slow, rtol=RTOL, atol=1e-13)


def test_correlated_gaussians_on_a_one_cell_map() -> None:
    # The paper recipe's cell probabilities: one correlated Gaussian per lattice cell on a
    # one-cell map, means from far below to far above it, batched together.  A window that
    # starts above the top row once read past the padded grid.
    cell = CostMap(np.ones((1, 1)))
    cov = np.array([[1.36, 0.58], [0.58, 1.44]])
    gx, gy = np.meshgrid(np.arange(-9.0, 9.0), np.arange(-9.0, 9.0))
    means = np.stack([gx.ravel() + 0.4, gy.ravel() + 0.3], -1)
    fast = expected_costs(cell, means, np.broadcast_to(cov, (len(means), 2, 2)))
    slow = np.array([oracle.oracle_expected_cost(cell, m, cov) for m in means])
    np.testing.assert_allclose(fast, slow, rtol=RTOL, atol=1e-14)
    assert fast.sum() == pytest.approx(1.0, rel=1e-9)  # the cell's mass over all shifts


def test_rank_one_covariance_is_exact_line_integral() -> None:
    cmap = random_map(3, shape=(8, 9), outside=0.25)
    direction = np.array([0.6, 0.8])
    lam = 2.5
    mean = np.array([4.2, 3.1])
    fast = expected_costs(cmap, mean[None], (lam * np.outer(direction, direction))[None])[0]
    # Independent check: integrate M along the line against the 1-D density, split at edges.
    sd = np.sqrt(lam)
    cuts = sorted(
        {(e - mean[0]) / direction[0] for e in cmap.x_edges()}
        | {(e - mean[1]) / direction[1] for e in cmap.y_edges()}
        | {-12 * sd, 12 * sd}
    )
    cuts = [t for t in cuts if -12 * sd <= t <= 12 * sd]

    def f(t: float) -> float:
        return float(cmap.lookup(mean + t * direction)) * norm.pdf(t, scale=sd)

    line = sum(integrate.quad(f, a, b, epsabs=1e-14)[0] for a, b in itertools.pairwise(cuts))
    assert fast == pytest.approx(line, rel=1e-9)


NOISES = {
    "isotropic": MotionNoise.isotropic(0.5),
    "anisotropic": MotionNoise.world(0.6, 0.0, 0.25),
    "full": MotionNoise.world(0.5, 0.2, 0.4),
    "path-frame": MotionNoise.path_frame(0.6, 0.3),
}
# Starts near the lower-left corner, bends, and runs along the right edge of the map.
EDGE_PATH = [[0.6, 0.8], [6.0, 9.0], [13.2, 4.0]]
BELIEF = Belief(1, np.array([[0.3, 0.1], [0.1, 0.2]]))


#: Correlated kernels: the oracle integrates each one cell by cell, seconds per case.
SLOW_NOISES = {"full", "path-frame"}


@pytest.mark.parametrize(
    "noise_name",
    [pytest.param(n, marks=pytest.mark.slow) if n in SLOW_NOISES else n for n in NOISES],
)
def test_relocation_matches_oracle(noise_name: str) -> None:
    cmap = random_map(1)
    plan = Plan.from_waypoints(EDGE_PATH)
    noise = NOISES[noise_name]
    steps = [2, 5, plan.m - 1]
    fast = compute_voa(cmap, plan, noise, "relocation", steps, belief=BELIEF).voa
    slow = [oracle.oracle_relocation(cmap, plan, noise, l, BELIEF) for l in steps]
    np.testing.assert_allclose(fast, slow, rtol=RTOL, atol=1e-12)


@pytest.mark.slow  # the oracle's cell-by-cell sums: 5–20 s per case
@pytest.mark.parametrize("noise_name", list(NOISES))
def test_localization_paper_matches_oracle(noise_name: str) -> None:
    noise = NOISES[noise_name]
    if noise_name in ("isotropic", "anisotropic"):
        cmap = random_map(2)
        plan = Plan.from_waypoints(EDGE_PATH)
        steps = [3, 7]
    else:
        # Correlated kernels (the oracle evaluates each one cell by cell, slowly): a smaller
        # map and path, still along the lower-left edge with the outside cost in reach.
        cmap = random_map(2, shape=(7, 8))
        plan = Plan.from_waypoints([[0.6, 0.8], [5.5, 4.0]])
        steps = [3]
    fast = compute_voa(cmap, plan, noise, "localization", steps, belief=BELIEF, method="paper")
    slow = [oracle.oracle_localization_paper(cmap, plan, noise, l, BELIEF) for l in steps]
    np.testing.assert_allclose(fast.voa, slow, rtol=RTOL, atol=1e-12)


@pytest.mark.slow  # the oracle's polar rule node by node: 30–45 s per case
@pytest.mark.parametrize("noise_name", ["isotropic", "path-frame", "full"])
def test_localization_exact_matches_oracle(
    noise_name: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Small on purpose: the oracle evaluates every node of a fine polar rule one Gaussian
    # and one cell at a time.  Path-frame and full world-frame noise make every kernel
    # correlated (one bivariate-normal evaluation per cell in the oracle), so those cases
    # are smaller still: a 4×5 map with the path along its lower-left edge, four annuli.
    # Full Q takes the fast rule through the mixture split of its kernels (StepQ), path-frame
    # Q the general rule.
    if noise_name == "isotropic":
        cmap = random_map(4, shape=(8, 9), outside=0.6)
        plan = Plan.from_waypoints([[1.5, 1.0], [7.5, 6.0]])
        noise = NOISES["isotropic"]
        belief = Belief(1, np.array([[0.2, 0.05], [0.05, 0.3]]))
        l = 3
    else:
        cmap = random_map(4, shape=(4, 5), outside=0.6)
        plan = Plan.from_waypoints([[0.7, 0.6], [3.9, 3.1]])
        if noise_name == "path-frame":
            noise = MotionNoise.path_frame(0.2, 0.08)
        else:
            noise = MotionNoise.world(0.14, 0.05, 0.11)
        belief = Belief(1, np.array([[0.05, 0.01], [0.01, 0.04]]))
        l = 2
    if noise_name != "path-frame":  # these must take the fast rule, not the general one
        monkeypatch.setattr(engine, "_localization_level", _general_rule_forbidden)
    fast = compute_voa(
        cmap, plan, noise, "localization", [l], belief=belief, method="exact", rtol=1e-11
    )
    # 48 angles agree with 96 to ~1e-13 here; the radial rule needs its 10 nodes.
    slow = oracle.oracle_localization_exact(
        cmap, plan, noise, l, belief, radial_nodes=10, angular_nodes=48 if l == 2 else 96
    )
    assert fast.voa[0] == pytest.approx(slow, rel=RTOL)


def _general_rule_forbidden(*_: object) -> float:
    raise AssertionError("the general polar rule was used")


def test_exact_localization_is_refined_to_its_tolerance() -> None:
    cmap = random_map(5, shape=(30, 30), outside=0.0)
    plan = Plan.from_waypoints([[3.0, 4.0], [25.0, 22.0]])
    noise = MotionNoise.isotropic(0.2)
    steps = [8, 20]
    default = compute_voa(cmap, plan, noise, "localization", steps).voa
    tight = compute_voa(cmap, plan, noise, "localization", steps, rtol=1e-10).voa
    assert np.all(np.abs(default - tight) <= 1e-6 * np.abs(tight))


def test_constant_map_gives_closed_form() -> None:
    # On M ≡ 1 relocation changes nothing and localization costs exactly E[m'] extra steps.
    cmap = CostMap(np.ones((60, 60)), outside_cost=1.0)
    plan = Plan.from_waypoints([[20.0, 20.0], [40.0, 40.0]])
    noise = MotionNoise.isotropic(0.2)
    reloc = compute_voa(cmap, plan, noise, "relocation", [10]).voa[0]
    loc = compute_voa(cmap, plan, noise, "localization", [10]).voa[0]
    sigma2 = 0.2 * 10
    r = np.linspace(0, 40, 400001)
    rayleigh = r / sigma2 * np.exp(-(r**2) / (2 * sigma2))
    expected_m = np.trapezoid(np.rint(r) * rayleigh, r)
    assert reloc == pytest.approx(0.0, abs=1e-12)
    assert loc == pytest.approx(-expected_m, rel=1e-6)


def test_paper_candidates() -> None:
    assert paper_candidates(72) == [9, 12, 15, 18, 21, 24, 27, 30, 33, 36, 39, 42, 45, 48, 51]
    plan = Plan.from_waypoints([[10, 10], [70, 70]])
    assert resolve_candidates(plan, "all") == list(range(1, plan.m))


@pytest.mark.parametrize(
    ("values", "match"),
    [
        (np.array([[0.0, np.nan]]), "non-finite"),
        (np.array([[0.0, np.inf]]), "non-finite"),
        (np.zeros((0, 3)), "empty"),
        (np.zeros(4), "2-D"),
        (np.zeros((2, 2, 2)), "2-D"),
    ],
)
def test_bad_maps_are_refused(values: np.ndarray, match: str) -> None:
    with pytest.raises(MapError, match=match):
        CostMap(values)


def test_bad_resolution_is_refused() -> None:
    with pytest.raises(MapError, match="resolution"):
        CostMap(np.zeros((2, 2)), resolution=0.0)


@pytest.mark.parametrize(
    ("waypoints", "match"),
    [
        ([[1.0, 1.0]], "two distinct"),
        ([[1.0, 1.0], [1.0, 1.0]], "two distinct"),
        ([[0.0, 0.0], [np.nan, 1.0]], "finite"),
        ([1.0, 2.0, 3.0], "pairs"),
    ],
)
def test_degenerate_paths_are_refused(waypoints: list, match: str) -> None:
    with pytest.raises(ModelError, match=match):
        Plan.from_waypoints(waypoints)


@pytest.mark.parametrize(
    ("q", "match"),
    [
        ([[0.2, 0.5], [0.5, 0.2]], "positive semi-definite"),
        ([[-0.1, 0.0], [0.0, 0.2]], "positive semi-definite"),
        ([[0.2, 0.1], [0.0, 0.2]], "symmetric"),
        ([[0.2, np.nan], [np.nan, 0.2]], "non-finite"),
    ],
)
def test_bad_noise_is_refused(q: list, match: str) -> None:
    with pytest.raises(ModelError, match=match):
        MotionNoise(np.array(q))


def test_out_of_range_candidates_are_refused() -> None:
    cmap = random_map(0)
    plan = Plan.from_waypoints([[1.0, 1.0], [9.0, 9.0]])
    noise = MotionNoise.isotropic(0.2)
    for bad in ([0], [plan.m], [-3], [plan.m + 5]):
        with pytest.raises(ModelError, match="out of range"):
            compute_voa(cmap, plan, noise, "relocation", bad)
    with pytest.raises(ModelError, match="out of range"):
        compute_voa(cmap, plan, noise, "relocation", [2], belief=Belief(5))
    with pytest.raises(ModelError, match="unknown candidate set"):
        compute_voa(cmap, plan, noise, "relocation", "some")
