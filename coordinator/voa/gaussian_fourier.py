"""Expected cost of isotropic Gaussians ``E M(N(μ, σ²·I))`` (spec voa-model.md §7) in the
Fourier domain: the rule relocation (§5) uses on fine maps.

Lengths are in the map's unit, variances in its square (any unit: the rule has none).

**Method.**  With ``M = c + M'`` (``c`` the outside cost, ``M'`` zero off the grid),
``E M(N(μ, σ²I)) = c + (M' ∗ φ_σ)(μ)``.  ``M'`` is piecewise constant, so its continuous
Fourier transform on the lattice ``k = 2πn/L`` is exact: the DFT of ``M'`` zero-padded to
N×N (``L = N·r``) times the first cell's phase and ``r² sinc(k_x r/2) sinc(k_y r/2)``
(``localization_fourier.map_spectrum``, one FFT per map and N, kept on the map).  By
Poisson summation ``(1/L²) Σ_k M̃'(k) e^{−σ²|k|²/2} e^{ik·μ}`` is the convolution at μ plus
its periodic images.  The summand is separable,
``e^{−σ²k_x²/2 + ik_x μ_x} · e^{−σ²k_y²/2 + ik_y μ_y}``, so G Gaussians are one complex
matrix product ``(G × n_y)·(n_y × n_x)`` and a row-wise dot with the x factors.  Only the
half plane ``n_x ≥ 0`` is summed (``M'`` real, the kernel even).  Gaussians are grouped by
variance into blocks ``[v₀, √2·v₀)``; a block sums the square ``|n_x|, |n_y| ≤ n_b`` its
smallest variance needs, so wide Gaussians cost only the low frequencies.

**Error bound** (absolute, per Gaussian, ``TOL·max(max|M|, |c|)`` in all, half each):

* *aliasing*: every periodic image of the grid lies at least ``L − D`` from μ along one
  axis, ``D`` the largest distance along an axis from μ to a far edge of the grid; the
  images add at most ``max|M'|·4Φc((L − D)/σ)``.  ``L`` is the smallest FFT size (from a
  ladder, so the cached spectrum is shared between calls) meeting the budget for every
  Gaussian of the call.  A Gaussian whose mass on the grid's box is below the whole budget
  (over ``max|M'|``) is ``c`` and sets no ``L``.
* *frequency cut*: by Cauchy–Schwarz and Parseval (``(1/L²)Σ|M̃'|² = ∫M'²``) the dropped
  terms add at most ``‖M'‖₂·((1/L²)Σ_{|k|>K} e^{−σ²|k|²})^{½}``, the lattice sum bounded
  as in ``localization_fourier._lattice_tail``; the square of half-width ``n_b·h ≥ K``
  holds the disc ``|k| ≤ K``.  No frequency beyond N/2 is dropped silently: ``M̃'`` is the
  exact transform at every lattice point (the DFT is periodic, the sinc is not).
* *isotropy*: a covariance with ``Σxy = 0`` and ``|Σxx − Σyy| ≤ ISOTROPY_RTOL·Σxx`` is taken
  at ``σ² = (Σxx + Σyy)/2``.  The derivative of ``E M`` with respect to one axis' variance
  v is at most ``max|M'|·2φ(1)/v`` (the cell masses' derivatives are differences of
  ``t·φ(t)/2v`` at the cell edges, and ``t·φ(t)`` has total variation ``4φ(1)``), so the
  change is below ``0.5·ISOTROPY_RTOL·max|M'|``, far below the budget.
* *rounding*: the sum's terms have an absolute sum of at most ``‖M'‖₂/(σ√(4π))``
  (Cauchy–Schwarz again), each with a relative error of about ``|k·μ|·1e-16`` from its
  phase (``|k·μ|`` up to ~10³ rad on the fine floor plan): ~1e-12 of ``max|M'|`` there;
  checked by the tests (3e-12 on a VOA of 160 terms), not part of the stated bound.

A Gaussian is left to ``gaussian_cost.expected_costs`` (today's real-space rule) when it is
not isotropic, has zero variance (a point lookup), needs so many frequencies (σ small
against the lattice) that the real-space rule is cheaper by the cost model
(``FOURIER_NS_PER_POINT`` …), or needs a period beyond ``MAX_PERIOD_CELLS`` (far off the
grid with a large σ); and all of them when this rule would save less than its fixed cost
``FIXED_NS`` (small maps).

On example:floorplan_7 (400×400 cells of 0.05 m) with a 20 m path at 0.25 m steps,
``Q = 0.05·I`` m² per step and 15 candidates, relocation's 680 Gaussians of positive
variance take N = 640 (L = 32 m); the 16 of σ² = 0.05 m² stay with the real-space rule (a
half-width of 172 frequencies would cost more than their 77×77-cell windows), the other 664
go in 10 blocks of half-width 122 (σ² = 0.1 m²) down to 21 (σ² ≥ 3.65 m²).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.special import ndtr, ndtri

from coordinator.voa import gaussian_cost
from coordinator.voa.localization_fourier import _cutoff, _sinc, map_spectrum
from robots.model.costmap import CostMap

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

#: Error bound per Gaussian, relative to ``max(max|M|, |outside_cost|)`` (module docstring).
TOL = 1e-10
#: ``Σxy = 0`` and ``|Σxx − Σyy| ≤ ISOTROPY_RTOL·Σxx`` counts as isotropic.
ISOTROPY_RTOL = 1e-13
#: Cost model (ns, one core) choosing between this rule and the real-space one per variance:
#: a half-plane lattice point of a block's product, a cell of a real-space window, a grid
#: cell of the real-space dense product, and this rule's fixed cost per call (spectrum
#: lookup, lattice, bounds).  Measured on the fine floor plan and the paper's map.
FOURIER_NS_PER_POINT = 0.75
REAL_NS_PER_WINDOW_CELL = 2.0
REAL_NS_PER_GRID_CELL = 0.2
FIXED_NS = 1.5e6
#: FFT sizes are ``b·2^e``, b in this ladder (2·3·5·7-smooth, steps ≤ 1.2), so that calls
#: with nearby needs share one cached spectrum.
_LADDER = (8, 9, 10, 12, 14)
#: Largest period, in cells, as a multiple of the grid's larger side (beyond it: the
#: real-space rule for the Gaussians that would need it).
MAX_PERIOD_CELLS = 4
#: Block variance ratio: a block holds variances in ``[v₀, BLOCK_RATIO·v₀)``.
BLOCK_RATIO = math.sqrt(2.0)


def fft_size(cells: float) -> int:
    """Smallest ladder size ``b·2^e`` (b in ``_LADDER``) of at least ``cells``."""
    need = max(math.ceil(cells), 1)
    e = 0
    while True:
        for b in _LADDER:
            if b << e >= need:
                return b << e
        e += 1


def _phases(theta: FloatArray, count: int) -> NDArray[np.complex128]:
    """``e^{inθ_g}`` for n = 0…count − 1, (G, count), as ``e^{ifθ}·e^{iFqθ}`` (n = Fq + f,
    F ≈ √count): the coarse factors by direct exponentials, the fine ones as running
    products of ``e^{iθ}`` (at most F − 1 roundings), so each entry is within ~F ulp of the
    direct value at ~2√count complex exponentials per Gaussian instead of count."""
    fine_n = max(math.isqrt(count - 1) + 1, 1) if count > 1 else 1
    base = np.exp(1j * theta)
    fine = np.cumprod(np.broadcast_to(base[:, None], (len(theta), fine_n)), axis=1)
    fine = np.concatenate([np.ones((len(theta), 1)), fine[:, :-1]], axis=1)
    coarse = np.exp(1j * np.multiply.outer(theta, fine_n * np.arange(-(-count // fine_n))))
    both = np.einsum("gq,gf->gqf", coarse, fine)
    return both.reshape(len(theta), -1)[:, :count]


def _real_ns(var: FloatArray, r: float, nx: int, ny: int) -> FloatArray:
    """The cost model's real-space cost (ns) of a Gaussian of variance ``var``."""
    window = (2 * gaussian_cost.WINDOW_SIGMAS * np.sqrt(var) / r + 1) ** 2
    return np.minimum(REAL_NS_PER_WINDOW_CELL * window, REAL_NS_PER_GRID_CELL * nx * ny)


