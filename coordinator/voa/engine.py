"""Value of Assistance for one agent on one path (spec voa-model.md §5–6).

Pure functions over numpy arrays: a cost map, a plan, a noise model and the agent's
belief at its current step ``c`` go in; VOA per candidate step comes out.  Every expected
cost goes through :func:`coordinator.voa.gaussian_cost.expected_costs`, batched.

Lengths are in the map's unit (metres for a ROS map), variances in its square.
Localization is computed with the plan's step length ``s`` as the unit of length
(``in_step_units``), where its corrective path of ``m' = round(d / s)`` steps of length
``s`` becomes ``round(d)`` unit steps.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from coordinator.voa import gaussian_fourier, localization_fourier
from coordinator.voa.gaussian_cost import expected_costs
from coordinator.voa.localization_quadrature import (
    StepQ,
    TableCache,
    expected_after,
    outer_density,
)
from robots.model.costmap import CostMap
from robots.model.motion import (
    MotionNoise,
    Plan,
    check_psd,
    check_step,
    resolve_candidates,
    step_covariances,
)
from robots.model.sensing import Fixes, as_cov, kalman_gain, predict, predict_from_many, updated

FloatArray = NDArray[np.float64]
Kind = Literal["relocation", "localization", "approx_localization"]
Method = Literal["exact", "paper"]

#: The exact localization quadrature refines until successive levels agree to this
#: fraction of the value (spec §6).
LOCALIZATION_RTOL = 1e-6
#: Outer integral truncated at this many standard deviations of the belief at l.
OUTER_SIGMAS = 6.5


@dataclass(frozen=True)
class Belief:
    """Where the agent is on its plan: current step ``c`` and covariance ``Σ_c``."""

    step: int = 0
    cov: FloatArray = field(default_factory=lambda: np.zeros((2, 2)))


@dataclass(frozen=True)
class VoaResult:
    kind: Kind
    method: Method
    steps: list[int]
    tau: FloatArray
    voa: FloatArray
    #: Expected unassisted cost of the rest of the plan, ``Σ_{k=c+1..m} E M(N(p_k, Σ_k))``.
    expected_cost: float
    #: Quadrature levels used per candidate (exact localization only).
    levels: list[int] = field(default_factory=list)
    #: ``E M(N(p_k, Σ_k))`` for k = 0…m (zero up to c): ``expected_cost`` from any later
    #: step ``c' ≥ c`` whose belief follows the prediction is the sum over ``k > c'``.
    unassisted: FloatArray = field(default_factory=lambda: np.zeros(0))


@dataclass(frozen=True)
class _Setup:
    cmap: CostMap
    plan: Plan
    noise: MotionNoise
    start: int
    sigma: FloatArray  # Σ_k, (m+1, 2, 2): D_k of §11, before step k's fix
    cumq: FloatArray  # S_k = Σ_{j≤k} Q_j, (m+1, 2, 2); Σ_{l→k} = S_k − S_l without fixes
    unassisted: FloatArray  # E M(N(p_k, Σ_k)) for k = 0…m (0 before c+1)
    q: FloatArray  # Q_k for k = 0…m (zero at 0), what cumq sums
    fixes: Fixes | None = None
    post: FloatArray | None = None  # P_k of §11, after step k's fix (None: equal to sigma)

    def fixed_after(self, l: int) -> bool:
        """Does a landmark fix at some step ``k > l`` change the resumed plan's beliefs?"""
        return self.fixes is not None and self.fixes.any_after(l)


