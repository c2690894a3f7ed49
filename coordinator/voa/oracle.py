"""The direct-summation oracle: the same quantities as the engine, written for clarity —
one Gaussian and one cell at a time, no vectorisation, no windows, no shortcuts.

It is the reference the fast engine is tested against (to 1e-9 relative) and the
baseline the benchmark reports its speed-ups over.  Equation numbers refer to
``spec/voa-model.md``.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.stats import multivariate_normal

from coordinator.voa.engine import OUTER_SIGMAS, Belief
from robots.model.costmap import CostMap
from robots.model.motion import MotionNoise, Plan


def _phi(z: float) -> float:
    return 0.5 * math.erfc(-z / math.sqrt(2.0))


def _axis_mass(lo: float, hi: float, mu: float, var: float) -> float:
    if var == 0.0:
        return 1.0 if lo <= mu < hi else 0.0
    s = math.sqrt(var)
    return _phi((hi - mu) / s) - _phi((lo - mu) / s)


def _rect_mass(
    x0: float, x1: float, y0: float, y1: float, mu: np.ndarray, cov: np.ndarray
) -> float:
    if cov[0, 1] == 0.0:
        return _axis_mass(x0, x1, mu[0], cov[0, 0]) * _axis_mass(y0, y1, mu[1], cov[1, 1])
    # Genz's bivariate normal algorithm (double precision in two dimensions).
    return float(
        multivariate_normal.cdf(
            [x1, y1], mean=mu, cov=cov, lower_limit=[x0, y0], abseps=1e-15, releps=1e-15
        )
    )


def oracle_expected_cost(cmap: CostMap, mean: np.ndarray, cov: np.ndarray) -> float:
    """§7 summed cell by cell, plus the off-grid mass times the outside cost."""
    mu = np.asarray(mean, dtype=float)
    cov = np.asarray(cov, dtype=float)
    if not cov.any():
        return float(cmap.lookup(mu))
    r = cmap.resolution
    ox, oy = cmap.origin
    ny, nx = cmap.shape
    total = 0.0
    inside = 0.0
    for iy in range(ny):
        for ix in range(nx):
            p = _rect_mass(ox + ix * r, ox + (ix + 1) * r, oy + iy * r, oy + (iy + 1) * r, mu, cov)
            total += cmap.values[iy, ix] * p
            inside += p
    return total + (1.0 - inside) * cmap.outside_cost


# --- VOA, one Gaussian at a time ---------------------------------------------------------


def _step_cov(noise: MotionNoise, direction: np.ndarray) -> np.ndarray:
    """Q for one step driving along ``direction`` (§3)."""
    return np.asarray(noise.cov(direction[None])[0])


def _sigmas(plan: Plan, noise: MotionNoise, belief: Belief) -> list[np.ndarray]:
    """Σ_k for k = 0…m, accumulated one step at a time (§3)."""
    sig = [np.zeros((2, 2)) for _ in range(plan.m + 1)]
    sig[belief.step] = np.asarray(belief.cov, dtype=float)
    for k in range(belief.step + 1, plan.m + 1):
        d = plan.points[k] - plan.points[k - 1]
        sig[k] = sig[k - 1] + _step_cov(noise, d / np.linalg.norm(d))
    return sig


def _since(plan: Plan, noise: MotionNoise, l: int, k: int) -> np.ndarray:
    """Σ_{l→k} = Σ_{j=l+1..k} Q_j."""
    total = np.zeros((2, 2))
    for j in range(l + 1, k + 1):
        d = plan.points[j] - plan.points[j - 1]
        total = total + _step_cov(noise, d / np.linalg.norm(d))
    return total


def oracle_relocation(
    cmap: CostMap, plan: Plan, noise: MotionNoise, l: int, belief: Belief | None = None
) -> float:
    """§5 term by term."""
    belief = belief or Belief()
    sig = _sigmas(plan, noise, belief)
    total = 0.0
    for k in range(l, plan.m + 1):
        total += oracle_expected_cost(cmap, plan.points[k], sig[k])
        total -= oracle_expected_cost(cmap, plan.points[k], _since(plan, noise, l, k))
    return total


def _remaining(cmap: CostMap, plan: Plan, sig: list[np.ndarray], l: int) -> float:
    return sum(oracle_expected_cost(cmap, plan.points[k], sig[k]) for k in range(l + 1, plan.m + 1))


def _after_localization(
    cmap: CostMap, plan: Plan, noise: MotionNoise, l: int, x: np.ndarray
) -> float:
    """``G(x)``: expected cost of the corrective path from a known ``x`` — ``m' = round(d/s)``
    steps of the plan's step length ``s`` along u — and of the resumed plan (§6, the bracket
    inside the outer expectation)."""
    p_l = plan.points[l]
    s = plan.step_length
    d = float(np.linalg.norm(p_l - x))
    m_corr = round(d / s)
    u = (p_l - x) / d if d > 0 else np.array([1.0, 0.0])
    q_u = _step_cov(noise, u)
    total = 0.0
    for j in range(1, m_corr + 1):
        total += oracle_expected_cost(cmap, x + j * s * u, j * q_u)
    end = x + m_corr * s * u
    for j in range(1, plan.m - l + 1):
        mean = end + (plan.points[l + j] - p_l)
        total += oracle_expected_cost(cmap, mean, m_corr * q_u + _since(plan, noise, l, l + j))
    return total


def oracle_localization_exact(
    cmap: CostMap,
    plan: Plan,
    noise: MotionNoise,
    l: int,
    belief: Belief | None = None,
    radial_nodes: int = 10,
    angular_nodes: int = 128,
) -> float:
    """§6 with a fixed, fine polar product rule around p_l: Gauss–Legendre in r on each
    annulus of constant ``m'`` (``r ∈ [(n − ½)·s, (n + ½)·s)`` for the step length s) and
    ``angular_nodes`` equal steps in θ, evaluated node by node.  Σ_l must have full rank."""
    belief = belief or Belief()
    sig = _sigmas(plan, noise, belief)
    cov_l = sig[l]
    inv = np.linalg.inv(cov_l)
    norm = 1.0 / (2 * math.pi * math.sqrt(np.linalg.det(cov_l)))
    s = plan.step_length
    r_max = OUTER_SIGMAS * math.sqrt(np.linalg.eigvalsh(cov_l)[1])
    gl_x, gl_w = np.polynomial.legendre.leggauss(radial_nodes)
    expected = 0.0
    n = 0
    while (n - 0.5) * s < r_max:
        lo = 0.0 if n == 0 else (n - 0.5) * s
        hi = min((n + 0.5) * s, r_max + 0.5 * s)
        for xi, wi in zip(gl_x, gl_w, strict=True):
            r = lo + (hi - lo) * (xi + 1) / 2
            for b in range(angular_nodes):
                theta = (b + 0.5) * 2 * math.pi / angular_nodes
                e = np.array([math.cos(theta), math.sin(theta)])
                density = norm * math.exp(-0.5 * r * r * float(e @ inv @ e))
                weight = (hi - lo) / 2 * wi * (2 * math.pi / angular_nodes) * r * density
                x = plan.points[l] + r * e
                expected += weight * _after_localization(cmap, plan, noise, l, x)
        n += 1
    return _remaining(cmap, plan, sig, l) - expected


def oracle_localization_paper(
    cmap: CostMap, plan: Plan, noise: MotionNoise, l: int, belief: Belief | None = None
) -> float:
    """§6 ``paper``: sum over the lattice cells within ``OUTER_SIGMAS`` standard deviations
    per axis of p_l, each cell's centre standing for the agent; then one Gaussian per
    resumed step with the mean corrective covariance, ``m'(cell) = round(d(cell) / s)``."""
    belief = belief or Belief()
    sig = _sigmas(plan, noise, belief)
    p_l = plan.points[l]
    cov_l = sig[l]
    r = cmap.resolution
    ox, oy = cmap.origin
    sd = np.sqrt(np.diag(cov_l))
    ix_lo = math.floor((p_l[0] - OUTER_SIGMAS * sd[0] - ox) / r)
    ix_hi = math.floor((p_l[0] + OUTER_SIGMAS * sd[0] - ox) / r)
    iy_lo = math.floor((p_l[1] - OUTER_SIGMAS * sd[1] - oy) / r)
    iy_hi = math.floor((p_l[1] + OUTER_SIGMAS * sd[1] - oy) / r)
    corrective = 0.0
    mean_cov = np.zeros((2, 2))
    for iy in range(iy_lo, iy_hi + 1):
        for ix in range(ix_lo, ix_hi + 1):
            x0, y0 = ox + ix * r, oy + iy * r
            prob = _rect_mass(x0, x0 + r, y0, y0 + r, p_l, cov_l)
            centre = np.array([x0 + r / 2, y0 + r / 2])
            d = float(np.linalg.norm(p_l - centre))
            m_corr = round(d / plan.step_length)
            u = (p_l - centre) / d if d > 0 else np.array([1.0, 0.0])
            q_u = _step_cov(noise, u)
            mean_cov = mean_cov + prob * m_corr * q_u
            for j in range(1, m_corr + 1):
                mean = centre + j * plan.step_length * u
                corrective += prob * oracle_expected_cost(cmap, mean, j * q_u)
    resumed = 0.0
    for j in range(1, plan.m - l + 1):
        cov = mean_cov + _since(plan, noise, l, l + j)
        resumed += oracle_expected_cost(cmap, plan.points[l + j], cov)
    return _remaining(cmap, plan, sig, l) - corrective - resumed