def _best_saving(var: FloatArray, ratio: float, r: float, nx: int, ny: int) -> float:
    """An upper bound (ns) on what this rule can save over the real-space one: each
    Gaussian's lattice at least the half-width ``_cutoff`` starts from over the widest
    spacing (the period is at least the grid); ``ratio`` is ``‖M'‖₂`` over the budget."""
    k_low = np.sqrt(max(2 * math.log(max(2 * ratio, 2.0)), 1.0) / var)
    n_low = np.ceil(k_low * max(nx, ny) * r / (2 * math.pi))
    cost = FOURIER_NS_PER_POINT * (2 * n_low + 1) * (n_low + 1)
    return float(np.maximum(_real_ns(var, r, nx, ny) - cost, 0.0).sum())


def isotropic_costs(
    cmap: CostMap, means: ArrayLike, variances: ArrayLike, tol: float = TOL
) -> tuple[FloatArray, BoolArray]:
    """``E M(N(μ_g, σ_g²·I))`` for the Gaussians this rule covers (module docstring).

    Parameters
    ----------
    cmap : the cost map.
    means : (G, 2) means μ_g (map unit).
    variances : (G,) variances σ_g² (map unit²), > 0.
    tol : error bound per Gaussian relative to ``max(max|M|, |outside_cost|)``.

    Returns
    -------
    (values, covered): (G,) expected costs, NaN where not covered, and the (G,) mask of the
    Gaussians covered (the others are the caller's: σ too small for the lattice, or a
    period too long).
    """
    mu = np.asarray(means, dtype=np.float64).reshape(-1, 2)
    var = np.asarray(variances, dtype=np.float64).reshape(-1)
    if len(mu) != len(var):
        raise ValueError(f"{len(mu)} means but {len(var)} variances")
    if not (var > 0).all() or not np.isfinite(var).all():
        raise ValueError("every variance must be positive and finite")
    out = np.full(len(mu), np.nan)
    covered = np.zeros(len(mu), dtype=bool)
    if not len(mu):
        return out, covered
    c_out = cmap.outside_cost
    m_prime = cmap.values - c_out
    max_mp = float(np.abs(m_prime).max())
    scale = max(float(np.abs(cmap.values).max()), abs(c_out), 1e-300)
    budget = tol * scale
    if max_mp == 0.0:
        out[:] = c_out
        return out, np.ones(len(mu), dtype=bool)
    r = cmap.resolution
    ny, nx = cmap.shape
    ox, oy = cmap.origin
    sd = np.sqrt(var)
    norm2 = math.sqrt(float((m_prime * m_prime).sum()) * r * r)
    if _best_saving(var, norm2 / budget, r, nx, ny) < FIXED_NS:
        return out, covered  # the real-space rule is cheaper for all of them

    # Off the grid: mass on the grid's box times max|M'| below the budget → c, within it.
    box = (ndtr((ox + nx * r - mu[:, 0]) / sd) - ndtr((ox - mu[:, 0]) / sd)) * (
        ndtr((oy + ny * r - mu[:, 1]) / sd) - ndtr((oy - mu[:, 1]) / sd)
    )
    far = max_mp * box <= budget
    out[far] = c_out
    covered[far] = True
    todo = np.nonzero(~far)[0]
    if not len(todo):
        return out, covered

    # Period: L ≥ D_g + z·σ_g with 4Φc(z) = (budget/2)/max|M'|.
    z = float(-ndtri(min(budget / (8 * max_mp), 0.25)))
    d_far = np.maximum.reduce(
        [
            mu[todo, 0] - ox,
            ox + nx * r - mu[todo, 0],
            mu[todo, 1] - oy,
            oy + ny * r - mu[todo, 1],
        ]
    )
    need = np.maximum((d_far + z * sd[todo]) / r, max(nx, ny))
    fits = need <= MAX_PERIOD_CELLS * max(nx, ny, 64)
    todo, need = todo[fits], need[fits]
    if not len(todo):
        return out, covered
    n_fft = fft_size(float(need.max()))
    big_l = n_fft * r
    h = 2 * math.pi / big_l

    # Blocks of variances in [v₀, BLOCK_RATIO·v₀) over the distinct variances (relocation's
    # terms share few); each block's half-width n_b from its smallest variance.
    uv, inv_v = np.unique(var[todo], return_inverse=True)
    inv_v = inv_v.reshape(-1)
    by_var = np.argsort(inv_v, kind="stable")
    starts = np.searchsorted(inv_v[by_var], np.arange(len(uv) + 1))
    # Per Gaussian, the real-space rule's cost (its window, or the whole grid in one dense
    # product) against this rule's (its lattice), by the cost model below.
    real_ns = _real_ns(uv, r, nx, ny)
    blocks: list[tuple[int, int, int]] = []
    saving = 0.0
    u0 = 0
    while u0 < len(uv):
        u1 = int(np.searchsorted(uv, BLOCK_RATIO * uv[u0], side="left"))
        n_b = math.ceil(_cutoff(float(uv[u0]), 1.0, norm2, h, budget / 2) / h)
        # Variances too small for the lattice (real_ns grows with σ) are left.
        cost = FOURIER_NS_PER_POINT * (2 * n_b + 1) * (n_b + 1)
        first = u0 + int(np.searchsorted(real_ns[u0:u1], cost))
        if first < u1:
            blocks.append((first, u1, n_b))
            saving += float(((real_ns[first:u1] - cost) * np.diff(starts[first : u1 + 1])).sum())
        u0 = u1
    if saving < FIXED_NS:
        return out, covered
    n_k = max(n for _, _, n in blocks)

    # The map's exact transform on the half-plane square |n_y| ≤ n_k, 0 ≤ n_x ≤ n_k,
    # over L² (and ×2 off the n_x = 0 column, which stands for both halves).
    spectrum = map_spectrum(cmap, n_fft)
    nxs = np.arange(n_k + 1)
    nys = np.arange(-n_k, n_k + 1)
    kx = h * nxs
    d_x = _sinc(kx * r / 2) * (r * r / (big_l * big_l))
    d_x[1:] *= 2.0
    d_y = _sinc(h * nys * r / 2)
    lat = spectrum[np.ix_(nys % n_fft, nxs % n_fft)] * (d_y[:, None] * d_x[None, :])
    # e^{ik·(μ − first cell's centre)} per distinct mean and axis, k = h·n, n = 0…n_k (the
    # y factors at −n are the conjugates of those at n).
    centre = np.array([ox + r / 2, oy + r / 2])
    um, inv_m = np.unique(mu[todo], axis=0, return_inverse=True)
    inv_m = inv_m.reshape(-1)
    phase_x = _phases(h * (um[:, 0] - centre[0]), n_k + 1)
    phase_y = _phases(h * (um[:, 1] - centre[1]), n_k + 1)
    for u0, u1, n_b in blocks:
        sel = by_var[starts[u0] : starts[u1]]
        damp = np.exp(-0.5 * np.multiply.outer(uv[u0:u1], kx[: n_b + 1] ** 2))[inv_v[sel] - u0]
        a_x = damp * phase_x[inv_m[sel], : n_b + 1]
        a_pos = damp * phase_y[inv_m[sel], : n_b + 1]
        a_y = np.concatenate([a_pos[:, :0:-1].conj(), a_pos], axis=1)
        rows = a_y @ lat[n_k - n_b : n_k + n_b + 1, : n_b + 1]
        g = todo[sel]
        out[g] = c_out + np.einsum("gx,gx->g", rows, a_x).real
        covered[g] = True
    return out, covered