def _setup(
    cmap: CostMap,
    plan: Plan,
    noise: MotionNoise,
    belief: Belief,
    extra: Callable[[FloatArray], tuple[FloatArray, FloatArray]] | None = None,
    costs: Callable[[CostMap, FloatArray, FloatArray], FloatArray] = expected_costs,
    fixes: Fixes | None = None,
) -> tuple[_Setup, FloatArray]:
    """The unassisted belief and costs; ``extra`` (from ``S_k``) names more Gaussians
    (means, covariances) to evaluate in the same ``costs`` call, whose costs come
    back second (one call has one fixed cost, and shares CDF rows across both sets).
    ``fixes``: the landmark fixes of §11 (``Σ_k`` is then ``D_k``)."""
    start = check_step(plan, belief.step, "current step", lo=0, hi=plan.m)
    start_cov = check_psd(belief.cov, "start covariance Σ_c")
    q = step_covariances(plan, noise)
    # Σ_k = Σ_c + S_k − S_c (motion.belief_covariances, without a second pass over Q_k)
    cumq = np.cumsum(q, axis=0)
    post: FloatArray | None = None
    if fixes is not None and fixes.any_after(start):
        sigma, post = predict(q, fixes, start, start_cov)
    else:
        fixes = None
        sigma = np.zeros_like(cumq)
        sigma[start:] = start_cov + (cumq[start:] - cumq[start])
    unassisted = np.zeros(plan.m + 1)
    means, covs = plan.points[start + 1 :], sigma[start + 1 :]
    if extra is not None:
        more_means, more_covs = extra(cumq)
        means = np.concatenate([means, more_means])
        covs = np.concatenate([covs, more_covs])
    values = costs(cmap, means, covs)
    unassisted[start + 1 :] = values[: plan.m - start]
    setup = _Setup(cmap, plan, noise, start, sigma, cumq, unassisted, q, fixes, post)
    return setup, values[plan.m - start :]


def compute_voa(
    cmap: CostMap,
    plan: Plan,
    noise: MotionNoise,
    kind: Kind,
    candidates: str | Sequence[int] = "paper",
    belief: Belief | None = None,
    method: Method = "exact",
    rtol: float = LOCALIZATION_RTOL,
    fixes: Fixes | None = None,
    fix_cov: ArrayLike | None = None,
) -> VoaResult:
    """VOA of ``kind`` assistance at each candidate step (``"paper"``, ``"all"`` or steps).

    ``rtol`` is the relative tolerance to which the exact localization quadrature is
    refined (two successive levels must agree to it).  ``fixes``: the plan's landmark
    fixes (§11, ``sensing.plan_fixes``); ``fix_cov``: the helper's fix covariance ``R_h``
    of approx_localization (§12; required for that kind, refused for the others)."""
    belief = belief or Belief()
    steps = resolve_candidates(plan, candidates, belief.step)
    if fixes is not None and len(fixes.steps) != plan.m + 1:
        raise ValueError(f"fixes are for {len(fixes.steps) - 1} steps, the plan has m = {plan.m}")
    if kind == "approx_localization":
        if fix_cov is None:
            raise ValueError("approx_localization needs the helper's fix covariance (fix_cov)")
        if method != "exact":
            raise ValueError("approx_localization has no paper recipe: use method exact")
        r_h: FloatArray | None = as_cov(fix_cov, "fix covariance R")
    elif fix_cov is not None:
        raise ValueError(f"a fix covariance is for approx_localization, not {kind}")
    else:
        r_h = None
    levels: list[int] = []
    if kind == "relocation":
        owner, ls, ks = _relocation_terms(plan.m, steps)
        s, assisted = _setup(
            cmap,
            plan,
            noise,
            belief,
            lambda cumq: (plan.points[ks], _relocated_covs(cumq, fixes, ls, ks)),
            _relocation_costs,
            fixes,
        )
        voa = _relocation(s, len(steps), owner, ks, assisted)
    elif kind in ("localization", "approx_localization"):
        scale = plan.step_length**2
        s = _setup(*in_step_units(cmap, plan, noise, belief), fixes=_scaled(fixes, scale))[0]
        if r_h is not None and not r_h.any():
            r_h = None  # R_h = 0: §6 exactly, by the same rules
        if method == "exact":
            voa, levels = _localization_exact(s, steps, rtol, None if r_h is None else r_h / scale)
        elif method == "paper":
            voa = _localization_paper(s, steps)
        else:
            raise ValueError(f"unknown localization method {method!r} (use exact or paper)")
    else:
        raise ValueError(
            f"unknown assistance kind {kind!r} (use relocation, localization or "
            "approx_localization)"
        )
    total = float(s.unassisted.sum())
    return VoaResult(kind, method, steps, plan.tau(steps), voa, total, levels, s.unassisted)


def unassisted_costs(
    cmap: CostMap, plan: Plan, noise: MotionNoise, belief: Belief, fixes: Fixes | None = None
) -> FloatArray:
    """``E M(N(p_k, Σ_k))`` for k = 0…m, zero up to the belief's step (spec §3–4, §11)."""
    return _setup(cmap, plan, noise, belief, fixes=fixes)[0].unassisted


