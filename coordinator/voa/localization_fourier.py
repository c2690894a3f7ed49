"""Exact localization (spec voa-model.md §6) for isotropic inputs, in the Fourier domain.

Every length here is in units of the plan's step length ``s`` (``engine.in_step_units``:
lengths ×1/s, variances ×1/s²), so a corrective step has length 1 and ``m' = round(ρ)``.
Isotropic means ``Q = q·I`` for every step and ``Σ_l = σ_l²·I`` at the candidate step l.

**Method.**  Put the origin at ``p = p_l``; ``x_l = p + ρ·e(θ)`` with the radial density
``f(ρ) = exp(−ρ²/2σ_l²)/(2πσ_l²)``, truncated at the radius ``R`` the engine's other rules
use (``OUTER_SIGMAS·σ_l + ½``), so the annuli of constant ``m' = n`` are
``[n − ½, n + ½) ∩ [0, R)``.  Corrective step j (``m' ≥ j``, i.e. ``ρ ≥ j − ½``) is at
``p + (ρ − j)·e`` with covariance ``j·q·I``; resumed step i is at
``p + (ρ − m')·e + Δ_i`` (``Δ_i = p_{l+i} − p_l``) with covariance ``(m' + i)·q·I``.  The
outer density is radial, so the angular average of each term is a convolution of the map
with one radial kernel:

* corrective part ``= (M ∗ h_l)(p_l)``,
  ``ĥ_l(κ) = Σ_j e^{−jqκ²/2} · 2π ∫_{j−½}^{R} f(ρ)·ρ·J₀(κ(ρ − j)) dρ``;
* resumed part ``= Σ_i (M ∗ φ_{iq} ∗ r_l)(p_{l+i})``,
  ``r̂_l(κ) = Σ_n e^{−nqκ²/2} · 2π ∫_{annulus n} f(ρ)·ρ·J₀(κ(ρ − n)) dρ``

(``J₀`` is the angular average of ``e^{−ik·(ρ−j)e}``; it is even, so the part of annulus j
inside ``ρ < j`` needs nothing special).  With ``M = c + M'`` (``c`` = outside cost, ``M'``
zero off the grid) the constant contributes ``c·(ĥ_l(0) + (m − l)·r̂_l(0))``.  ``M'`` is
piecewise constant, so its continuous Fourier transform on the lattice ``k = 2πn/L`` is
exact: the FFT of ``M'`` zero-padded to N×N (``L = N·r``) times the cell's phase and
``r² sinc(k_x r/2) sinc(k_y r/2)`` (``map_spectrum``, one FFT per map and N, kept on the
map).  By Poisson summation ``(1/L²) Σ_k M̃'(k)·K̂(k)·e^{ik·y}`` is the convolution at y
plus its periodic images.  Evaluation at the planned points is separable:
``e^{ik·y} = e^{ik_x y_x} e^{ik_y y_y}``, and so is the resumed sum
``S_l(k) = Σ_i e^{−iqκ²/2} e^{ik·(p_{l+i} − ·)} = A Bᵀ`` (one complex matrix product per
candidate, by blocks of i: a block starting at i₀ needs only ``|k| ≲ K/√i₀``).  Only the
half plane ``n_x ≥ 0`` is summed (``M'`` real).  ``ĥ_l``, ``r̂_l`` are evaluated once per
distinct ``|k|`` (the lattice's rings ``n_x² + n_y²``) from a Chebyshev fit in ``κ²`` on
``[0, K²]``, whose values at the Chebyshev nodes come from the radial quadrature.

**Error bound** (absolute, per candidate, ``TOL·max|M|`` in all, a quarter each):

* *aliasing* (periodic images): an image lies at least ``L − D`` away, D the largest
  distance along an axis between a planned point and the grid; it adds at most
  ``max|M'|`` times each kernel's mass outside the box ``|z_x|, |z_y| < L − D``:
  ``Σ_n P_n Σ_j 4Φc((T − (n + ½ − j))/√(jq))`` (corrective; its means lie within
  ``n + ½ − j``) plus ``Σ_n P_n Σ_i 4Φc((T − ½)/√((n + i)q))`` (resumed), with ``P_n`` the
  annulus masses; ``L`` is the smallest FFT size meeting the budget (``_tail_bound``).
* *frequency truncation* at ``|k| > K`` (per term of variance ``v`` and mass ``μ``): by
  Cauchy–Schwarz and Parseval ``(1/L²)Σ|M̃'|² = ∫M'²``, at most
  ``‖M'‖₂·μ·((1/L²)Σ_{|k|>K} e^{−vκ²})^{½}``, the lattice sum bounded by the integral
  ``(1/4π²)∫_{u > K − √2h} e^{−vu²}·2π(u + h/√2) du`` (h = 2π/L); ``K`` for the corrective
  and ``K_b`` for each resumed block are the smallest meeting the budget
  (``_lattice_tail``).  No frequency beyond ``N/2`` is dropped silently: ``M̃'`` is the
  exact transform at every lattice point (the DFT is periodic, the sinc is not).
* *radial quadrature*: Gauss–Legendre per annulus piece (the integrand in ρ is entire:
  ``f(ρ)ρ`` times the circle average of the map blurred by ``N(0, vI)``, ``v ≥ q``, which is
  bounded by ``max|M|·e^{β²/2v}`` at imaginary part β).  Trefethen's bound
  ``(64/15)·h·M_ρ·ρ^{−2G}/(ρ² − 1)`` on the Bernstein ellipse ρ of each piece (half-width
  h), times the number of terms that use the piece, picks G (``_gauss_order``).
* *Chebyshev fit* of ``ĥ_l``, ``r̂_l`` in ``κ²`` on ``[0, K²]``: accepted once the last
  quarter of its coefficients is below ``FIT_PLATEAU = 1e-14`` of the largest (they have
  reached the plateau of rounding), else its degree is doubled.  This is a checked, not a
  proven, bound: the tests compare the fit with the quadrature at other κ and the whole
  rule with the engine's polar rules and the oracle.
* *left-out terms*: in the last annulus (``f`` near R) a term whose damping
  ``e^{−jqκ²/2}`` is below ``SKIP = 1e-17`` is not evaluated.

With the default ``TOL = 1e-11`` the fine setting of issue 11 (400×400 cells of 0.2 steps,
q = 0.8, m = 80, 15 candidates) takes N = 704 (L = 141 steps against a map of 80 and a
tail box of 60), K ≈ 9.1 rad/step (206 × 411 lattice points, 10 574 rings), resumed
blocks cut at K/√i₀ down to 1.2 rad/step, G = 6 / 8 / 5 nodes for annulus 0 / the full
annuli / the last one, and a fit of degree 352 in κ²; it agrees with the engine's polar
rule to 2e-11 (``tests/test_localization_fourier.py``).

Anisotropic ``Q`` or ``Σ_c``, and ``Q`` in the path frame, are not handled here (the kernels
are then not radial; angular Fourier harmonics would extend the method).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import fft as sp_fft
from scipy.special import erfc, j0

from robots.model.costmap import CostMap

FloatArray = NDArray[np.float64]
ComplexArray = NDArray[np.complex128]
IntArray = NDArray[np.int64]

#: Total error budget per candidate, relative to ``max|M|`` (see the module docstring).
TOL = 1e-11
#: Largest frequency lattice (half plane) the rule takes on; beyond it (a coarse map with
#: a small q, where the Gaussian damping sets in far beyond the map's band) it raises
#: ``FrequencyBudgetError`` and the caller uses a real-space rule.
MAX_LATTICE_POINTS = 1_500_000
#: Spectra of a map kept on it (one per FFT size).
_SPECTRA_KEPT = 4
#: Relative size below which a damped last-annulus term is left out of ĥ.
SKIP = 1e-17
#: A Chebyshev fit is accepted once its last quarter of coefficients is below this fraction
#: of its largest (the plateau of rounding).
FIT_PLATEAU = 1e-14


class FrequencyBudgetError(RuntimeError):
    """The rule would need more than ``MAX_LATTICE_POINTS`` frequencies."""


# --- the map's spectrum ----------------------------------------------------------------------


def map_spectrum(cmap: CostMap, n: int) -> ComplexArray:
    """``F[n_y, n_x] = Σ M'[iy, ix]·e^{−2πi(n_y iy + n_x ix)/n}``: the DFT of ``M' = M − c``
    zero-padded to n×n, kept on the map object (``n`` × ``n`` complex, one FFT per size)."""
    cache: dict[int, ComplexArray] = cmap.__dict__.setdefault("_fourier_spectra", {})
    if n not in cache:
        if len(cache) >= _SPECTRA_KEPT:
            cache.pop(next(iter(cache)))
        values = cmap.values - cmap.outside_cost
        cache[n] = np.asarray(sp_fft.fft2(values, s=(n, n)), dtype=np.complex128)
    return cache[n]


def _sinc(t: FloatArray) -> FloatArray:
    return np.asarray(np.sinc(t / np.pi), dtype=np.float64)


# --- outer density -----------------------------------------------------------------------------


@dataclass(frozen=True)
class _Outer:
    """One candidate's radial density and its annulus pieces."""

    step: int
    var: float  # σ_l²
    radius: float  # where the integral ends, min(R, ⌊R⌋ + ½)
    n_max: int  # last annulus
    masses: FloatArray  # P_n, n = 0…n_max

    @classmethod
    def of(cls, step: int, var: float, radius: float) -> _Outer:
        """Annuli n = 0…⌊R⌋, annulus n covering ``[n − ½, n + ½) ∩ [0, R)`` as the engine's
        other rules (``localization_quadrature.outer_density``) have them: the integral
        ends at ``min(R, ⌊R⌋ + ½)``."""
        n_max = math.floor(radius)
        top = min(radius, n_max + 0.5)
        lo = np.maximum(np.arange(n_max + 1) - 0.5, 0.0)
        hi = np.minimum(np.arange(n_max + 1) + 0.5, top)
        masses = np.exp(-0.5 * lo**2 / var) - np.exp(-0.5 * hi**2 / var)
        return cls(step, var, top, n_max, masses)

    def density(self, rho: FloatArray) -> FloatArray:
        """``2π·f(ρ)·ρ``: the radial density times the Jacobian, θ integrated."""
        return np.asarray(np.exp(-0.5 * rho * rho / self.var) / self.var * rho)


