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
from numpy.typing import ArrayLike, NDArray
from scipy.stats import t as student_t

from coordinator.voa.engine import Belief, Kind
from robots.model.costmap import CostMap
from robots.model.motion import (
    MotionNoise,
    Plan,
    check_psd,
    check_step,
    resolve_candidates,
    step_covariances,
)
from robots.model.sensing import Fixes, Sensing, as_cov, kalman_gain, updated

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


def _draws_of(
    plan: Plan, noise: MotionNoise, z: FloatArray, start_cov: FloatArray, z0: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Each step's noise ``ε_k`` (runs, m, 2; ``[:, k−1]`` drives step k) and the starting
    offsets ``N(0, Σ_c)`` (runs, 2) from the standard-normal draws ``z`` and ``z0``."""
    eps = np.einsum("kij,nkj->nki", noise.factor(plan.step_directions()), z)
    return eps, z0 @ _root(start_cov).T


def simulate_unassisted(
    plan: Plan, noise: MotionNoise, z: FloatArray, belief: Belief, z0: FloatArray
) -> FloatArray:
    """True positions ``x_k`` (runs, m+1, 2) for standard-normal draws ``z`` (runs, m, 2)
    and ``z0`` (runs, 2) for the starting offset ``N(0, Σ_c)`` at step c (§3)."""
    c = belief.step
    eps, start = _draws_of(plan, noise, z, check_psd(belief.cov, "start covariance Σ_c"), z0)
    eps[:, :c] = 0.0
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
    fixes: Fixes | None = None,
    fix_cov: ArrayLike | None = None,
    truth: TruthSensing | None = None,
) -> AecdResult:
    """AECD per candidate over ``runs`` paired runs, drawn in fixed-size chunks so that any
    number of runs fits in memory and the result depends only on (seed, runs).

    ``fixes``: the plan's landmark fixes (§11); ``fix_cov``: approx_localization's ``R_h``
    (§12).  Without them the draws and the arithmetic are the ones they always were.
    ``truth``: fixes decided by the runs' true positions instead of ``fixes`` (the study of
    what §11's planned-point rule approximates; VOA is not expected to match it)."""
    belief = belief or Belief()
    check_step(plan, belief.step, "current step", lo=0, hi=plan.m)
    if kind not in ("relocation", "localization", "approx_localization"):
        raise ValueError(
            f"unknown assistance kind {kind!r} (use relocation, localization or "
            "approx_localization)"
        )
    if kind == "approx_localization" and fix_cov is None:
        raise ValueError("approx_localization needs the helper's fix covariance (fix_cov)")
    if kind != "approx_localization" and fix_cov is not None:
        raise ValueError(f"a fix covariance is for approx_localization, not {kind}")
    r_h = None if fix_cov is None else as_cov(fix_cov, "fix covariance R")
    if fixes is not None and (len(fixes.steps) != plan.m + 1 or not fixes.any_after(belief.step)):
        if len(fixes.steps) != plan.m + 1:
            raise ValueError(
                f"fixes are for {len(fixes.steps) - 1} steps, the plan has m = {plan.m}"
            )
        fixes = None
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
        if fixes is None and r_h is None and truth is None:
            diffs, cost = _chunk(cmap, plan, noise, kind, steps, belief, rng, n)
        else:
            diffs, cost = _chunk_sensing(
                cmap, plan, noise, kind, steps, belief, rng, n, fixes, r_h, truth
            )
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
    x_l = x_after[:, 0]
    total, end, _, _ = _corrective(cmap, noise, p_l, step_length, x_l, x_l, zc)
    # Resuming from `end` with the unassisted run's own noise: its path shifted by end − x_l.
    resumed = x_after[:, 1:] + (end - x_l)[:, None]
    return total + cmap.lookup(resumed).sum(axis=1)


# --- with landmark fixes (§11) and approximate localization (§12) ------------------------------


def _chunk_sensing(
    cmap: CostMap,
    plan: Plan,
    noise: MotionNoise,
    kind: Kind,
    steps: Sequence[int],
    belief: Belief,
    rng: np.random.Generator,
    runs: int,
    fixes: Fixes | None,
    r_h: FloatArray | None,
    truth: TruthSensing | None = None,
) -> tuple[FloatArray, FloatArray]:
    """``_chunk`` for robots that take fixes: each step's fix ``z = x_k + v`` is drawn and
    the robot steers from its Kalman estimate, so a run is driven step by step
    (``_drive``).  Draws, in order: the plan's noise and the start offset as ``_chunk``'s,
    the landmark fixes' ``v``, the helper's fix, the corrective steps."""
    m, c = plan.m, belief.step
    q = step_covariances(plan, noise)
    z = rng.standard_normal((runs, m, 2))
    z0 = rng.standard_normal((runs, 2))
    start_cov = check_psd(belief.cov, "start covariance Σ_c")
    eps, offset0 = _draws_of(plan, noise, z, start_cov, z0)
    fix_cov = truth.sensing.cov if truth is not None else None if fixes is None else fixes.cov
    vf = _draws(rng, runs, m, fix_cov)
    vh = rng.standard_normal((runs, 2)) @ _root(r_h).T if r_h is not None else None
    x, err, beliefs = _drive(plan, q, fixes, eps, vf, c, offset0, start_cov, truth)
    cost = cmap.lookup(x)
    cost[:, : c + 1] = 0.0
    diffs = np.empty((runs, len(steps)))
    zero = np.zeros((runs, 2))
    if kind == "relocation":
        for i, l in enumerate(steps):
            xr = _drive(plan, q, fixes, eps, vf, l, zero, np.zeros((2, 2)), truth)[0]
            assisted = float(cmap.lookup(plan.points[l])) + cmap.lookup(xr[:, l + 1 :]).sum(1)
            diffs[:, i] = cost[:, l:].sum(axis=1) - assisted
        return diffs, cost[:, c + 1 :].sum(axis=1)
    starts = []
    for l in steps:
        # The estimate the corrective path starts from, and the posterior P_0 (§12).
        if vh is None or r_h is None:
            starts.append((x[:, l], np.zeros((2, 2))))
            continue
        prior = beliefs[l]  # after a landmark fix at l, if any; else D_l
        gain = kalman_gain(prior, r_h)
        e_l = err[:, l]
        starts.append(
            (x[:, l] - (e_l - (gain @ (e_l + vh)[..., None])[..., 0]), updated(prior, r_h, gain))
        )
    # Enough corrective draws for the longest corrective path of any run (m' ≤ ⌈d/s⌉).
    far = max(
        float(np.linalg.norm(est - plan.points[l], axis=1).max())
        for (est, _), l in zip(starts, steps, strict=True)
    )
    zc = rng.standard_normal((runs, int(np.ceil(far / plan.step_length)) + 1, 2))
    for i, (l, (estimate, p0)) in enumerate(zip(steps, starts, strict=True)):
        p_l = plan.points[l]
        corrective, end, m_corr, u = _corrective(
            cmap, noise, p_l, plan.step_length, x[:, l], estimate, zc
        )
        b0 = p0 + m_corr[:, None, None] * noise.cov(u)  # what it believes after (§12)
        xa = _drive(plan, q, fixes, eps, vf, l, end - plan.points[l], b0, truth)[0]
        assisted = corrective + cmap.lookup(xa[:, l + 1 :]).sum(axis=1)
        diffs[:, i] = cost[:, l + 1 :].sum(axis=1) - assisted
    return diffs, cost[:, c + 1 :].sum(axis=1)


def _root(cov: FloatArray) -> FloatArray:
    w, v = np.linalg.eigh(cov)
    return np.asarray(v * np.sqrt(np.clip(w, 0.0, None)), dtype=np.float64)


def _draws(rng: np.random.Generator, runs: int, m: int, cov: FloatArray | None) -> FloatArray:
    """Fix noise ``v_k ~ N(0, R)`` for steps 1…m (runs, m, 2); zeros without fixes."""
    if cov is None:
        return np.zeros((runs, m, 2))
    return np.asarray(rng.standard_normal((runs, m, 2)) @ _root(cov).T, dtype=np.float64)


@dataclass(frozen=True)
class TruthSensing:
    """Fixes decided by where a run truly *is* (a landmark within ``sensing.range`` of
    ``x_k``), not by its plan: the rule §11 approximates, for measuring that gap."""

    landmarks: FloatArray  # (n, 2)
    sensing: Sensing

    def fixed(self, x: FloatArray) -> NDArray[np.bool_]:
        """Which runs at positions ``x`` (runs, 2) have a landmark within range."""
        if len(self.landmarks) <= 16:  # a few: the direct distances are cheapest
            d2 = ((x[:, None, :] - self.landmarks[None, :, :]) ** 2).sum(axis=2)
            return np.asarray(d2.min(axis=1) <= self.sensing.range**2)
        from scipy.spatial import cKDTree

        dist, _ = cKDTree(self.landmarks).query(x, distance_upper_bound=self.sensing.range * 1.5)
        return np.asarray(dist <= self.sensing.range)


def _drive(
    plan: Plan,
    q: FloatArray,
    fixes: Fixes | None,
    eps: FloatArray,
    vf: FloatArray,
    start: int,
    err0: FloatArray,
    b0: FloatArray,
    truth: TruthSensing | None = None,
) -> tuple[FloatArray, FloatArray, list[FloatArray]]:
    """Positions ``x_k``, estimation errors ``x_k − x̂_k`` (runs, m+1, 2) and the believed
    covariances ``P_k`` (2×2 or per run) from step ``start``, where the robot believes it is
    at ``p_start`` with covariance ``b0`` (2×2, or per run) while it is at
    ``p_start + err0``.  Each step it drives the displacement from its estimate to the next
    planned point with noise ``eps[:, k−1]``; at a fixed step (``fixes``, or per run by
    ``truth``) it takes ``z = x_k + vf[:, k−1]`` and updates by the Kalman rule (§11).
    Zero before ``start``."""
    runs, m = len(err0), plan.m
    x = np.zeros((runs, m + 1, 2))
    errs = np.zeros((runs, m + 1, 2))
    x[:, start] = plan.points[start] + err0
    errs[:, start] = err0
    err, b = err0, b0
    if truth is not None:
        b = np.broadcast_to(b0, (runs, 2, 2)).copy()
    beliefs = [b] * (start + 1)
    for k in range(start + 1, m + 1):
        dev = err + eps[:, k - 1]
        x[:, k] = plan.points[k] + dev
        b = b + q[k]
        if truth is not None:
            r = truth.sensing.cov
            at = truth.fixed(x[:, k])
            gain = kalman_gain(b, r) * at[:, None, None]
            err = dev - (gain @ (dev + vf[:, k - 1])[..., None])[..., 0]
            b = np.where(at[:, None, None], updated(b, r, gain), b)
        elif fixes is not None and fixes.steps[k]:
            gain = kalman_gain(b, fixes.cov)
            err = dev - (gain @ (dev + vf[:, k - 1])[..., None])[..., 0]
            b = updated(b, fixes.cov, gain)
        else:
            err = dev
        errs[:, k] = err
        beliefs.append(b)
    return x, errs, beliefs


def _corrective(
    cmap: CostMap,
    noise: MotionNoise,
    p_l: FloatArray,
    step_length: float,
    x_l: FloatArray,
    estimate: FloatArray,
    zc: FloatArray,
) -> tuple[FloatArray, FloatArray, NDArray[np.int64], FloatArray]:
    """The corrective path of §6 (§12: steered from ``estimate``; §6: ``estimate = x_l``)
    while the robot truly starts at ``x_l``: ``m' = round(d / s)`` steps of the plan's
    ``step_length`` s along u, noise from the standard-normal draws ``zc`` (runs, ≥ max m',
    2).  Its cost per run, where it ends, ``m'`` and the unit directions ``u`` (+x where
    ``d = 0``)."""
    runs = len(x_l)
    to_plan = p_l[None] - estimate
    d = np.linalg.norm(to_plan, axis=1)
    m_corr = np.rint(d / step_length).astype(np.int64)
    u = np.divide(to_plan, d[:, None], out=np.zeros_like(to_plan), where=d[:, None] > 0)
    u_safe = np.where(d[:, None] > 0, u, [1.0, 0.0])
    k_max = int(m_corr.max(initial=0))
    total = np.zeros(runs)
    end = x_l
    if k_max > 0:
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
    return total, end, m_corr, u_safe