def _scaled(fixes: Fixes | None, variance_scale: float) -> Fixes | None:
    """The fixes with ``R`` in other units (step units: ×1/s²)."""
    if fixes is None or variance_scale == 1.0:
        return fixes
    return Fixes(fixes.steps, fixes.cov / variance_scale)


def _relocated_covs(
    cumq: FloatArray,
    fixes: Fixes | None,
    ls: NDArray[np.int64],
    ks: NDArray[np.int64],
) -> FloatArray:
    """``Σ_{l→k}`` of every relocation term (§5): ``S_k − S_l`` without fixes after the
    earliest candidate, else §11's recursion from 0 at each candidate ``l``."""
    if fixes is None or not len(ls) or not fixes.any_after(int(ls.min())):
        return cumq[ks] - cumq[ls]
    q = np.diff(cumq, axis=0, prepend=np.zeros((1, 2, 2)))
    starts, row = np.unique(ls, return_inverse=True)
    pre = predict_from_many(q, fixes, starts, np.zeros((len(starts), 2, 2)))
    return pre[row, ks]


def in_step_units(
    cmap: CostMap, plan: Plan, noise: MotionNoise, belief: Belief
) -> tuple[CostMap, Plan, MotionNoise, Belief]:
    """The same problem with the plan's step length ``s`` as the unit of length: every
    length ×1/s (map resolution and origin, waypoints, planned points), every variance
    ×1/s² (``Q``, ``Σ_c``); map values, steps and costs unchanged.

    VOA is a sum of map values at positions, so it does not depend on the unit of length
    (spec §6).  In step units the corrective path of §6 takes ``m' = round(d)`` steps of
    length 1, which is what the localization rules below are written for: their annuli
    ``r ∈ [n − ½, n + ½)`` are ``[(n − ½)·s, (n + ½)·s)`` in the map's unit, and their error
    bounds, relative to ``max|M|``, hold unchanged.  At ``s = 1`` the inputs come back as
    they are (the same numbers, bit for bit)."""
    s = plan.step_length
    if s == 1.0:
        return cmap, plan, noise, belief
    unit_maps: dict[float, CostMap] = cmap.__dict__.setdefault("_step_unit_maps", {})
    if s not in unit_maps:
        # Kept on the map, so its own per-map caches (padded grids) survive between calls.
        if len(unit_maps) >= 8:
            unit_maps.clear()
        unit_maps[s] = CostMap(
            cmap.values,
            resolution=cmap.resolution / s,
            origin=(cmap.origin[0] / s, cmap.origin[1] / s),
            outside_cost=cmap.outside_cost,
            version=f"{cmap.version}/step{s!r}",
        )
    scaled_plan = Plan(plan.waypoints / s, 1.0, plan.points / s, plan.length / s)
    scaled_noise = MotionNoise(noise.q / s**2, noise.frame)
    scaled_belief = Belief(belief.step, check_psd(belief.cov, "start covariance Σ_c") / s**2)
    return unit_maps[s], scaled_plan, scaled_noise, scaled_belief


def _relocation_terms(
    m: int, steps: Sequence[int]
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
    """Every term (candidate index, l, k) of §5, k = l…m, as three arrays."""
    ls_c = np.asarray(steps, dtype=np.int64)
    counts = m + 1 - ls_c
    owner = np.repeat(np.arange(len(ls_c)), counts)
    ls = ls_c[owner]
    ks = ls + np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts)
    return owner, ls, ks


#: Relocation's isotropic Gaussians (``Q = q·I``, ``Σ_c ∝ I``) take ``gaussian_fourier``'s
#: rule (bound 1e-10 of max|M| per Gaussian); False: ``expected_costs`` for every one.
FOURIER_RELOCATION = True


def _relocation_costs(cmap: CostMap, means: FloatArray, covs: FloatArray) -> FloatArray:
    """Relocation's expected costs: isotropic covariances by ``gaussian_fourier`` where its
    frequency budget covers them, every other Gaussian by ``expected_costs``."""
    if FOURIER_RELOCATION:
        return gaussian_fourier.expected_costs(cmap, means, covs)
    return expected_costs(cmap, means, covs)