# --- radial quadrature -------------------------------------------------------------------------


@functools.lru_cache(maxsize=64)
def _gl(order: int) -> tuple[FloatArray, FloatArray]:
    x, w = np.polynomial.legendre.leggauss(order)
    return np.asarray(x), np.asarray(w)


_ELLIPSES = np.array([1.5, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0, 16.0, 24.0])


def _panel_order(centre: FloatArray, half: FloatArray, var: float, q: float, budget: float) -> int:
    """Smallest Gauss–Legendre order G ≥ 2 for which Trefethen's bound
    ``(64/15)·h·M·ρ^{−2G}/(ρ² − 1)`` on ``∫ f(ρ)ρ·A(ρ) dρ`` over each piece ``centre ± half``
    is below ``budget`` (per unit ``max|M|``) for every piece, with ``|A| ≤ 2π·e^{β²/2q}`` at
    imaginary part β and the best ellipse ρ from ``_ELLIPSES``."""
    r = _ELLIPSES[:, None]
    c = np.abs(np.asarray(centre, dtype=np.float64))[None, :]
    hw = np.asarray(half, dtype=np.float64)[None, :]
    b = hw * (r - 1 / r) / 2
    a = hw * (r + 1 / r) / 2
    near = np.maximum(c - a, 0.0)
    log_m = (
        b * b / (2 * q) + np.log(c + a) - np.log(var) - (near * near - b * b) / (2 * var)
    ) + np.log(2 * np.pi)
    log_base = np.log(64 / 15 * hw) + log_m - np.log(r * r - 1)
    orders = np.ceil((log_base - math.log(budget)) / (2 * np.log(r)))
    return int(np.clip(orders.min(axis=0), 2, 64).max())