def expected_costs(
    cmap: CostMap, means: ArrayLike, covs: ArrayLike, tol: float = TOL
) -> FloatArray:
    """``E M(N(μ_g, Σ_g))`` for means (G, 2) and covariances (G, 2, 2) → (G,): isotropic
    ``Σ_g = σ²·I`` (σ > 0) by ``isotropic_costs`` where it covers them, every other
    Gaussian (and those it leaves) by ``gaussian_cost.expected_costs``."""
    mu = np.asarray(means, dtype=np.float64).reshape(-1, 2)
    cov = np.asarray(covs, dtype=np.float64).reshape(-1, 2, 2)
    if len(mu) != len(cov):
        raise ValueError(f"{len(mu)} means but {len(cov)} covariances")
    a, b, c = cov[:, 0, 0], cov[:, 0, 1], cov[:, 1, 1]
    iso = (b == 0) & (cov[:, 1, 0] == 0) & (a > 0) & (np.abs(a - c) <= ISOTROPY_RTOL * a)
    iso &= np.isfinite(a) & np.isfinite(c)
    out = np.empty(len(mu))
    rest = ~iso
    if iso.any():
        idx = np.nonzero(iso)[0]
        values, covered = isotropic_costs(cmap, mu[idx], 0.5 * (a[idx] + c[idx]), tol)
        if not covered.any():
            return gaussian_cost.expected_costs(cmap, mu, cov)  # no copies of the subsets
        out[idx[covered]] = values[covered]
        rest[idx[~covered]] = True
    if rest.any():
        out[rest] = gaussian_cost.expected_costs(cmap, mu[rest], cov[rest])
    return out