def _relocation(
    s: _Setup, n: int, owner: NDArray[np.int64], ks: NDArray[np.int64], assisted: FloatArray
) -> FloatArray:
    """§5: ``VOA_R(l) = Σ_{k=l..m} E M(N(p_k, Σ_k)) − E M(N(p_k, Σ_{l→k}))`` from the
    assisted costs of the terms ``_relocation_terms``."""
    gain = s.unassisted[ks] - assisted
    return np.asarray(np.bincount(owner, weights=gain, minlength=n), dtype=np.float64)


def _remaining(s: _Setup, l: int) -> float:
    """Unassisted expected cost after step l: ``Σ_{k=l+1..m} E M(N(p_k, Σ_k))``."""
    return float(s.unassisted[l + 1 :].sum())


# --- localization, exact -------------------------------------------------------------------


@dataclass
class _Batch:
    """Gaussians to evaluate, each with a weight and the candidate it belongs to."""

    means: list[FloatArray] = field(default_factory=list)
    covs: list[FloatArray] = field(default_factory=list)
    weights: list[FloatArray] = field(default_factory=list)
    owner: list[NDArray[np.int64]] = field(default_factory=list)

    def add(self, means: FloatArray, covs: FloatArray, weights: FloatArray, owner: int) -> None:
        self.means.append(means.reshape(-1, 2))
        self.covs.append(np.broadcast_to(covs, (*means.shape[:-1], 2, 2)).reshape(-1, 2, 2))
        self.weights.append(weights.reshape(-1))
        self.owner.append(np.full(weights.size, owner))

    def sums(self, cmap: CostMap, n: int) -> FloatArray:
        if not self.means:
            return np.zeros(n)
        values = expected_costs(cmap, np.concatenate(self.means), np.concatenate(self.covs))
        w = np.concatenate(self.weights)
        sums = np.bincount(np.concatenate(self.owner), weights=w * values, minlength=n)
        return np.asarray(sums, dtype=np.float64)


def _smallest_sd(cov: FloatArray) -> float:
    return float(np.sqrt(max(np.linalg.eigvalsh(cov)[0], 0.0)))


def _localization_exact(
    s: _Setup, steps: Sequence[int], rtol: float, r_h: FloatArray | None = None
) -> tuple[FloatArray, list[int]]:
    """§6 with the outer expectation over ``x_l ~ N(p_l, Σ_l)`` by polar quadrature around
    ``p_l``: Gauss–Legendre in r on each annulus where ``m' = round(r)`` is constant (the
    integrand jumps only at r = n + ½) and the trapezoid rule in θ (periodic, so spectrally
    accurate).  ``s`` is in step units (``in_step_units``): r counts plan steps.  Each term
    of the sum gets the angular resolution its own kernel needs.  The rule is refined
    (level 0, 1, …) until two levels agree to ``rtol`` of the value.

    Isotropic inputs (``Q = q·I`` and ``Σ_l = σ_l²·I``) take the Fourier rule of
    ``localization_fourier`` (same truncation at ``OUTER_SIGMAS``, one pass, error bound
    1e-11 of max|M|), unless it would need too many frequencies.  Other noise that does not
    turn with the heading (world frame, or isotropic) takes the fast
    rule of ``localization_quadrature`` (shared kernels ``K·Q``); noise in the path frame
    the general rule ``_localization_level``.

    ``r_h`` (step units): approx_localization's fix covariance (§12).  It, and landmark
    fixes after ``l`` (§11), take the general rule, which is written for them."""
    voa = np.zeros(len(steps))
    levels = [0] * len(steps)
    scale = max(float(np.abs(s.cmap.values).max()), abs(s.cmap.outside_cost), 1e-300)
    # The floor keeps a VOA of ~0 from chasing noise-free digits forever.
    floor = 1e-12 * scale * s.plan.m
    q = _constant_q(s.noise)
    fast: list[int] = []
    fourier: list[int] = []
    iso_q = FOURIER_ISOTROPIC and s.noise.is_isotropic and s.noise.q[0, 0] > 0
    for i, l in enumerate(steps):
        lam = np.linalg.eigvalsh(s.sigma[l])
        if lam[1] <= 0:
            continue  # x_l = p_l surely: localization changes nothing.
        if r_h is not None or s.fixed_after(l):
            voa[i], levels[i] = _refined(s, l, rtol, floor, _posterior(s, l, r_h))
            continue
        if iso_q and lam[1] - lam[0] <= 1e-13 * lam[1]:
            fourier.append(i)  # Q = q·I and Σ_l = σ_l²·I: localization_fourier's rule
            continue
        if q is not None and lam[0] > 1e-12 * lam[1]:
            fast.append(i)
            continue
        voa[i], levels[i] = _refined(s, l, rtol, floor)
    if fourier:
        try:
            var = [float(np.linalg.eigvalsh(s.sigma[steps[i]]).mean()) for i in fourier]
            after = localization_fourier.expected_after(
                s.cmap,
                s.plan.points,
                float(s.noise.q[0, 0]),
                [steps[i] for i in fourier],
                var,
                [OUTER_SIGMAS * np.sqrt(v) + 0.5 for v in var],
            )
            for i, value in zip(fourier, after, strict=True):
                voa[i] = _remaining(s, steps[i]) - value
                levels[i] = 1
        except localization_fourier.FrequencyBudgetError:
            fast = sorted(fast + fourier)  # too many frequencies: the polar rule below
    if fast and q is not None:
        outers = [
            outer_density(steps[i], s.plan.points[steps[i]], s.sigma[steps[i]], OUTER_SIGMAS)
            for i in fast
        ]
        remaining = np.array([_remaining(s, steps[i]) for i in fast])
        active = np.arange(len(fast))
        tables: TableCache = {}
        prev_fast = remaining - expected_after(s.cmap, s.plan.points, q, outers, 0, tables)
        level = 1
        while len(active):
            cur_fast = remaining[active] - expected_after(
                s.cmap, s.plan.points, q, [outers[a] for a in active], level, tables
            )
            done = np.abs(cur_fast - prev_fast[active]) <= rtol * np.maximum(
                np.abs(cur_fast), floor
            )
            if level >= 6:
                done[:] = True
            for a, value in zip(active[done], cur_fast[done], strict=True):
                voa[fast[a]] = value
                levels[fast[a]] = level
            prev_fast[active] = cur_fast
            active = active[~done]
            level += 1
    return voa, levels


