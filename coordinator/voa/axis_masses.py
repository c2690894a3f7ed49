"""Per-axis cell masses of many 1-D normals over the cells of one grid axis (spec §7).

A diagonal Gaussian's mass in cell (ix, iy) is the product of two 1-D masses, each a
difference of the normal CDF at the cell's edges.  The CDF (``scipy.special.ndtr``, ~15 ns
per value) is the dominant cost of the separable expected costs, so this module evaluates
as few of them as the accuracy allows:

* only the edges within ``reach`` standard deviations of the mean (and inside the grid:
  off-grid cells carry ``M' = 0``) are evaluated; every other cell's mass is below
  ``Φ(−reach)`` and is taken as zero;
* requests with the same normalised mean and standard deviation (the same row) are
  evaluated once — e.g. both axes of a Gaussian on the diagonal of a square grid, or the
  constant coordinate of the steps of an axis-aligned path.

The evaluated edges of all rows are laid out flat (ragged), so one ``ndtr`` call serves
every row, whatever its window width.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray
from scipy.special import ndtr

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


def axis_masses(t: FloatArray, s: FloatArray, n: IntArray, width: int, reach: float) -> FloatArray:
    """Cell masses (G, width) of N(t_g, s_g²) over the unit cells [i, i + 1), i < n_g, of
    axis g (in cell units: mean and s.d. already divided by the resolution, origin
    subtracted); cells i ≥ n_g (up to ``width``) get zero.  ``s = 0`` is a point mass in
    the cell holding t (a mean on an edge belongs to the cell above it).  Rows whose mass
    reaches more than ``reach`` s.d. from the mean are cut there."""
    g = len(t)
    if g == 0:
        return np.zeros((0, width))
    # Edge indices lo … hi (inclusive) of the evaluated window, inside [0, n].
    lo = np.clip(np.floor(t - reach * s), 0, n).astype(np.int64)
    hi = np.clip(np.floor(t + reach * s) + 1, 0, n).astype(np.int64)
    counts = hi - lo + 1
    total = int(counts.sum())
    if 2 * total >= g * (width + 1):
        return _rectangular_masses(t, s, n, width)
    ends = np.cumsum(counts)
    # (In place where it can be: in relocation-sized batches these arrays are a few hundred
    # kB each, and every fresh one costs page faults.)
    # Edge index of every flat entry: lo of its row plus its position within the row.
    edge = np.repeat(lo - (ends - counts), counts)
    edge += np.arange(total)
    diff = np.repeat(t, counts)
    np.subtract(edge, diff, out=diff)  # edge − t
    point = s == 0
    if point.any():
        inv = np.where(point, 0.0, 1.0 / np.where(point, 1.0, s))
        at_point = np.repeat(point, counts)
        above = diff[at_point] > 0
        diff *= np.repeat(inv, counts)
        cdf = ndtr(diff, out=diff)
        cdf[at_point] = above
    else:
        diff *= np.repeat(1.0 / s, counts)
        cdf = ndtr(diff, out=diff)
    # The mass of cell ``edge`` is the next entry's CDF minus this one's, except at the
    # last edge of a row (its "cell" is the next row's first edge): those go to a spare slot.
    target = np.repeat(np.arange(0, g * width, width), counts)
    target += edge
    target[ends - 1] = g * width
    flat = np.zeros(g * width + 1)
    flat[target[:-1]] = cdf[1:] - cdf[:-1]
    return flat[:-1].reshape(g, width)


def _rectangular_masses(t: FloatArray, s: FloatArray, n: IntArray, width: int) -> FloatArray:
    """``axis_masses`` with every edge of every row evaluated: cheaper than the ragged
    layout when the windows cover most of the axis (short axes, wide Gaussians)."""
    diff = np.arange(width + 1, dtype=np.float64) - t[:, None]
    point = s == 0
    if point.any():
        inv = np.where(point, 0.0, 1.0 / np.where(point, 1.0, s))
        above = diff[point] > 0
        diff *= inv[:, None]
        cdf = ndtr(diff, out=diff)
        cdf[point] = above
    else:
        # (in place: in relocation-sized batches each pass over these rows costs ~1 ms)
        diff *= (1.0 / s)[:, None]
        cdf = ndtr(diff, out=diff)
    masses = np.subtract(cdf[:, 1:], cdf[:, :-1])
    if (n < width).any():
        masses[np.arange(width) >= n[:, None]] = 0.0
    return masses


def shared_axis_masses(
    t: FloatArray, s: FloatArray, n: IntArray, width: int, reach: float
) -> FloatArray:
    """``axis_masses`` with every distinct row (t, s, n) evaluated once."""
    if len(t) < 2:
        return axis_masses(t, s, n, width, reach)
    # One complex key per row (a 1-D unique is far cheaper than a row-wise one); rows of
    # different lengths n are kept apart by a shift of the mean no real mean can reach.
    shift = (n - n.min()).astype(np.float64) * (4.0 * float(np.abs(t).max()) + 8.0 * width)
    first, inverse = np.unique(t + shift + 1j * s, return_index=True, return_inverse=True)[1:]
    if len(first) == len(t):
        return axis_masses(t, s, n, width, reach)
    return axis_masses(t[first], s[first], n[first], width, reach)[inverse.ravel()]


#: ``shared_rows_of_one_sd`` expands around references at most this many s.d. from a mean.
TAYLOR_REACH = 0.5


def shared_rows_of_one_sd(t: FloatArray, s: float, h: int) -> FloatArray:
    """Cell masses (G, 2h + 1) of N(t_g, s²) — one s.d. for all rows, in cell units — over
    the cells ``floor(t_g) − h … floor(t_g) + h`` (which must hold ±``reach``·s around t_g),
    without a CDF per row.

    A row depends on the mean only through its fraction f = t − floor(t) ∈ [0, 1).  Around
    a few reference fractions f_q (spaced so that |f − f_q| ≤ ``TAYLOR_REACH``·s) the CDF at
    the edges k is expanded in the shift τ = f − f_q (probabilists' Hermite polynomials He):
    ``Φ((k − f_q − τ)/s) = Φ(z_k) − φ(z_k)·Σ_{m≥1} (τ/s)^m/m!·He_{m−1}(z_k)``; the
    remainder after M terms is below ``(τ/s)^M/√(M!)`` (|He_{m−1}·φ| ≤ √((m−1)!)), taken
    ≤ 1e-17.  So each reference costs 2h + 2 CDFs and densities, and each row one matrix
    product of M terms — the same masses as direct CDF differences to ~1e-16."""
    g = len(t)
    n_ref = max(1, math.ceil(1.0 / (2 * TAYLOR_REACH * s)))
    reach = 1.0 / (2 * n_ref * s)
    terms = taylor_terms(reach)
    frac = t - np.floor(t)
    which = np.minimum((frac * n_ref).astype(np.int64), n_ref - 1)
    k = np.arange(-h, h + 2, dtype=np.float64)  # edges relative to floor(t)
    factorial = np.cumprod(np.arange(1.0, terms + 1))
    out = np.empty((g, 2 * h + 1)) if n_ref > 1 else None
    for q in range(n_ref):
        f_ref = (q + 0.5) / n_ref
        z = (k - f_ref) / s
        phi = np.exp(-0.5 * z * z) / math.sqrt(2 * math.pi)
        # Rows of the expansion's coefficients: the reference masses, then −ΔφHe_{m−1}/m!
        # (Δ: difference over consecutive edges), so that a row is one product with the
        # powers (1, τ/s, (τ/s)², …).
        coef = np.empty((terms + 1, z.size))
        coef[0] = ndtr(z)
        coef[1:] = hermite_series(z, phi, terms) * (-1.0 / factorial)[:, None]
        coef = np.diff(coef, axis=1)
        if out is None:
            return np.asarray(np.vander((frac - f_ref) / s, terms + 1, increasing=True) @ coef)
        sel = np.flatnonzero(which == q)
        if len(sel):
            out[sel] = np.vander((frac[sel] - f_ref) / s, terms + 1, increasing=True) @ coef
    assert out is not None
    return out


def taylor_terms(reach: float) -> int:
    """Terms M of a CDF's Taylor expansion in its mean, for shifts within ``reach`` s.d., that
    leave a remainder below 1e-17: ``reach^M / √(M!) ≤ 1e-17`` (|He_{M−1}(z)·φ(z)| ≤
    √((M−1)!)); used here and by ``gaussian_cost``."""
    m = 1
    while m < 80 and m * math.log(max(reach, 1e-300)) - 0.5 * math.lgamma(m + 1) > -39.1:
        m += 1  # e^−39.1 ≈ 1e-17
    return m


def hermite_series(z: FloatArray, phi: FloatArray, terms: int) -> FloatArray:
    """``φ(z)·He_{m−1}(z)`` for m = 1…``terms`` (``phi`` = φ(z)), shape (terms, *z.shape):
    the derivatives of Φ in its mean, by the probabilists' Hermite recurrence
    He_m = z·He_{m−1} − (m − 1)·He_{m−2}."""
    series = np.empty((terms, *z.shape))
    he_prev, he = np.zeros_like(z), np.ones_like(z)  # He_{−1} := 0, He_0 = 1
    for m in range(1, terms + 1):
        np.multiply(he, phi, out=series[m - 1])
        he_prev, he = he, z * he - (m - 1) * he_prev
    return series
