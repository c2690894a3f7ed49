"""AECD — the Monte Carlo ground truth VOA must match (spec voa-model.md §8).

Each run draws one noise sequence and drives the agent twice with it, unassisted and
assisted (common random numbers), recording ``J − J_A``.  All candidates share the same
runs, which is allowed (each candidate's mean is still unbiased) and makes their
comparison sharper.  Vectorised over runs; seeded.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.stats import t as student_t

from coordinator.voa.engine import Belief, Kind
from robots.model.costmap import CostMap
from robots.model.motion import MotionNoise, Plan, check_psd, check_step, resolve_candidates

FloatArray = NDArray[np.float64]

#: Confidence level of the reported interval.
CONFIDENCE = 0.99
#: Runs simulated at once (bounds memory; part of what makes a seed reproducible).
CHUNK_RUNS = 20_000


@dataclass(frozen=True)
class AecdResult:
    kind: Kind
    steps: list[int]
    tau: FloatArray
    aecd: FloatArray
    stderr: FloatArray
    ci99: FloatArray  # (L, 2)
    runs: int
    #: Mean unassisted cost of the rest of the plan over the runs.
    expected_cost: float


def simulate_unassisted(
    plan: Plan, noise: MotionNoise, z: FloatArray, belief: Belief, z0: FloatArray
) -> FloatArray:
    """True positions ``x_k`` (runs, m+1, 2) for standard-normal draws ``z`` (runs, m, 2)
    and ``z0`` (runs, 2) for the starting offset ``N(0, Σ_c)`` at step c (§3)."""
    c = belief.step
    eps = np.einsum("kij,nkj->nki", noise.factor(plan.step_directions()), z)
    eps[:, :c] = 0.0
    w, v = np.linalg.eigh(check_psd(belief.cov, "start covariance Σ_c"))
    start = z0 @ (v * np.sqrt(np.clip(w, 0.0, None))).T
    drift = np.concatenate([np.zeros((len(z), 1, 2)), np.cumsum(eps, axis=1)], axis=1)
    return plan.points[None] + start[:, None, :] + drift


def run_aecd(
    cmap: CostMap,
    plan: Plan,
    noise: MotionNoise,
    kind: Kind,
    candidates: str | Sequence[int] = "paper",
    runs: int = 1000,
    seed: int = 0,
    belief: Belief | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> AecdResult:
    """AECD per candidate over ``runs`` paired runs, drawn in fixed-size chunks so that any
    number of runs fits in memory and the result depends only on (seed, runs)."""
    belief = belief or Belief()
    check_step(plan, belief.step, "current step", lo=0, hi=plan.m)
    if kind not in ("relocation", "localization"):
        raise ValueError(f"unknown assistance kind {kind!r} (use relocation or localization)")
    if isinstance(runs, bool) or int(runs) != runs or runs < 2:
        raise ValueError(f"runs must be an integer ≥ 2, got {runs!r}")
    runs = int(runs)
    steps = resolve_candidates(plan, candidates, belief.step)
    rng = np.random.default_rng(seed)
    total = np.zeros(len(steps))
    total_sq = np.zeros(len(steps))
    unassisted = 0.0
    done = 0
    while done < runs:
        n = min(CHUNK_RUNS, runs - done)
        diffs, cost = _chunk(cmap, plan, noise, kind, steps, belief, rng, n)
        total += diffs.sum(axis=0)
        total_sq += np.square(diffs).sum(axis=0)
        unassisted += float(cost.sum())
        done += n
        if progress is not None:
            progress(done, runs)
    mean = total / runs
    var = np.clip(total_sq - runs * mean**2, 0.0, None) / (runs - 1)
    stderr = np.sqrt(var / runs)
    half = student_t.ppf(0.5 + CONFIDENCE / 2, runs - 1) * stderr
    ci = np.stack([mean - half, mean + half], axis=1)
    return AecdResult(kind, steps, plan.tau(steps), mean, stderr, ci, runs, unassisted / runs)


def _chunk(
    cmap: CostMap,
    plan: Plan,
    noise: MotionNoise,
    kind: Kind,
    steps: Sequence[int],
    belief: Belief,
    rng: np.random.Generator,
    runs: int,
) -> tuple[FloatArray, FloatArray]:
    """``J − J_A`` (runs, L) for one chunk of paired runs, and each run's unassisted cost."""
    m, c = plan.m, belief.step
    z = rng.standard_normal((runs, m, 2))
    z0 = rng.standard_normal((runs, 2))
    x = simulate_unassisted(plan, noise, z, belief, z0)
    cost = cmap.lookup(x)  # (runs, m+1)
    diffs = np.empty((runs, len(steps)))
    if kind == "relocation":
        for i, l in enumerate(steps):
            # Placed on p_l before step l is counted, then the same noise onwards (§5): the
            # assisted run is the unassisted one shifted by its error at l.
            assisted = cmap.lookup(x[:, l:] - (x[:, l] - plan.points[l])[:, None])
            diffs[:, i] = cost[:, l:].sum(axis=1) - assisted.sum(axis=1)
    else:
        # Enough corrective draws for the longest corrective path of any run (m' ≤ ⌈d/s⌉).
        offset = np.linalg.norm(x - plan.points[None], axis=2).max()
        longest = int(np.ceil(offset / plan.step_length)) + 1
        zc = rng.standard_normal((runs, longest, 2))
        for i, l in enumerate(steps):
            diffs[:, i] = cost[:, l + 1 :].sum(axis=1) - _localized_cost(
                cmap, noise, plan.points[l], plan.step_length, x[:, l:], zc
            )
    return diffs, cost[:, c + 1 :].sum(axis=1)