def _refined(
    s: _Setup, l: int, rtol: float, floor: float, p0: FloatArray | None = None
) -> tuple[float, int]:
    """The general rule at levels 0, 1, … until two agree to ``rtol`` (at most level 5)."""
    previous = _localization_level(s, l, 0, p0=p0)
    level = 1
    while True:
        current = _localization_level(s, l, level, p0=p0)
        if abs(current - previous) <= rtol * max(abs(current), floor) or level >= 5:
            return current, level
        previous = current
        level += 1


def _posterior(s: _Setup, l: int, r_h: FloatArray | None) -> FloatArray | None:
    """§12's ``P_0``: the covariance after the helper's fix ``R_h`` at ``l``, from the prior
    ``D_l`` updated first by a landmark fix at ``l``; None for exact localization."""
    if r_h is None:
        return None
    prior = s.sigma[l] if s.post is None else s.post[l]
    return updated(prior, r_h)


#: Isotropic inputs (``Q = q·I``, ``Σ_l = σ_l²·I``) take ``localization_fourier``'s rule,
#: exact to 1e-11 of max|M| and faster on every map measured; False: the polar rules.
FOURIER_ISOTROPIC = True

#: A world-frame Q correlated beyond this takes the general rule: its mixture split
#: (``localization_quadrature.StepQ``) would need more than ~270 nodes per kernel.
FAST_Q_RHO = 0.99


def _constant_q(noise: MotionNoise) -> StepQ | None:
    """Q as a ``StepQ`` when every step's noise is the same positive-definite Q (world
    frame, or isotropic in any frame) correlated no more than ``FAST_Q_RHO``, else None."""
    q = noise.q
    if not (noise.frame == "world" or noise.is_isotropic):
        return None
    if q[0, 0] <= 0.0 or q[1, 1] <= 0.0 or abs(q[0, 1]) > FAST_Q_RHO * np.sqrt(q[0, 0] * q[1, 1]):
        return None
    return StepQ.of(q)


