"""Statistical acceptance (spec §8): VOA is the exact expectation of what the simulator does,
so on paper maps every candidate's VOA must lie inside its AECD interval — and a
mis-specified VOA must not.

Maps: the first five seeds whose relocation VOA range over the 15 paper candidates is at
least ``MIN_RANGE``.  On a map where assistance hardly matters (seed 3: range 0.03) the
"interval ≤ 5% of the VOA range" requirement would need ~1.5 M runs for nothing; the rule
is fixed in advance and does not look at AECD.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cache

import numpy as np
import pytest
from scipy.stats import t as student_t

from coordinator.voa.aecd import AecdResult, agreement, run_aecd
from coordinator.voa.engine import Kind, compute_voa
from robots.model.costmap import CostMap
from robots.model.mapgen import paper_path, paper_random_map
from robots.model.motion import MotionNoise, Plan

MIN_RANGE = 0.1
#: Required width of the Bonferroni-corrected interval, as a share of the VOA range.
WIDTH_SHARE = 0.05
PILOT_RUNS = 4000
NOISE = MotionNoise.isotropic(0.2)


@dataclass(frozen=True)
class Case:
    seed: int
    cmap: CostMap
    plan: Plan


@cache
def cases() -> list[Case]:
    chosen = []
    seed = 0
    while len(chosen) < 5:
        cmap = CostMap(paper_random_map(seed))
        plan = Plan.from_waypoints(list(paper_path(seed)))
        voa = compute_voa(cmap, plan, NOISE, "relocation").voa
        if voa.max() - voa.min() >= MIN_RANGE:
            chosen.append(Case(seed, cmap, plan))
        seed += 1
    return chosen


@cache
def voa(seed: int, kind: Kind, method: str = "exact", delta_sigma: float = 0.2) -> np.ndarray:
    case = next(c for c in cases() if c.seed == seed)
    noise = MotionNoise.isotropic(delta_sigma)
    return compute_voa(case.cmap, case.plan, noise, kind, method=method).voa  # type: ignore[arg-type]


@cache
def aecd(seed: int, kind: Kind) -> AecdResult:
    """AECD with enough runs that every corrected interval is ≤ 5% of the VOA range:
    a pilot gives the per-run spread, the interval shrinks as 1/√N."""
    case = next(c for c in cases() if c.seed == seed)
    values = voa(seed, kind)
    pilot = run_aecd(case.cmap, case.plan, NOISE, kind, runs=PILOT_RUNS, seed=10_000 + seed)
    q = student_t.ppf(1 - 0.01 / (2 * len(values)), PILOT_RUNS - 1)
    target = WIDTH_SHARE * (values.max() - values.min())
    runs = math.ceil(PILOT_RUNS * (2 * q * pilot.stderr.max() / target) ** 2 * 1.1)
    runs = max(runs, 2000)
    return run_aecd(case.cmap, case.plan, NOISE, kind, runs=runs, seed=seed)


SEEDS = [0, 1, 2, 4, 5]


def test_case_selection_is_the_documented_rule() -> None:
    assert [c.seed for c in cases()] == SEEDS


@pytest.mark.parametrize("kind", ["relocation", "localization"])
@pytest.mark.parametrize("seed", SEEDS)
def test_voa_inside_aecd_interval(seed: int, kind: Kind) -> None:
    values = voa(seed, kind)
    result = aecd(seed, kind)
    check = agreement(values, result)
    assert check.width_share <= WIDTH_SHARE * 1.05, f"interval too wide: {check.width_share:.3f}"
    assert check.all_inside, (
        f"seed {seed} {kind}: VOA outside AECD at steps "
        f"{[s for s, ok in zip(result.steps, check.inside, strict=True) if not ok]}, "
        f"z = {np.round(check.z, 2).tolist()}"
    )


@pytest.mark.parametrize("kind", ["relocation", "localization"])
def test_misspecified_voa_fails_the_same_check(kind: Kind) -> None:
    # Negative control: VOA computed with ΔΣ = 0.1 against a simulator with ΔΣ = 0.2.
    failures = [
        not agreement(voa(s, kind, delta_sigma=0.1), aecd(s, kind)).all_inside for s in SEEDS
    ]
    assert any(failures), "the acceptance check cannot tell ΔΣ = 0.1 from ΔΣ = 0.2"


def test_paper_localization_gap_is_measured(capsys: pytest.CaptureFixture[str]) -> None:
    """The paper's recipe is reported against the same AECD: its gap is measured, not hidden.
    It is an approximation, so it is not held to the exact method's standard; the exact
    method must be at least as close to AECD over all candidates."""
    paper_z, exact_z = [], []
    for seed in SEEDS:
        result = aecd(seed, "localization")
        paper_z.append(agreement(voa(seed, "localization", "paper"), result).z)
        exact_z.append(agreement(voa(seed, "localization"), result).z)
    pz, ez = np.concatenate(paper_z), np.concatenate(exact_z)
    inside = float(np.mean(np.abs(pz) <= student_t.ppf(1 - 0.01 / 30, 1000)))
    with capsys.disabled():
        print(
            f"\npaper localization vs AECD: median |z| {np.median(np.abs(pz)):.2f}, "
            f"max |z| {np.abs(pz).max():.2f}, share inside corrected interval {inside:.2f}; "
            f"exact: median |z| {np.median(np.abs(ez)):.2f}, max |z| {np.abs(ez).max():.2f}"
        )
    assert np.all(np.isfinite(pz))
    assert np.mean(pz**2) >= np.mean(ez**2)


# --- a fine map in metres ----------------------------------------------------------------
#
# The same acceptance in real units: the room of ``conftest.fine_floor_map`` (0.05 m cells,
# walls, a doorway, furniture, unknown space outside), a 5.4 m path through the doorway at
# 0.25 m steps (m = 22) and ΔΣ = 0.02 m² per step, so the corrective path of §6 has
# round(d / 0.25) steps of 0.25 m.  Every other interior step is a candidate.

FINE_NOISE = MotionNoise.isotropic(0.02)
FINE_WAYPOINTS = [[-0.2, -0.6], [1.2, 0.45], [3.6, 0.45], [4.2, 1.6]]


class FineCase:
    """VOA and AECD on the fine map, each computed once per kind."""

    def __init__(self, cmap: CostMap) -> None:
        self.cmap = cmap
        self.plan = Plan.from_waypoints(FINE_WAYPOINTS, step_length=0.25)
        self.steps = list(range(2, self.plan.m - 1, 2))
        self._voa: dict[tuple[str, float], np.ndarray] = {}
        self._aecd: dict[str, AecdResult] = {}

    def voa(self, kind: Kind, delta_sigma: float = 0.02) -> np.ndarray:
        key = (kind, delta_sigma)
        if key not in self._voa:
            noise = MotionNoise.isotropic(delta_sigma)
            self._voa[key] = compute_voa(self.cmap, self.plan, noise, kind, self.steps).voa
        return self._voa[key]

    def aecd(self, kind: Kind) -> AecdResult:
        """As ``aecd`` above: enough runs for corrected intervals ≤ 5% of the VOA range."""
        if kind not in self._aecd:
            values = self.voa(kind)
            args = (self.cmap, self.plan, FINE_NOISE, kind, self.steps)
            pilot = run_aecd(*args, runs=PILOT_RUNS, seed=20_000)
            q = student_t.ppf(1 - 0.01 / (2 * len(values)), PILOT_RUNS - 1)
            target = WIDTH_SHARE * (values.max() - values.min())
            runs = math.ceil(PILOT_RUNS * (2 * q * pilot.stderr.max() / target) ** 2 * 1.1)
            self._aecd[kind] = run_aecd(*args, runs=max(runs, 2000), seed=7)
        return self._aecd[kind]


@pytest.fixture(scope="module")
def fine_case(fine_floor_map: CostMap) -> FineCase:
    return FineCase(fine_floor_map)


@pytest.mark.parametrize("kind", ["relocation", "localization"])
def test_fine_map_in_metres_voa_inside_aecd_interval(fine_case: FineCase, kind: Kind) -> None:
    values = fine_case.voa(kind)
    result = fine_case.aecd(kind)
    check = agreement(values, result)
    assert values.max() - values.min() >= MIN_RANGE  # assistance matters on this path
    assert check.width_share <= WIDTH_SHARE * 1.05, f"interval too wide: {check.width_share:.3f}"
    assert check.all_inside, (
        f"fine map {kind}: VOA outside AECD at steps "
        f"{[s for s, ok in zip(result.steps, check.inside, strict=True) if not ok]}, "
        f"z = {np.round(check.z, 2).tolist()}"
    )


@pytest.mark.parametrize("kind", ["relocation", "localization"])
def test_fine_map_misspecified_voa_fails_the_same_check(fine_case: FineCase, kind: Kind) -> None:
    # Negative control: VOA with ΔΣ = 0.01 m² against the ΔΣ = 0.02 m² simulator.
    assert not agreement(fine_case.voa(kind, delta_sigma=0.01), fine_case.aecd(kind)).all_inside