def _gauss_order(outer: _Outer, q: float, uses: float, budget: float) -> tuple[int, int, int]:
    """Gauss–Legendre orders for (annulus 0, full annuli, the last annulus): each piece's
    bound times the ``uses`` terms that integrate it, summed over the pieces, below
    ``budget`` (per unit ``max|M|``)."""
    per_piece = budget / (uses * (outer.n_max + 1))
    first = min(0.25, outer.radius / 2)
    g0 = _panel_order(np.array([first]), np.array([first]), outer.var, q, per_piece)
    ns = np.arange(1, outer.n_max, dtype=np.float64)
    full = _panel_order(ns, np.full(len(ns), 0.5), outer.var, q, per_piece) if len(ns) else 2
    last_lo = max(outer.n_max - 0.5, 0.0)
    g_last = _panel_order(
        np.array([(last_lo + outer.radius) / 2]),
        np.array([(outer.radius - last_lo) / 2]),
        outer.var,
        q,
        per_piece,
    )
    return g0, full, g_last


@dataclass(frozen=True)
class _Pieces:
    """Nodes ρ and weights (``2π·f(ρ)ρ`` included) of each annulus piece of one
    candidate: annulus 0 (``rho0``), full annuli 1…n_max−1 (``eta`` offsets from n, shared),
    and the last annulus ``n_max`` (``rho_last``), whichever exist."""

    rho0: FloatArray
    w0: FloatArray
    eta: FloatArray  # offsets of full annuli, (G,)
    w_full: FloatArray  # (n_max + 1, G): row n the weights of annulus n (0 where not full)
    rho_last: FloatArray
    w_last: FloatArray


