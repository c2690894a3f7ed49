"""Model-mismatch study: VOA from the isotropic random-walk model against AECD measured on a
differential-drive robot (the paper's lab experiment, §"Lab Experiments", in simulation).

The paper drove a Turtlebot3 along a 6-waypoint, 6 m path (47 unassisted runs, 27 relocated
runs per interior waypoint), paired the recordings with 1000 random cost maps, and found VOA
within one standard deviation of AECD for 3999 of the 4000 (map, waypoint) pairs.  Here the
robot is :mod:`robots.model.diffdrive` (turn errors, heading random walk, speed error), whose
error growth is neither isotropic nor linear in the step index, while VOA uses the model of
spec voa-model.md §3 with one ΔΣ fitted to the robot's unassisted runs.

Design, and why:

* Paired runs (common random numbers, spec §8): each run's draws drive the unassisted robot
  and the robot relocated at each interior waypoint, so ``J − J_A`` has a small variance.
* The runs do not depend on the map, so one set of runs serves every map (as the lab's
  recordings did): each run's cost is a count of visits per cell dotted with the map, and all
  maps are evaluated with one matrix product.  AECD errors are therefore correlated across
  maps; each map's own statistics are still exact Monte Carlo estimates.
* Maps: :func:`robots.model.mapgen.paper_random_map` on a 0.1 m grid (see :class:`FloorMaps`).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.stats import t as student_t

from coordinator.voa.engine import compute_voa
from robots.model.costmap import CostMap
from robots.model.diffdrive import LAB_COURSE, Course, DiffDriveNoise, draw, simulate
from robots.model.mapgen import paper_random_map
from robots.model.motion import MotionNoise, Plan

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: Confidence level of the stricter criterion (the AECD mean's interval).
CONFIDENCE = 0.99
#: Absolute slack (cost units; maps peak at 1) in both criteria.  Where no run reaches a
#: hazard, AECD and its s.d. are exactly 0 while the Gaussian model, whose tails reach
#: everywhere, gives a VOA of 1e-15…1e-7: agreement for any practical purpose, not a miss.
ABS_TOLERANCE = 1e-6
#: The paper's lab result: pairs within one s.d., out of all pairs.
PAPER_WITHIN_SD = (3999, 4000)
#: Error second moments below this (m²) are floating-point rounding, not growth.
NO_GROWTH = 1e-20


@dataclass(frozen=True)
class FloorMaps:
    """Random cost maps of the lab floor: ``shape`` (ny, nx) cells of ``resolution`` m.

    The grid covers [−0.05, 4.95] × [−0.05, 3.45] m: the lab path with ≈ 1 m margin, the
    origin shifted by half a cell so the planned samples (multiples of 0.1 m) sit at cell
    centres, never on an edge where rounding could pick either cell.  ``impulses`` hazards
    blurred by ``sigma`` cells (0.2 m: each hazard ≈ 0.5 m across at half height), about four
    times the paper's hazard density per σ² so that most maps put a hazard near the path.
    """

    shape: tuple[int, int] = (35, 50)
    resolution: float = 0.1
    origin: tuple[float, float] = (-0.05, -0.05)
    impulses: int = 15
    sigma: float = 2.0

    def draw(self, rng: np.random.Generator, count: int) -> FloatArray:
        """``count`` maps, (count, ny, nx), each with maximum 1."""
        return np.stack(
            [paper_random_map(rng, self.shape, self.impulses, self.sigma) for _ in range(count)]
        )

    def cells(self, positions: FloatArray) -> IntArray:
        """Flat cell index ``iy·nx + ix`` of positions (..., 2), or ``ny·nx`` off the grid —
        the same containing-cell rule as :meth:`CostMap.lookup` (spec §1)."""
        ny, nx = self.shape
        ix = np.floor((positions[..., 0] - self.origin[0]) / self.resolution).astype(np.int64)
        iy = np.floor((positions[..., 1] - self.origin[1]) / self.resolution).astype(np.int64)
        inside = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
        return np.where(inside, iy * nx + ix, ny * nx)


@dataclass(frozen=True)
class GrowthFit:
    """The isotropic per-step ΔΣ fitted to the robot's unassisted error growth.

    ``per_axis_var[k]`` (m²) is the mean over runs and both axes of ``(x_k − p_k)²`` (the
    model puts the mean on the plan, so the spread is measured about the plan).  ``ΔΣ``
    minimises ``Σ_k (per_axis_var[k] − ΔΣ·k)²`` (through the origin, k = 1…m).  Without any
    growth (zero noise) ``exponent`` is 0 and the isotropy ratios 1.
    """

    delta_sigma: float  # m² per step
    per_axis_var: FloatArray  # (m+1,)
    residual_rms: float  # m², of the linear fit
    relative_residual: float  # residual_rms / rms(per_axis_var)
    exponent: float  # p of the least-squares power law per_axis_var ∝ k^p (model: 1)
    isotropy_end: float  # λmin / λmax of the error second moment at step m (model: 1)
    isotropy_min: float  # the same ratio, smallest over k = 1…m

    def to_dict(self) -> dict[str, float]:
        d = asdict(self)
        d.pop("per_axis_var")
        return {k: float(v) for k, v in d.items()}


def fit_growth(errors: FloatArray) -> GrowthFit:
    """Fit ΔΣ to position errors (runs, m+1, 2) in m against the plan."""
    m = errors.shape[1] - 1
    k = np.arange(1, m + 1, dtype=np.float64)
    moment = np.einsum("nki,nkj->kij", errors, errors) / len(errors)  # (m+1, 2, 2)
    v = 0.5 * np.trace(moment, axis1=1, axis2=2)
    delta = float(k @ v[1:] / (k @ k))
    residual = float(np.sqrt(np.mean((v[1:] - delta * k) ** 2)))
    scale = float(np.sqrt(np.mean(v[1:] ** 2)))
    eig = np.linalg.eigvalsh(moment[1:])
    # Below NO_GROWTH there is no error to speak of (rounding only): call it isotropic.
    spread = eig[:, 1] > NO_GROWTH
    ratio = np.where(spread, eig[:, 0] / np.where(spread, eig[:, 1], 1.0), 1.0)
    grows = bool(v[1:].min() > NO_GROWTH)
    exponent = float(np.polyfit(np.log(k), np.log(v[1:]), 1)[0]) if grows else 0.0
    return GrowthFit(
        delta,
        v,
        residual,
        residual / scale if scale > 0 else 0.0,
        exponent,
        float(ratio[-1]),
        float(ratio.min()),
    )


@dataclass(frozen=True)
class MismatchResult:
    """VOA (model) against AECD (robot) for every (map, interior waypoint) pair.

    Arrays are (maps, W) with W = 4 interior waypoints at steps ``steps``; costs in map units
    (maps peak at 1) summed over the m = 60 steps of a run (spec §4).
    """

    maps: int
    runs: int
    seed: int
    steps: list[int]
    fit: GrowthFit
    voa: FloatArray
    aecd: FloatArray
    sd: FloatArray  # per-run s.d. of J − J_A
    ci_half: FloatArray  # half-width of the 99% interval of AECD
    wall_time_s: float
    noise: DiffDriveNoise
    floor: FloorMaps
    waypoints: FloatArray = field(repr=False)

    @property
    def pairs(self) -> int:
        return int(self.voa.size)

    @property
    def gap(self) -> FloatArray:
        return np.abs(self.voa - self.aecd)

    @property
    def within_sd(self) -> NDArray[np.bool_]:
        """The paper's lab criterion: ``|VOA − AECD| ≤`` one per-run s.d."""
        return self.gap <= self.sd + ABS_TOLERANCE

    @property
    def within_ci(self) -> NDArray[np.bool_]:
        """Stricter: VOA inside the 99% confidence interval of the AECD mean."""
        return self.gap <= self.ci_half + ABS_TOLERANCE

    @property
    def within_sd_share(self) -> float:
        return float(self.within_sd.mean())

    @property
    def within_ci_share(self) -> float:
        return float(self.within_ci.mean())

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready summary for report.json (no per-pair arrays)."""
        degenerate = self.sd <= ABS_TOLERANCE
        return {
            "maps": self.maps,
            "runs": self.runs,
            "seed": self.seed,
            "pairs": self.pairs,
            "waypoint_steps": list(self.steps),
            "waypoints_m": self.waypoints.tolist(),
            "delta_sigma_m2_per_step": self.fit.delta_sigma,
            "fit": self.fit.to_dict(),
            "within_sd": int(self.within_sd.sum()),
            "within_sd_share": self.within_sd_share,
            "within_ci99": int(self.within_ci.sum()),
            "within_ci99_share": self.within_ci_share,
            "within_sd_share_per_waypoint": self.within_sd.mean(axis=0).tolist(),
            "within_ci99_share_per_waypoint": self.within_ci.mean(axis=0).tolist(),
            "degenerate_pairs": int(degenerate.sum()),
            "median_gap_over_sd": float(np.median(self.gap[~degenerate] / self.sd[~degenerate]))
            if (~degenerate).any()
            else 0.0,
            "pearson_r": float(np.corrcoef(self.voa.ravel(), self.aecd.ravel())[0, 1])
            if self.voa.std() > 0 and self.aecd.std() > 0
            else 0.0,
            # Per map, does VOA pick the waypoint with the largest AECD (cordiality, top-1)?
            "best_waypoint_agreement": float(
                np.mean(self.voa.argmax(axis=1) == self.aecd.argmax(axis=1))
            ),
            "mean_abs_voa": float(np.abs(self.voa).mean()),
            "mean_abs_gap": float(self.gap.mean()),
            "paper_within_sd": list(PAPER_WITHIN_SD),
            "noise": asdict(self.noise),
            "floor_maps": asdict(self.floor),
            "wall_time_s": self.wall_time_s,
        }


def markdown(result: MismatchResult) -> str:
    """A short paragraph for report.md."""
    f = result.fit
    n, pairs = int(result.within_sd.sum()), result.pairs
    c = int(result.within_ci.sum())
    return (
        "**Model mismatch (lab experiment, simulated).** A differential-drive robot (turn "
        f"errors, heading random walk, speed error) drove the paper's 6 m, 6-waypoint path "
        f"{result.runs} times, each run paired with relocation at each of the 4 interior "
        f"waypoints (steps {', '.join(map(str, result.steps))}). The isotropic model fitted to "
        f"its unassisted runs has ΔΣ = {f.delta_sigma:.3g} m² per 0.1 m step (fit residual "
        f"{100 * f.relative_residual:.0f}% rms; the real growth goes as k^{f.exponent:.2f} and "
        f"is anisotropic, the minor axis down to {100 * f.isotropy_min:.0f}% of the major). "
        f"Over {result.maps} random floor maps, "
        f"VOA fell within one per-run standard deviation of AECD for {n} of {pairs} "
        f"(map, waypoint) pairs ({100 * n / pairs:.2f}%; paper: "
        f"{PAPER_WITHIN_SD[0]} of {PAPER_WITHIN_SD[1]}), and inside the 99% confidence "
        f"interval of AECD for {c} ({100 * c / pairs:.1f}%). "
        f"Wall time {result.wall_time_s:.1f} s."
    )


def run_mismatch_study(
    maps: int = 1000,
    runs: int = 500,
    seed: int = 0,
    noise: DiffDriveNoise | None = None,
    course: Course = LAB_COURSE,
    floor: FloorMaps | None = None,
) -> MismatchResult:
    """The study: ``runs`` paired robot runs shared by ``maps`` random floor maps.

    Deterministic in (maps, runs, seed, noise, course, floor) apart from ``wall_time_s``;
    the maps depend on (seed, maps) only, the runs on (seed, runs) only.
    """
    if isinstance(maps, bool) or int(maps) != maps or maps < 1:
        raise ValueError(f"maps must be a positive integer, got {maps!r}")
    if isinstance(runs, bool) or int(runs) != runs or runs < 2:
        raise ValueError(f"runs must be an integer ≥ 2, got {runs!r}")
    maps, runs = int(maps), int(runs)
    noise = noise or DiffDriveNoise()
    floor = floor or FloorMaps()
    started = time.perf_counter()
    run_rng, map_rng = (np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(2))

    draws = draw(run_rng, runs, course)
    unassisted = simulate(course, noise, draws)
    fit = fit_growth(unassisted - course.planned_points()[None])
    interior = range(1, len(course.waypoints) - 1)
    steps = [int(course.waypoint_steps[i]) for i in interior]

    grids = floor.draw(map_rng, maps)
    # The extra last column is the off-grid cost: CostMap's default outside_cost, 0.
    values = np.concatenate([grids.reshape(maps, -1), np.zeros((maps, 1))], axis=1)
    diffs = np.stack(  # (W, runs, maps): J − J_A per run and map
        [
            visit_difference(floor, unassisted, simulate(course, noise, draws, i), l) @ values.T
            for i, l in zip(interior, steps, strict=True)
        ]
    )
    aecd = diffs.mean(axis=1).T
    sd = diffs.std(axis=1, ddof=1).T
    ci_half = student_t.ppf(0.5 + CONFIDENCE / 2, runs - 1) * sd / np.sqrt(runs)

    plan = Plan.from_waypoints(course.waypoints, step_length=course.step_length)
    model = MotionNoise.isotropic(fit.delta_sigma)
    voa = np.stack(
        [
            compute_voa(
                CostMap(g, resolution=floor.resolution, origin=floor.origin),
                plan,
                model,
                "relocation",
                steps,
            ).voa
            for g in grids
        ]
    )
    return MismatchResult(
        maps,
        runs,
        seed,
        steps,
        fit,
        voa,
        aecd,
        sd,
        ci_half,
        time.perf_counter() - started,
        noise,
        floor,
        course.waypoints,
    )


def visit_difference(
    floor: FloorMaps, unassisted: FloatArray, assisted: FloatArray, l: int
) -> FloatArray:
    """Visits per cell of the unassisted minus the assisted run over steps l…m, (runs, C)
    with C = ny·nx + 1 (last column: off the grid), so ``J − J_A = counts @ map_values``."""
    runs = len(unassisted)
    ny, nx = floor.shape
    width = ny * nx + 1
    row = np.arange(runs)[:, None] * width
    plus = (row + floor.cells(unassisted[:, l:])).ravel()
    minus = (row + floor.cells(assisted[:, l:])).ravel()
    counts = np.bincount(plus, minlength=runs * width) - np.bincount(minus, minlength=runs * width)
    return counts.reshape(runs, width).astype(np.float64)
