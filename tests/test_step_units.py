"""Localization in real units (spec voa-model.md §6): the corrective path takes
``m' = round(d / s)`` steps of the plan's step length ``s``, so VOA does not depend on the
unit of length.  The same geometry in metres and in cells (lengths ×1/r, variances ×1/r²)
gives the same VOA; the oracle and the Monte Carlo agree with the engine at ``s ≠ 1``.

Before the fix the corrective path took ``round(d)`` steps of length 1 whatever ``s`` was:
the issue's example (paper map 0, path (10,10)→(70,70), candidate 40) gave −1.66 in cells
and −1.31 at resolution 0.5 with every length halved.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from coordinator.voa import oracle
from coordinator.voa.aecd import agreement, run_aecd
from coordinator.voa.engine import Belief, Kind, Method, compute_voa
from robots.model.costmap import CostMap
from robots.model.mapgen import paper_random_map
from robots.model.motion import MotionNoise, Plan


@dataclass(frozen=True)
class Problem:
    """One agent's VOA inputs; lengths in the map's unit."""

    cmap: CostMap
    plan: Plan
    noise: MotionNoise
    belief: Belief
    candidates: list[int]

    def voa(self, kind: Kind, method: Method = "exact") -> np.ndarray:
        return compute_voa(
            self.cmap, self.plan, self.noise, kind, self.candidates, self.belief, method
        ).voa

    def in_cells(self) -> Problem:
        """The same geometry with the map's cell as the unit of length: resolution 1, every
        other length ×1/r, every variance ×1/r²."""
        f = 1.0 / self.cmap.resolution
        cmap = CostMap(
            self.cmap.values,
            resolution=1.0,
            origin=(self.cmap.origin[0] * f, self.cmap.origin[1] * f),
            outside_cost=self.cmap.outside_cost,
        )
        plan = Plan.from_waypoints(self.plan.waypoints * f, self.plan.step_length * f)
        assert plan.m == self.plan.m
        noise = MotionNoise(self.noise.q * f * f, self.noise.frame)
        belief = Belief(self.belief.step, self.belief.cov * f * f)
        return Problem(cmap, plan, noise, belief, self.candidates)


def _scale(problem: Problem, voa: np.ndarray) -> float:
    """``max(max|VOA|, max|M|)``: the unit of the invariance tolerance."""
    m = problem.cmap
    return max(float(np.abs(voa).max()), float(np.abs(m.values).max()), abs(m.outside_cost))


def paper_map_in_metres(resolution: float) -> Problem:
    """Paper map 1 at ``resolution`` m/cell (100 × 100 cells, origin off zero), a bent path
    across it at a step length that is not a whole number of cells, anisotropic world-frame
    noise and a correlated belief at step 2."""
    r = resolution
    cmap = CostMap(paper_random_map(1), resolution=r, origin=(-3.0 * r, 2.0 * r), outside_cost=0.2)
    plan = Plan.from_waypoints(
        np.array([[12.0, 9.0], [40.0, 55.0], [80.0, 70.0]]) * r, step_length=3.0 * r
    )
    noise = MotionNoise.world(0.5 * r * r, 0.0, 0.3 * r * r)
    belief = Belief(2, np.array([[0.4, 0.1], [0.1, 0.3]]) * r * r)
    return Problem(cmap, plan, noise, belief, [5, 20, plan.m - 2])


def floor_map_in_metres(cmap: CostMap) -> Problem:
    """A short path through the doorway of the fine room (0.05 m), 0.25 m steps."""
    plan = Plan.from_waypoints([[1.0, -0.25], [2.0, 0.45], [2.9, 0.6]], step_length=0.25)
    noise = MotionNoise.world(0.01, 0.0, 0.006)
    belief = Belief(1, np.array([[0.003, 0.001], [0.001, 0.002]]))
    return Problem(cmap, plan, noise, belief, [3, 5])


CASES = [("relocation", "exact"), ("localization", "exact"), ("localization", "paper")]


@pytest.mark.parametrize(("kind", "method"), CASES)
@pytest.mark.parametrize("resolution", [0.5, 0.05])
def test_paper_map_same_voa_in_metres_and_in_cells(
    resolution: float, kind: Kind, method: Method
) -> None:
    metres = paper_map_in_metres(resolution)
    got = metres.voa(kind, method)
    want = metres.in_cells().voa(kind, method)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-9 * _scale(metres, want))


@pytest.mark.parametrize(("kind", "method"), CASES)
def test_fine_floor_map_same_voa_in_metres_and_in_cells(
    fine_floor_map: CostMap, kind: Kind, method: Method
) -> None:
    metres = floor_map_in_metres(fine_floor_map)
    got = metres.voa(kind, method)
    want = metres.in_cells().voa(kind, method)
    assert np.abs(want).max() > 1e-3  # the walls are within reach: not a vacuous comparison
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-9 * _scale(metres, want))


@pytest.mark.parametrize("method", ["exact", "paper"])
def test_the_issue_example_agrees_in_cells_and_at_half_a_metre(method: Method) -> None:
    noise = MotionNoise.isotropic(0.2)
    cells = Problem(
        CostMap(paper_random_map(0)),
        Plan.from_waypoints([[10.0, 10.0], [70.0, 70.0]]),
        noise,
        Belief(),
        [40],
    )
    halved = Problem(
        CostMap(paper_random_map(0), resolution=0.5),
        Plan.from_waypoints([[5.0, 5.0], [35.0, 35.0]], step_length=0.5),
        MotionNoise.isotropic(0.05),
        Belief(),
        [40],
    )
    want = cells.voa("localization", method)
    got = halved.voa("localization", method)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-9 * _scale(cells, want))


# --- the oracle at s ≠ 1 -------------------------------------------------------------------
#
# A map of 0.5 m cells and 0.4 m steps: the annuli of constant m' (r ∈ [(n ± ½)·0.4)) cut
# across the cells, and with x_l a few tenths of a metre off the plan m' is 0…4 here,
# where unit steps would give 0 or 1.

ORACLE_RTOL = 1e-9


def small_problem() -> Problem:
    rng = np.random.default_rng(11)
    cmap = CostMap(rng.random((4, 5)) - 0.3, resolution=0.5, origin=(-0.2, 0.1), outside_cost=0.6)
    plan = Plan.from_waypoints([[0.1, 0.35], [2.05, 1.85]], step_length=0.4)
    belief = Belief(1, np.array([[0.02, 0.004], [0.004, 0.015]]))
    return Problem(cmap, plan, MotionNoise.isotropic(0.03), belief, [2])


@pytest.mark.slow  # the oracle's polar rule node by node: ~2.5 s per case
@pytest.mark.parametrize(
    "noise", [MotionNoise.isotropic(0.03), MotionNoise.world(0.04, 0.0, 0.02)], ids=str
)
def test_exact_localization_matches_oracle_at_step_length_0_4(noise: MotionNoise) -> None:
    p = small_problem()
    (l,) = p.candidates
    fast = compute_voa(p.cmap, p.plan, noise, "localization", [l], p.belief, "exact", rtol=1e-11)
    slow = oracle.oracle_localization_exact(
        p.cmap, p.plan, noise, l, p.belief, radial_nodes=10, angular_nodes=48
    )
    assert fast.voa[0] == pytest.approx(slow, rel=ORACLE_RTOL)


@pytest.mark.parametrize(
    "noise",
    [
        MotionNoise.isotropic(0.03),
        # Correlated kernels, which the oracle integrates cell by cell: ~3.5 s.
        pytest.param(MotionNoise.path_frame(0.05, 0.02), marks=pytest.mark.slow),
    ],
    ids=str,
)
def test_paper_localization_and_relocation_match_oracle_at_step_length_0_4(
    noise: MotionNoise,
) -> None:
    p = small_problem()
    steps = [2, 4]
    paper = compute_voa(p.cmap, p.plan, noise, "localization", steps, p.belief, "paper").voa
    reloc = compute_voa(p.cmap, p.plan, noise, "relocation", steps, p.belief).voa
    for i, l in enumerate(steps):
        want = oracle.oracle_localization_paper(p.cmap, p.plan, noise, l, p.belief)
        assert paper[i] == pytest.approx(want, rel=ORACLE_RTOL, abs=1e-12)
        want = oracle.oracle_relocation(p.cmap, p.plan, noise, l, p.belief)
        assert reloc[i] == pytest.approx(want, rel=ORACLE_RTOL, abs=1e-12)


def test_oracle_corrective_path_has_round_d_over_s_steps_of_length_s() -> None:
    # Noise-free G(x) (the bracket of §6) from x_l = p_l + (0, 0.62) m with s = 0.25 m:
    # d/s = 2.48, so m' = 2 corrective steps to y = p_l.y + 0.37 and + 0.12, and the plan
    # resumes 0.12 m above itself (unit steps would take one step of 1 m, off the map).
    plan = Plan.from_waypoints([[0.0, 0.1], [2.0, 0.1]], step_length=0.25)
    l = 3
    x = plan.points[l] + np.array([0.0, 0.62])
    still = MotionNoise.isotropic(0.0)
    # M ≡ 1 counts the steps driven after l: m' + (m − l).
    ones = CostMap(np.ones((8, 10)), resolution=0.25, outside_cost=1.0)
    assert oracle._after_localization(ones, plan, still, l, x) == pytest.approx(2 + plan.m - l)
    # M = row index (0.25 m rows), 5 off the map: rows 1 and 0, then row 0 to the end.
    rows = CostMap(np.repeat(np.arange(8.0)[:, None], 10, axis=1), 0.25, outside_cost=5.0)
    assert oracle._after_localization(rows, plan, still, l, x) == pytest.approx(1.0)


# --- the Monte Carlo at s ≠ 1 -----------------------------------------------------------------


@pytest.mark.slow  # Monte Carlo runs until the intervals are tight enough: 1.5–3 s per kind
@pytest.mark.parametrize("kind", ["relocation", "localization"])
def test_aecd_agrees_with_the_engine_at_step_length_0_75(kind: Kind) -> None:
    # Paper map 2 at 0.5 m, 0.75 m steps, ΔΣ = 0.1 m² per step: VOA inside every
    # Bonferroni-corrected 99% interval (family level, 15 paper candidates).
    cmap = CostMap(paper_random_map(2), resolution=0.5)
    plan = Plan.from_waypoints([[5.0, 5.5], [35.0, 33.0]], step_length=0.75)
    noise = MotionNoise.isotropic(0.1)
    voa = compute_voa(cmap, plan, noise, kind).voa
    result = run_aecd(cmap, plan, noise, kind, runs=40_000, seed=3)
    check = agreement(voa, result)
    assert check.all_inside, (result.steps, np.round(check.z, 2).tolist())
    assert check.width_share < 0.2  # the intervals are narrow enough to mean something