def _localization_level(
    s: _Setup,
    l: int,
    level: int,
    n_r: int | None = None,
    beta: float | None = None,
    p0: FloatArray | None = None,
) -> float:
    """``Σ_{k>l} E M(N(p_k, Σ_k)) − E_{x_l}[G(x_l)]`` with quadrature ``level``.

    With ``p0`` (§12) the outer variable is the estimate ``x̂_l ~ N(p_l, Σ_l − P_0)`` and
    every kernel carries ``P_0``; with ``p0`` or landmark fixes after ``l`` (§11) the
    resumed plan's kernels are ``N(p_{l+j} + A_j r, C_j)`` from ``_resumed_chain``."""
    plan, noise = s.plan, s.noise
    m = plan.m
    p_l = plan.points[l]
    cov_l = s.sigma[l] if p0 is None else s.sigma[l] - p0
    w, v = np.linalg.eigh(cov_l)
    w = np.clip(w, 0.0, None)
    if w[1] <= 0:
        return 0.0  # x_l = p_l surely: localization changes nothing.
    n_r = n_r or round(4 * 1.5**level)
    beta = beta or 3.0 / 1.5**level  # angular spacing, in units of each kernel's smallest s.d.
    q_sd = _smallest_sd(noise.q) if noise.q.any() else 0.0
    r_max = OUTER_SIGMAS * np.sqrt(w[1])
    n_max = int(np.floor(r_max + 0.5))
    after = s.cumq[l + 1 : m + 1] - s.cumq[l]  # Σ_{l→l+j}, j = 1…m−l (without fixes)
    shift = plan.points[l + 1 : m + 1] - p_l  # p_{l+j} − p_l
    gl_x, gl_w = np.polynomial.legendre.leggauss(n_r)
    batch = _Batch()
    rank_one = w[0] <= 1e-18 * w[1]
    resume = p0 is not None or s.fixed_after(l)
    # Noise that turns with the heading makes the chain depend on the corrective direction.
    rotating = resume and noise.frame == "path" and not noise.is_isotropic
    base = np.zeros((2, 2)) if p0 is None else p0
    for n in range(n_max + 1):
        lo, hi = (0.0, 0.5) if n == 0 else (n - 0.5, n + 0.5)
        # §12's estimate can be far narrower than a step (a blurred fix): its rule stops at
        # the truncation radius itself, so that the nodes sit where its density is.
        hi = min(hi, r_max + 0.5) if p0 is None else min(hi, r_max)
        if hi <= lo:
            break
        r = lo + (hi - lo) * 0.5 * (gl_x + 1)
        wr = (hi - lo) * 0.5 * gl_w
        # One chain per set of angles (few: most resumed kernels share the base count); noise
        # that does not turn has one chain for every direction, the probe's own.
        chains: dict[int, tuple[FloatArray, FloatArray]] = {}
        chain_sd: FloatArray | None = None
        if resume:
            probe = _circle(16) if rotating else np.array([[1.0, 0.0]])
            probed = _resumed_chain(s, l, n, probe, base)
            if not rotating:
                chains[0] = probed
            chain_sd = np.sqrt(np.clip(np.linalg.eigvalsh(probed[1])[..., 0], 0.0, None)).min(1)
        # Kernels of this annulus: corrective steps j = 1…n, then the resumed plan.
        kernels: list[tuple[FloatArray | None, float, FloatArray, int]] = []
        for j in range(1, n + 1):
            kernels.append((None, float(j), np.zeros(2), j))
        for j in range(m - l):
            kernels.append((after[j], float(n), shift[j], j))
        n_thetas = []
        for base_cov, corr_steps, _, j in kernels:
            reach = (n - corr_steps + 0.5) if base_cov is None else 0.5
            if base_cov is None:
                kernel_sd = np.sqrt(corr_steps) * q_sd
                if p0 is not None:
                    kernel_sd = np.sqrt(corr_steps * q_sd**2 + _smallest_sd(p0) ** 2)
            elif chain_sd is not None:
                kernel_sd = float(chain_sd[j])
            else:
                kernel_sd = np.sqrt(max(corr_steps * q_sd**2 + _smallest_sd(base_cov) ** 2, 0.0))
            n_thetas.append(_angular_nodes(reach, kernel_sd, beta, hi, w, level))
        for (base_cov, corr_steps, offset, j), n_theta in zip(kernels, n_thetas, strict=True):
            if rank_one:
                theta = np.array([np.arctan2(v[1, 1], v[0, 1]), np.arctan2(-v[1, 1], -v[0, 1])])
                rr, tt = np.meshgrid(r, theta, indexing="ij")
                ww = np.repeat(wr[:, None], 2, axis=1)
                dens = np.exp(-0.5 * rr**2 / w[1]) / np.sqrt(2 * np.pi * w[1])
                weight = ww * dens
            else:
                theta = (np.arange(n_theta) + 0.5) * (2 * np.pi / n_theta)
                rr, tt = np.meshgrid(r, theta, indexing="ij")
                ww = wr[:, None] * (2 * np.pi / n_theta)
                e = np.stack([np.cos(tt), np.sin(tt)], -1)
                local = e @ v  # coordinates in Σ_l's eigenbasis
                quad = rr**2 * (local[..., 0] ** 2 / w[0] + local[..., 1] ** 2 / w[1])
                dens = np.exp(-0.5 * quad) / (2 * np.pi * np.sqrt(w[0] * w[1]))
                weight = ww * dens * rr
            e = np.stack([np.cos(tt), np.sin(tt)], -1)
            q_u = noise.cov(-e)
            if base_cov is None:
                means = p_l + (rr - corr_steps)[..., None] * e
                covs = corr_steps * q_u if p0 is None else corr_steps * q_u + p0
            elif resume:
                key = len(theta) if rotating else 0
                if key not in chains:
                    dirs = -e[0] if rotating else np.array([[1.0, 0.0]])
                    chains[key] = _resumed_chain(s, l, n, dirs, base)
                chain = chains[key]
                residual = (rr - n)[..., None] * e
                means = p_l + offset + (chain[0][j] @ residual[..., None])[..., 0]
                covs = chain[1][j]
            else:
                means = p_l + offset + (rr - n)[..., None] * e
                covs = n * q_u + base_cov
            batch.add(means, covs, weight, 0)
    expected = batch.sums(s.cmap, 1)[0]
    return _remaining(s, l) - float(expected)