def _pieces(outer: _Outer, orders: tuple[int, int, int]) -> _Pieces:
    g0, gf, gl = orders
    n_max = outer.n_max
    x0, w0 = _gl(g0)
    x, w = _gl(gf)
    eta = 0.5 * x
    w_full = np.zeros((n_max + 1, gf))
    ns = np.arange(1, n_max)
    if len(ns):
        w_full[ns] = 0.5 * w * outer.density(ns[:, None] + eta)
    if n_max == 0:
        top = outer.radius
        rho0 = 0.5 * top * (x0 + 1)
        return _Pieces(
            rho0, 0.5 * top * w0 * outer.density(rho0), eta, w_full, np.zeros(0), np.zeros(0)
        )
    rho0 = 0.25 * (x0 + 1)
    xl, wl = _gl(gl)
    lo = n_max - 0.5
    half = 0.5 * (outer.radius - lo)
    rho_last = lo + half * (xl + 1)
    return _Pieces(
        rho0,
        0.25 * w0 * outer.density(rho0),
        eta,
        w_full,
        rho_last,
        half * wl * outer.density(rho_last),
    )


def _radial_values(
    outer: _Outer, pieces: _Pieces, q: float, kappa: FloatArray, j_full: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """``(ĥ_l(κ), r̂_l(κ))`` at the given κ (C,) by the radial quadrature.

    ``j_full[c, k, g] = J₀(κ_c·(k + η_g))`` for k = 0…(at least n_max − 1), shared by every
    candidate with the same full-annulus nodes."""
    n_max = outer.n_max
    k2 = kappa * kappa
    expo = np.exp(-0.5 * q * k2[:, None] * np.arange(n_max + 1))  # E[c, i] = e^{−iqκ²/2}
    # resumed kernel: Σ_n e^{−nqκ²/2} Σ_g w_ng J₀(κ(ρ − n))
    r_hat = j0(np.outer(kappa, pieces.rho0)) @ pieces.w0
    if n_max >= 1:
        r_hat = r_hat + np.einsum("cn,ng,cg->c", expo, pieces.w_full, j_full[:, 0, :])
        r_hat = r_hat + expo[:, n_max] * (
            j0(np.outer(kappa, pieces.rho_last - n_max)) @ pieces.w_last
        )
    # corrective kernel: Σ_n Σ_{j=1..n} e^{−jqκ²/2} Σ_g w_ng J₀(κ(n − j + η)):
    # with k = n − j, Σ_k Σ_g J₀(κ(k + η_g))·Y[c, k, g], Y = Σ_{i ≥ 1} E[c, i]·w[k + i, g].
    h_hat = np.zeros_like(kappa)
    if n_max >= 2:
        g = pieces.w_full.shape[1]
        idx = np.arange(n_max)[:, None] + np.arange(1, n_max + 1)[None, :]  # (k, i) → k + i
        hank = np.where((idx <= n_max)[..., None], pieces.w_full[np.minimum(idx, n_max)], 0.0)
        y = expo[:, 1:] @ hank.transpose(1, 0, 2).reshape(n_max, n_max * g)  # (C, k·g)
        h_hat = np.einsum("ckg,ckg->c", j_full[:, :n_max, :], y.reshape(-1, n_max, g))
    if n_max >= 1:
        # the last annulus n_max: j = 1…n_max, k = n_max − j
        # (its weight is f near R: terms whose factor e^{−jqκ²/2}·Σ|w| is below SKIP·Σ|w|
        # are left out, which bounds what they could add.)
        ks = np.arange(n_max)
        damp = expo[:, n_max - ks]  # (C, k)
        keep = damp > SKIP
        t = ks[:, None] + (pieces.rho_last - n_max)[None, :]  # (k, g)
        ci, ki = np.nonzero(keep)
        jl = j0(kappa[ci, None] * t[ki])  # (kept, g)
        contrib = damp[ci, ki] * (jl @ pieces.w_last)
        h_hat = h_hat + np.bincount(ci, weights=contrib, minlength=len(kappa))
    return h_hat, r_hat


# --- frequency and period choices ------------------------------------------------------------


def _phic(x: FloatArray) -> FloatArray:
    """Upper normal tail Φc(x) (1 for x ≤ 0 would do; kept exact)."""
    return np.asarray(0.5 * erfc(x / math.sqrt(2.0)))


def _tail_bound(outer: _Outer, q: float, m_after: int, t: float) -> float:
    """Mass of all of one candidate's kernels outside the box ``|z_x|, |z_y| < t``."""
    n = np.arange(outer.n_max + 1)
    total = 0.0
    if outer.n_max >= 1:
        nn, jj = np.meshgrid(n[1:], np.arange(1, outer.n_max + 1), indexing="ij")
        valid = jj <= nn
        reach = nn + 0.5 - jj
        out = np.minimum(1.0, 4 * _phic((t - reach) / np.sqrt(jj * q)))
        total += float((outer.masses[1:, None] * np.where(valid, out, 0.0)).sum())
    if m_after:
        ii = np.arange(1, m_after + 1)
        out = np.minimum(1.0, 4 * _phic((t - 0.5) / np.sqrt((n[:, None] + ii[None, :]) * q)))
        total += float((outer.masses[:, None] * out).sum())
    return total


def _lattice_tail(v: float, k: float, h: float) -> float:
    """A bound on ``(1/L²) Σ_{|k'| > k} e^{−v|k'|²}`` over the lattice of spacing h = 2π/L."""
    kp = max(k - math.sqrt(2) * h, 0.0)
    first = math.exp(-v * kp * kp) / (2 * v)
    second = (h / math.sqrt(2)) * math.sqrt(math.pi / v) / 2 * math.erfc(math.sqrt(v) * kp)
    return (first + second) / (2 * math.pi)


def _cutoff(v: float, mass_weight: float, norm2: float, h: float, budget: float) -> float:
    """Smallest K (rad/step) with ``norm2·mass_weight·√lattice_tail(v, K) ≤ budget``."""
    k = math.sqrt(max(2 * math.log(max(norm2 * mass_weight / budget, 2.0)), 1.0) / v)
    while norm2 * mass_weight * math.sqrt(_lattice_tail(v, k, h)) > budget:
        k *= 1.05
    return k


def _chebyshev_matrix(x: FloatArray, degree: int) -> FloatArray:
    """``T_d(x)`` for d < degree, (degree, len(x)), by the three-term recurrence."""
    out = np.empty((degree, len(x)))
    out[0] = 1.0
    if degree > 1:
        out[1] = x
    two_x = 2 * x
    for d in range(2, degree):
        np.multiply(two_x, out[d - 1], out=out[d])
        out[d] -= out[d - 2]
    return out


# --- the rule ----------------------------------------------------------------------------------


def expected_after(
    cmap: CostMap,
    points: FloatArray,
    q: float,
    steps: Sequence[int],
    variances: Sequence[float],
    radii: Sequence[float],
    tol: float = TOL,
) -> FloatArray:
    """``E_{x_l}[G(x_l)]`` of §6 — the expected cost of the corrective path and of the resumed
    plan — per candidate step ``l`` in ``steps``, for ``x_l ~ N(p_l, σ_l²·I)`` truncated at
    ``ρ < R_l`` and per-step noise ``q·I``, everything in step units.

    Parameters
    ----------
    cmap : the cost map in step units.
    points : (m + 1, 2) planned points ``p_k`` in step units.
    q : per-step variance (step²), > 0.
    steps : candidate steps ``0 < l < m``.
    variances : ``σ_l²`` (step²) per candidate, > 0.
    radii : truncation radius ``R_l`` (steps) of the outer integral per candidate.
    tol : total error bound per candidate, relative to ``max|M|``.
    """
    pts = np.asarray(points, dtype=np.float64)
    m = len(pts) - 1
    if not q > 0:
        raise ValueError(f"per-step variance must be positive, got {q!r}")
    if any(not v > 0 for v in variances) or any(not r > 0 for r in radii):
        raise ValueError("every candidate needs a positive variance σ_l² and radius R_l")
    outers = [
        _Outer.of(int(l), float(v), float(r))
        for l, v, r in zip(steps, variances, radii, strict=True)
    ]
    if not outers:
        return np.zeros(0)
    c_out = cmap.outside_cost
    scale = max(float(np.abs(cmap.values).max()), abs(c_out), 1e-300)
    budget = 0.25 * tol * scale
    m_prime = cmap.values - c_out
    max_mp = float(np.abs(m_prime).max())
    r = cmap.resolution
    norm2 = math.sqrt(float((m_prime * m_prime).sum()) * r * r)

    # Period L: images beyond L − D carry less than the aliasing budget.
    first = min(o.step for o in outers)
    used = pts[first:]
    ny, nx = cmap.shape
    ox, oy = cmap.origin
    d_ext = max(
        used[:, 0].max() - ox,
        ox + nx * r - used[:, 0].min(),
        used[:, 1].max() - oy,
        oy + ny * r - used[:, 1].min(),
        max(nx, ny) * r,
    )
    t = 1.0
    if max_mp > 0:
        while any(max_mp * _tail_bound(o, q, m - o.step, t) > budget for o in outers):
            t *= 1.1
    n_fft = sp_fft.next_fast_len(math.ceil((d_ext + t) / r))
    big_l = n_fft * r
    h = 2 * math.pi / big_l

    # Frequency cut-offs: corrective terms (and the rings of ĥ, r̂) at K, resumed blocks at K_b.
    n_corr = max(o.n_max for o in outers)
    mass_corr = max(float(np.sum(o.masses[1:] * np.arange(1, o.n_max + 1))) for o in outers)
    m_after_max = max(m - o.step for o in outers)
    blocks: list[tuple[int, int]] = []
    i0 = 1
    while i0 <= m_after_max:
        blocks.append((i0, min(2 * i0, m_after_max + 1)))
        i0 *= 2
    per_block = budget / (2 * max(len(blocks), 1))
    k_corr = _cutoff(q, mass_corr, norm2, h, budget / 2) if n_corr >= 1 else 0.0
    k_blocks = [_cutoff(b0 * q, b1 - b0, norm2, h, per_block) for b0, b1 in blocks]
    k_max = max([k_corr, *k_blocks])
    n_k = math.ceil(k_max / h)
    if (n_k + 1) * (2 * n_k + 1) > MAX_LATTICE_POINTS:
        raise FrequencyBudgetError(
            f"{(n_k + 1) * (2 * n_k + 1)} frequencies needed (cut-off {k_max:.3g} rad/step)"
        )

    # Lattice half-disc n_x ≥ 0, |n| ≤ n_k; rings by n_x² + n_y².
    nxs = np.arange(n_k + 1)
    nys = np.arange(-n_k, n_k + 1)
    s2 = nxs[None, :] ** 2 + nys[:, None] ** 2  # (ny, nx)
    inside = s2 <= n_k * n_k
    iy_in, ix_in = np.nonzero(inside)
    ring_vals, ring_of = np.unique(s2[iy_in, ix_in], return_inverse=True)
    kappa_ring = h * np.sqrt(ring_vals.astype(np.float64))
    spectrum = map_spectrum(cmap, n_fft)
    kx = h * nxs
    ky = h * nys
    d_x = r * r * _sinc(kx * r / 2)
    d_y = _sinc(ky * r / 2)
    fx = nxs % n_fft
    fy = nys % n_fft
    lat = spectrum[np.ix_(fy, fx)] * (d_y[:, None] * d_x[None, :])
    lat[:, 1:] *= 2.0  # the half plane stands for both halves
    lat[~inside] = 0.0
    centre = np.array([ox + r / 2, oy + r / 2])

    # Radial quadrature per candidate.
    uses = float(max(n_corr, 1) + m_after_max)
    orders = [_gauss_order(o, q, uses, budget / scale) for o in outers]
    g_full = max(o[1] for o in orders)
    pieces = [_pieces(o, (g0, g_full, gl)) for o, (g0, _, gl) in zip(outers, orders, strict=True)]
    eta = pieces[0].eta

    # Chebyshev fit in x = 2κ²/K² − 1 of ĥ, r̂ per candidate, at one degree for all (from
    # the oscillation of J₀(κρ) over ρ ≲ 4σ_l, so the J₀ table is shared), doubled for a
    # candidate whose coefficients have not reached their plateau.
    k_top = h * n_k if n_k > 0 else 1.0
    x_ring = 2 * (kappa_ring / k_top) ** 2 - 1
    j_tables: dict[int, tuple[FloatArray, FloatArray]] = {}

    def nodes(degree: int) -> tuple[FloatArray, FloatArray]:
        if degree not in j_tables:
            xc = np.cos(np.pi * (np.arange(degree) + 0.5) / degree)
            kc = k_top * np.sqrt((xc + 1) / 2)
            span = np.arange(max(n_corr, 1))[:, None] + eta
            j_tables[degree] = kc, np.asarray(j0(kc[:, None, None] * span[None]))
        return j_tables[degree]

    start = 32 * math.ceil((4 * k_top * math.sqrt(max(o.var for o in outers)) + 64) / 32)
    coefs: list[FloatArray] = []
    for o, p in zip(outers, pieces, strict=True):
        degree = start
        while True:
            kc, table = nodes(degree)
            vals = np.stack(_radial_values(o, p, q, kc, table), axis=1)
            coef = sp_fft.dct(vals, type=2, axis=0) / degree
            coef[0] /= 2
            tail = np.abs(coef[(3 * degree) // 4 :]).max(axis=0)
            if (tail <= FIT_PLATEAU * np.abs(coef).max(axis=0)).all() or degree >= 4096:
                break
            degree *= 2
        coefs.append(coef)
    degree = max(len(c) for c in coefs)
    cheb = _chebyshev_matrix(x_ring, degree)  # (D, rings)

    # Per candidate: ring sums of Re(M̃'·e^{ik·(p_l − centre)}) and Re(M̃'·S_l), on the
    # dense half-plane square (points off the disc are zero in ``lat`` and go to a spare ring).
    n_rings = len(ring_vals)
    ring_2d = np.full(s2.shape, n_rings, dtype=np.int64)
    ring_2d[iy_in, ix_in] = ring_of
    ring_flat = ring_2d.ravel()
    rings = np.zeros((n_rings + 1, 2 * len(outers)))
    for c, o in enumerate(outers):
        p_l = pts[o.step] - centre
        ex = np.exp(1j * kx * p_l[0])
        ey = np.exp(1j * ky * p_l[1])
        term_h = (lat * np.multiply.outer(ey, ex)).real
        s_mat = np.zeros(s2.shape, dtype=np.complex128)
        m_after = m - o.step
        for (b0, b1), kb in zip(blocks, k_blocks, strict=True):
            if b0 > m_after:
                break
            b1 = min(b1, m_after + 1)
            nb = min(math.ceil(kb / h), n_k)
            ii = np.arange(b0, b1)
            y = pts[o.step + ii] - centre
            kxb = kx[: nb + 1]
            kyb = ky[n_k - nb : n_k + nb + 1]
            a = np.exp(-0.5 * q * np.outer(kxb * kxb, ii) + 1j * np.outer(kxb, y[:, 0]))
            b = np.exp(-0.5 * q * np.outer(kyb * kyb, ii) + 1j * np.outer(kyb, y[:, 1]))
            s_mat[n_k - nb : n_k + nb + 1, : nb + 1] += b @ a.T
        term_r = (lat * s_mat).real
        rings[:, 2 * c] = np.bincount(ring_flat, weights=term_h.ravel(), minlength=n_rings + 1)
        rings[:, 2 * c + 1] = np.bincount(ring_flat, weights=term_r.ravel(), minlength=n_rings + 1)
    rings = rings[:n_rings]
    coef_all = np.zeros((degree, 2 * len(outers)))
    for c, coef in enumerate(coefs):
        coef_all[: len(coef), 2 * c : 2 * c + 2] = coef
    projected = cheb @ rings  # (D, 2C): one product for every candidate
    spectral = np.einsum("dc,dc->c", coef_all, projected) / (big_l * big_l)
    out = np.empty(len(outers))
    zero = np.zeros(1)
    j_zero = np.ones((1, max(n_corr, 1), len(eta)))
    for c, (o, p) in enumerate(zip(outers, pieces, strict=True)):
        h0, r0 = _radial_values(o, p, q, zero, j_zero)
        constant = c_out * (h0[0] + (m - o.step) * r0[0])
        out[c] = constant + spectral[2 * c] + spectral[2 * c + 1]
    return out