def oracle_paired_run(
    cmap: CostMap, plan: Plan, noise: MotionNoise, kind: str, l: int, rng: np.random.Generator
) -> float:
    """One paired run of the §8 simulator, step by step: ``J − J_A`` for assistance at l
    (starting on p_0 with no uncertainty)."""
    x = plan.points[0].copy()
    unassisted = 0.0
    before = 0.0
    noise_after = []
    for k in range(1, plan.m + 1):
        d = plan.points[k] - plan.points[k - 1]
        eps = noise.factor((d / np.linalg.norm(d))[None])[0] @ rng.standard_normal(2)
        x = x + d + eps
        unassisted += float(cmap.lookup(x))
        if k <= l:
            x_l = x.copy()
            if k < l or kind == "localization":
                before += float(cmap.lookup(x))
        else:
            noise_after.append((d, eps))
    if kind == "relocation":
        y = plan.points[l].copy()
        assisted = before + float(cmap.lookup(y))
    else:
        y = x_l
        p_l = plan.points[l]
        dist = float(np.linalg.norm(p_l - y))
        u = (p_l - y) / dist if dist > 0 else np.array([1.0, 0.0])
        assisted = before
        s = plan.step_length
        for _ in range(round(dist / s)):
            y = y + s * u + noise.factor(u[None])[0] @ rng.standard_normal(2)
            assisted += float(cmap.lookup(y))
    for d, eps in noise_after:
        y = y + d + eps
        assisted += float(cmap.lookup(y))
    return unassisted - assisted