def _circle(n: int) -> FloatArray:
    t = np.arange(n) * (2 * np.pi / n)
    return np.stack([np.cos(t), np.sin(t)], -1)


def _resumed_chain(
    s: _Setup, l: int, n: int, dirs: FloatArray, p0: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """§11's ``(A_j, C_j)``, j = 1…m−l, for a plan resumed at ``l`` after ``n`` corrective
    steps in the directions ``dirs`` (N, 2) from ``P_0``: arrays (m−l, N, 2, 2).

    ``C_j`` is the deviation's covariance at step ``l+j`` before its fix, ``A_j`` what is
    left there of the residual ``r`` (the identity until the first fix)."""
    q, m = s.q, s.plan.m
    c = p0 + n * s.noise.cov(dirs)
    a = np.broadcast_to(np.eye(2), c.shape).copy()
    gains = np.empty((m - l, *c.shape))
    covs = np.empty_like(gains)
    for j in range(1, m - l + 1):
        c = c + q[l + j]
        gains[j - 1], covs[j - 1] = a, c
        if s.fixes is not None and s.fixes.steps[l + j]:
            k = kalman_gain(c, s.fixes.cov)
            a = (np.eye(2) - k) @ a
            c = updated(c, s.fixes.cov, k)
    return gains, covs


def _angular_nodes(
    reach: float, kernel_sd: float, beta: float, r_hi: float, w: FloatArray, level: int
) -> int:
    """Trapezoid nodes in θ: enough for a kernel of s.d. ``kernel_sd`` swept over a circle of
    radius ``reach``, and for the angular variation of an anisotropic outer density."""
    base = round(6 * 1.5**level)
    if kernel_sd > 0:
        base = max(base, int(np.ceil(2 * np.pi * reach / (beta * kernel_sd))))
    aniso = r_hi**2 * (1.0 / w[0] - 1.0 / w[1])
    return int(max(base, np.ceil(2 * 1.5**level * aniso)))


# --- localization, the paper's recipe ------------------------------------------------------


def _localization_paper(s: _Setup, steps: Sequence[int]) -> FloatArray:
    """§6 ``paper``: the outer expectation as a sum over grid cells (their centres stand for
    the agent's position), and the resumed plan as one Gaussian per step whose extra
    covariance is the mean corrective covariance ``Σ_cells P(cell)·m'(cell)·Q_u``.

    ``s`` is in step units (``in_step_units``), so ``m'(cell) = round(d(cell))`` here is
    the spec's ``round(d(cell) / s)`` and each corrective step has length 1."""
    plan, noise, cmap = s.plan, s.noise, s.cmap
    m = plan.m
    r = cmap.resolution
    ox, oy = cmap.origin
    voa = np.empty(len(steps))
    corr = _Batch()
    mean_covs = []
    for i, l in enumerate(steps):
        p_l = plan.points[l]
        cov_l = s.sigma[l]
        sd = np.sqrt(np.clip(np.diag(cov_l), 0.0, None))
        # Cells of the map lattice (extended beyond the grid) within reach of N(p_l, Σ_l).
        ix = np.arange(
            np.floor((p_l[0] - OUTER_SIGMAS * sd[0] - ox) / r),
            np.floor((p_l[0] + OUTER_SIGMAS * sd[0] - ox) / r) + 1,
        )
        iy = np.arange(
            np.floor((p_l[1] - OUTER_SIGMAS * sd[1] - oy) / r),
            np.floor((p_l[1] + OUTER_SIGMAS * sd[1] - oy) / r) + 1,
        )
        gx, gy = np.meshgrid(ix, iy, indexing="xy")
        centres = np.stack([ox + (gx.ravel() + 0.5) * r, oy + (gy.ravel() + 0.5) * r], -1)
        prob = _cell_probabilities(gx.ravel(), gy.ravel(), r, ox, oy, p_l, cov_l)
        delta = p_l - centres
        dist = np.linalg.norm(delta, axis=1)
        m_corr = np.rint(dist).astype(np.int64)
        u = np.divide(delta, dist[:, None], out=np.zeros_like(delta), where=dist[:, None] > 0)
        q_u = noise.cov(np.where(dist[:, None] > 0, u, [1.0, 0.0]))
        mean_covs.append(np.einsum("c,c,cij->ij", prob, m_corr, q_u))
        for j in range(1, int(m_corr.max(initial=0)) + 1):
            sel = m_corr >= j
            corr.add(centres[sel] + j * u[sel], j * q_u[sel], prob[sel], i)
    corrective = corr.sums(cmap, len(steps))
    after = _Batch()
    for i, l in enumerate(steps):
        ks = np.arange(l + 1, m + 1)
        if s.fixed_after(l):  # §11: the fixes ahead from the mean corrective covariance
            covs = predict(s.q, s.fixes, l, mean_covs[i])[0][ks]
        else:
            covs = mean_covs[i] + (s.cumq[ks] - s.cumq[l])
        after.add(plan.points[ks], covs, np.ones(len(ks)), i)
    resumed = after.sums(cmap, len(steps))
    for i, l in enumerate(steps):
        voa[i] = _remaining(s, l) - corrective[i] - resumed[i]
    return voa


def _cell_probabilities(
    gx: NDArray[np.float64],
    gy: NDArray[np.float64],
    r: float,
    ox: float,
    oy: float,
    mean: FloatArray,
    cov: FloatArray,
) -> FloatArray:
    """``P(x ∈ cell)`` for lattice cells (gx, gy) under N(mean, cov), by the exact kernel
    applied to the indicator of each cell (a one-cell map)."""
    from scipy.special import ndtr

    if cov[0, 1] == 0.0:
        sx, sy = np.sqrt(cov[0, 0]), np.sqrt(cov[1, 1])

        def axis(lo: FloatArray, mu: float, sd: float) -> FloatArray:
            if sd == 0:
                return ((lo <= mu) & (mu < lo + r)).astype(np.float64)
            return ndtr((lo + r - mu) / sd) - ndtr((lo - mu) / sd)

        return axis(ox + gx * r, mean[0], sx) * axis(oy + gy * r, mean[1], sy)
    # P(x ∈ cell) = the mass of one unit cell at the origin under N(mean − corner, cov):
    # every cell is one Gaussian on the same one-cell map, so one batched call.
    corners = np.stack([ox + gx * r, oy + gy * r], axis=-1)
    cell = CostMap(np.ones((1, 1)), resolution=r, origin=(0.0, 0.0))
    return expected_costs(cell, mean[None, :] - corners, np.broadcast_to(cov, (len(gx), 2, 2)))