@dataclass(frozen=True)
class Agreement:
    """VOA against AECD with Bonferroni-corrected intervals across the candidates."""

    inside: NDArray[np.bool_]
    z: FloatArray  # (VOA − AECD) / stderr
    half_width: FloatArray  # corrected interval half-width per candidate
    voa_range: float

    @property
    def all_inside(self) -> bool:
        return bool(self.inside.all())

    @property
    def width_share(self) -> float:
        """Largest corrected interval width as a share of the VOA range."""
        return float(2 * self.half_width.max() / self.voa_range) if self.voa_range > 0 else np.inf


def agreement(voa: FloatArray, result: AecdResult, family_alpha: float = 0.01) -> Agreement:
    """Is every candidate's VOA inside its AECD interval at family-wise level
    ``family_alpha`` (Bonferroni: each interval at ``1 − family_alpha / L``)?"""
    voa = np.asarray(voa, dtype=np.float64)
    quantile = student_t.ppf(1 - family_alpha / (2 * len(voa)), result.runs - 1)
    half = quantile * result.stderr
    z = (voa - result.aecd) / np.where(result.stderr > 0, result.stderr, np.inf)
    inside = np.abs(voa - result.aecd) <= half
    return Agreement(inside, z, half, float(voa.max() - voa.min()))


def _localized_cost(
    cmap: CostMap,
    noise: MotionNoise,
    p_l: FloatArray,
    step_length: float,
    x_after: FloatArray,
    zc: FloatArray,
) -> FloatArray:
    """Cost after localization at l (§6): the corrective path towards ``p_l`` from the true
    ``x_l`` — ``m' = round(d / s)`` steps of the plan's ``step_length`` s along u —, then
    the rest of the plan from where the agent really is, with the same noise as the
    unassisted run.  ``x_after`` holds the unassisted ``x_l … x_m`` (runs, m−l+1, 2);
    ``zc`` the standard-normal corrective draws (runs, ≥ max m', 2)."""
    runs = len(x_after)
    x_l = x_after[:, 0]
    to_plan = p_l[None] - x_l
    d = np.linalg.norm(to_plan, axis=1)
    m_corr = np.rint(d / step_length).astype(np.int64)
    u = np.divide(to_plan, d[:, None], out=np.zeros_like(to_plan), where=d[:, None] > 0)
    k_max = int(m_corr.max(initial=0))
    total = np.zeros(runs)
    end = x_l
    if k_max > 0:
        u_safe = np.where(d[:, None] > 0, u, [1.0, 0.0])
        corr_eps = np.einsum("nij,nkj->nki", noise.factor(u_safe), zc[:, :k_max])
        j = np.arange(1, k_max + 1)
        y = (
            x_l[:, None]
            + (step_length * j)[None, :, None] * u[:, None]
            + np.cumsum(corr_eps, axis=1)
        )
        active = j[None, :] <= m_corr[:, None]
        total += np.where(active, cmap.lookup(y), 0.0).sum(axis=1)
        last = np.clip(m_corr - 1, 0, None)
        end = np.where((m_corr > 0)[:, None], y[np.arange(runs), last], x_l)
    # Resuming from `end` with the unassisted run's own noise: its path shifted by end − x_l.
    resumed = x_after[:, 1:] + (end - x_l)[:, None]
    return total + cmap.lookup(resumed).sum(axis=1)
