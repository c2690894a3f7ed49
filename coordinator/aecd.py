"""AECD — the Monte Carlo ground truth VOA must match (spec voa-model.md §8).

Each run draws one noise sequence and drives the agent twice with it, unassisted and
assisted (common random numbers), recording ``J − J_A``.  All candidates share the same
runs, which is allowed (each candidate's mean is still unbiased) and makes their
comparison sharper.  Vectorised over runs; seeded.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.stats import t as student_t

from coordinator.costmap import CostMap
from coordinator.engine import Belief, Kind
from robots.motion import MotionNoise, Plan, check_psd, check_step, resolve_candidates

FloatArray = NDArray[np.float64]

#: Confidence level of the reported interval.
CONFIDENCE = 0.99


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
    #: Per-run differences (runs, L), kept for pooled statistics.
    samples: FloatArray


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
) -> AecdResult:
    belief = belief or Belief()
    check_step(plan, belief.step, "current step", lo=0, hi=plan.m)
    if isinstance(runs, bool) or int(runs) != runs or runs < 2:
        raise ValueError(f"runs must be an integer ≥ 2, got {runs!r}")
    runs = int(runs)
    steps = resolve_candidates(plan, candidates, belief.step)
    rng = np.random.default_rng(seed)
    m, c = plan.m, belief.step
    z = rng.standard_normal((runs, m, 2))
    z0 = rng.standard_normal((runs, 2))
    x = simulate_unassisted(plan, noise, z, belief, z0)
    cost = cmap.lookup(x)  # (runs, m+1)
    unassisted_total = cost[:, c + 1 :].sum(axis=1)
    eps = x[:, 1:] - x[:, :-1] - plan.displacements()[None]  # ε_k, k = 1…m
    diffs = np.empty((runs, len(steps)))
    if kind == "relocation":
        for i, l in enumerate(steps):
            # Placed on p_l before step l is counted, then the same noise onwards (§5).
            drift = np.concatenate([np.zeros((runs, 1, 2)), np.cumsum(eps[:, l:], axis=1)], 1)
            assisted = cmap.lookup(plan.points[None, l:] + drift)
            diffs[:, i] = cost[:, l:].sum(axis=1) - assisted.sum(axis=1)
    elif kind == "localization":
        longest = int(np.ceil(np.linalg.norm(x - plan.points[None], axis=2).max())) + 1
        zc = rng.standard_normal((runs, longest, 2))
        for i, l in enumerate(steps):
            diffs[:, i] = cost[:, l + 1 :].sum(axis=1) - _localized_cost(
                cmap, plan, noise, x[:, l], eps[:, l:], zc, l
            )
    else:
        raise ValueError(f"unknown assistance kind {kind!r} (use relocation or localization)")
    mean = diffs.mean(axis=0)
    stderr = diffs.std(axis=0, ddof=1) / np.sqrt(runs)
    half = student_t.ppf(0.5 + CONFIDENCE / 2, runs - 1) * stderr
    ci = np.stack([mean - half, mean + half], axis=1)
    return AecdResult(
        kind, steps, plan.tau(steps), mean, stderr, ci, runs, float(unassisted_total.mean()), diffs
    )


def _localized_cost(
    cmap: CostMap,
    plan: Plan,
    noise: MotionNoise,
    x_l: FloatArray,
    eps_after: FloatArray,
    zc: FloatArray,
    l: int,
) -> FloatArray:
    """Cost after localization at l (§6): the corrective path towards p_l from the true
    ``x_l``, then the rest of the plan from where the agent really is.  ``eps_after`` holds
    ε_{l+1…m} (the same noise as the unassisted run); ``zc`` the corrective draws."""
    runs = len(x_l)
    to_plan = plan.points[l][None] - x_l
    d = np.linalg.norm(to_plan, axis=1)
    m_corr = np.rint(d).astype(np.int64)
    u = np.divide(to_plan, d[:, None], out=np.zeros_like(to_plan), where=d[:, None] > 0)
    u_safe = np.where(d[:, None] > 0, u, [1.0, 0.0])
    k_max = int(m_corr.max(initial=0))
    total = np.zeros(runs)
    end = x_l.copy()
    if k_max > 0:
        corr_eps = np.einsum("nij,nkj->nki", noise.factor(u_safe), zc[:, :k_max])
        j = np.arange(1, k_max + 1)
        y = x_l[:, None] + j[None, :, None] * u[:, None] + np.cumsum(corr_eps, axis=1)
        active = j[None, :] <= m_corr[:, None]
        total += np.where(active, cmap.lookup(y), 0.0).sum(axis=1)
        last = np.clip(m_corr - 1, 0, None)
        end = np.where((m_corr > 0)[:, None], y[np.arange(runs), last], x_l)
    resumed = end[:, None] + (plan.points[None, l + 1 :] - plan.points[l]) + np.cumsum(
        eps_after, axis=1
    )
    return total + cmap.lookup(resumed).sum(axis=1)
