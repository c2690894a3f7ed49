"""Exact expected cost of Gaussians over a cost map (spec voa-model.md §7).

``E M(N(μ, Σ))`` is the Gaussian integrated over every cell, plus the mass off the grid
times the outside cost.  Writing ``M' = M − outside_cost`` it is
``outside_cost + Σ_cells M'[cell]·P(cell)``, so the mass beyond the grid needs no term.

Methods, chosen per Gaussian:

* **separable** (diagonal Σ, including zero variances): per axis the cell masses are
  differences of the normal CDF at the cell edges (a zero variance is a step).  Only a
  window of ±``WINDOW_SIGMAS`` standard deviations is summed; the neglected mass is at most
  ``4·Φ(−8.5) ≈ 4e-17`` of ``max|M'|``.
* **conditional** (full-rank correlated Σ): ``P(cell) = ∫ φ_x(x)·[Φ((y₁−m(x))/s) −
  Φ((y₀−m(x))/s)] dx`` with the conditional mean ``m(x)`` and std ``s``; the x integral
  is composite Gauss–Legendre on sub-intervals no wider than half the smallest length
  scale of the integrand, with extra breakpoints graded around every place where the
  conditional mean crosses a row edge.  Tested against Genz's bivariate-normal algorithm
  (scipy) to 1e-11 relative; see ``FULL_COV_RTOL``.
* **line** (rank-one Σ): the Gaussian lives on a line; its mass is split exactly at
  every crossing of a cell edge.
* **point** (Σ = 0): a lookup.

No sampling anywhere.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.special import ndtr

from coordinator.costmap import CostMap

FloatArray = NDArray[np.float64]

#: Half-width of the summation window in standard deviations (Φ(−8.5) ≈ 9.5e-18).
WINDOW_SIGMAS = 8.5
#: Documented accuracy of the full-covariance method, relative to ``max|M'|``.
FULL_COV_RTOL = 1e-11
#: ``|Σxy| ≤ DIAGONAL_RHO·√(Σxx Σyy)`` counts as diagonal (the effect is below 1e-14).
DIAGONAL_RHO = 1e-14
#: ``det Σ ≤ RANK_ONE_DET·Σxx Σyy`` counts as rank one (conditional s.d. below 1e-6 σ):
#: well above the rounding of ``det`` for an exactly rank-one matrix (~1e-16·Σxx Σyy).
RANK_ONE_DET = 1e-12
#: Largest gathered window (elements) per batch, to bound memory.
_CHUNK_ELEMENTS = 1 << 22
_GL_NODES, _GL_WEIGHTS = np.polynomial.legendre.leggauss(12)


def expected_costs(cmap: CostMap, means: ArrayLike, covs: ArrayLike) -> FloatArray:
    """``E M(N(μ_g, Σ_g))`` for means (G, 2) and covariances (G, 2, 2) → (G,)."""
    mu = np.asarray(means, dtype=np.float64).reshape(-1, 2)
    cov = np.asarray(covs, dtype=np.float64).reshape(-1, 2, 2)
    if len(mu) != len(cov):
        raise ValueError(f"{len(mu)} means but {len(cov)} covariances")
    out = np.empty(len(mu))
    a, b, c = cov[:, 0, 0], cov[:, 0, 1], cov[:, 1, 1]
    diag = np.abs(b) <= DIAGONAL_RHO * np.sqrt(a * c)
    if diag.any():
        out[diag] = _separable(cmap, mu[diag], np.sqrt(a[diag]), np.sqrt(c[diag]))
    for g in np.flatnonzero(~diag):
        det = a[g] * c[g] - b[g] ** 2
        if det <= RANK_ONE_DET * a[g] * c[g]:
            out[g] = _line(cmap, mu[g], cov[g])
        else:
            out[g] = _conditional(cmap, mu[g], a[g], b[g], c[g])
    return out


def expected_cost(cmap: CostMap, mean: ArrayLike, cov: ArrayLike) -> float:
    """``E M(N(μ, Σ))`` for one Gaussian."""
    return float(expected_costs(cmap, np.asarray(mean)[None], np.asarray(cov)[None])[0])


def diagonal_expected_costs(
    cmap: CostMap, means: ArrayLike, sx: ArrayLike, sy: ArrayLike
) -> FloatArray:
    """``E M(N(μ_g, diag(sx_g², sy_g²)))`` for means (G, 2) and per-axis s.d. (G,) → (G,)."""
    mu = np.asarray(means, dtype=np.float64).reshape(-1, 2)
    return _separable(
        cmap, mu, np.asarray(sx, dtype=np.float64).ravel(), np.asarray(sy, dtype=np.float64).ravel()
    )


def _edge_cdf(edges: FloatArray, mu: FloatArray, sigma: FloatArray) -> FloatArray:
    """``P(X < edge)`` for X ~ N(mu, sigma²) row-wise; sigma = 0 is a point mass."""
    mu, sigma = mu[:, None], sigma[:, None]
    safe = np.where(sigma > 0, sigma, 1.0)
    return np.where(sigma > 0, ndtr((edges - mu) / safe), (mu < edges).astype(np.float64))


def _separable(cmap: CostMap, mu: FloatArray, sx: FloatArray, sy: FloatArray) -> FloatArray:
    """Diagonal Gaussians: windowed sums of per-axis cell masses against ``M'``."""
    r = cmap.resolution
    ny, nx = cmap.shape
    # Window of 2h + 1 cells around the cell holding μ: h·r ≥ WINDOW_SIGMAS·σ + r.
    wx = 2 * (np.ceil(WINDOW_SIGMAS * sx / r).astype(np.int64) + 1) + 1
    wy = 2 * (np.ceil(WINDOW_SIGMAS * sy / r).astype(np.int64) + 1) + 1
    # Windows wider than the grid go through one dense product over the whole grid;
    # the rest are gathered in batches of one exact window shape (no padding to powers
    # of two: the gathered cells are the cost).
    dense = (wx >= nx) | (wy >= ny)
    result = np.empty(len(mu))
    if dense.any():
        result[dense] = _separable_dense(cmap, mu[dense], sx[dense], sy[dense])
    rest = np.flatnonzero(~dense)
    if len(rest) == 0:
        return result
    keys = wx[rest] * (ny + nx + 2) + wy[rest]
    order = rest[np.argsort(keys, kind="stable")]
    bounds = np.flatnonzero(np.diff(np.sort(keys))) + 1
    for group in np.split(order, bounds):
        kx, ky = int(wx[group[0]]), int(wy[group[0]])
        step = max(1, _CHUNK_ELEMENTS // (kx * ky))
        for s in range(0, len(group), step):
            sel = group[s : s + step]
            result[sel] = _separable_window(cmap, mu[sel], sx[sel], sy[sel], kx, ky)
    return result


def _separable_dense(cmap: CostMap, mu: FloatArray, sx: FloatArray, sy: FloatArray) -> FloatArray:
    ax = np.diff(_edge_cdf(cmap.x_edges(), mu[:, 0], sx), axis=1)
    ay = np.diff(_edge_cdf(cmap.y_edges(), mu[:, 1], sy), axis=1)
    mprime = cmap.values - cmap.outside_cost
    return cmap.outside_cost + np.einsum("gx,gx->g", ay @ mprime, ax)


def _padded(cmap: CostMap, pad: int) -> FloatArray:
    """``M' = M − outside`` with a zero border of ``pad`` cells: off-grid cells cost nothing."""
    cache = cmap.__dict__.setdefault("_padded_cache", {})
    if pad not in cache:
        cache[pad] = np.pad(cmap.values - cmap.outside_cost, pad)
    return cache[pad]


def _separable_window(
    cmap: CostMap, mu: FloatArray, sx: FloatArray, sy: FloatArray, wx: int, wy: int
) -> FloatArray:
    r = cmap.resolution
    ny, nx = cmap.shape
    ox, oy = cmap.origin
    cx = np.floor((mu[:, 0] - ox) / r).astype(np.int64)
    cy = np.floor((mu[:, 1] - oy) / r).astype(np.int64)
    # Window start (in cells), clipped so the window overlaps the zero-padded grid.
    ix0 = np.clip(cx - wx // 2, -wx, nx)
    iy0 = np.clip(cy - wy // 2, -wy, ny)
    xe = ox + r * (ix0[:, None] + np.arange(wx + 1))
    ye = oy + r * (iy0[:, None] + np.arange(wy + 1))
    ax = np.diff(_edge_cdf(xe, mu[:, 0], sx), axis=1)
    ay = np.diff(_edge_cdf(ye, mu[:, 1], sy), axis=1)
    pad = max(ny, nx)  # windows narrower than the grid never leave this border
    mp = _padded(cmap, pad)
    rows = (iy0 + pad)[:, None, None] + np.arange(wy)[None, :, None]
    cols = (ix0 + pad)[:, None, None] + np.arange(wx)[None, None, :]
    window = mp[rows, cols]
    return cmap.outside_cost + np.einsum("gyx,gy,gx->g", window, ay, ax, optimize=True)


def grid_expected_costs(
    cmap: CostMap,
    centres: ArrayLike,
    offsets_x: ArrayLike,
    offsets_y: ArrayLike,
    sx: float,
    sy: float,
) -> FloatArray:
    """``E M(N(c_k + (a, b), diag(sx², sy²)))`` for every centre ``c_k`` (K, 2) and every pair
    of offsets ``a ∈ offsets_x``, ``b ∈ offsets_y`` → (K, len(offsets_y), len(offsets_x)).

    One covariance shared by a small tensor grid of means around each centre: the per-axis
    cell masses are computed once per axis and contracted with the map window as two
    matrix products (``A_y M' A_xᵀ``), so N² means cost ``N·w²`` instead of ``N²·w²`` and
    ``2N·w`` CDFs instead of ``2N²·w``.  Exact up to the ``WINDOW_SIGMAS`` truncation,
    like ``_separable``.  Both standard deviations must be positive."""
    c = np.asarray(centres, dtype=np.float64).reshape(-1, 2)
    mx, ix0 = _window_masses(cmap, c[:, 0], np.asarray(offsets_x, dtype=np.float64), sx, 0)
    my, iy0 = _window_masses(cmap, c[:, 1], np.asarray(offsets_y, dtype=np.float64), sy, 1)
    pad = max(cmap.shape)
    mp = _padded(cmap, pad)
    rows = (iy0 + pad)[:, None, None] + np.arange(my.shape[2])[None, :, None]
    cols = (ix0 + pad)[:, None, None] + np.arange(mx.shape[2])[None, None, :]
    return cmap.outside_cost + (my @ mp[rows, cols]) @ np.swapaxes(mx, 1, 2)


def _window_masses(
    cmap: CostMap, centre: FloatArray, offsets: FloatArray, sd: float, axis: int
) -> tuple[FloatArray, NDArray[np.int64]]:
    """Cell masses (K, N, w) along ``axis`` for the means ``centre[k] + offsets[a]``, in one
    window of w cells per centre (starting at the returned cell index), wide enough to hold
    ±``WINDOW_SIGMAS``·sd around every mean.  Windows wider than the grid are cut to the
    grid plus its zero border, which changes nothing."""
    r = cmap.resolution
    n = cmap.shape[1 - axis]
    o = cmap.origin[axis]
    span = float(offsets.max() - offsets.min()) + 2 * WINDOW_SIGMAS * sd
    width = min(int(np.ceil(span / r)) + 2, 3 * n)
    start = np.floor((centre + offsets.min() - WINDOW_SIGMAS * sd - o) / r).astype(np.int64)
    start = np.clip(start, -n, 2 * n - width)
    edges = o + r * (start[:, None] + np.arange(width + 1))
    mu = centre[:, None] + offsets[None, :]
    cdf = ndtr((edges[:, None, :] - mu[:, :, None]) / sd)
    return np.diff(cdf, axis=2), start


def _line(cmap: CostMap, mu: FloatArray, cov: FloatArray) -> float:
    """Rank-one Σ = λ v vᵀ: X = μ + t v with t ~ N(0, λ); split t at every cell edge."""
    w, v = np.linalg.eigh(cov)
    lam, d = float(w[1]), v[:, 1]
    sigma = np.sqrt(lam)
    lo, hi = -WINDOW_SIGMAS * sigma, WINDOW_SIGMAS * sigma
    cuts = [np.array([lo, hi])]
    for axis, edges in ((0, cmap.x_edges()), (1, cmap.y_edges())):
        if abs(d[axis]) > 0:
            t = (edges - mu[axis]) / d[axis]
            cuts.append(t[(t > lo) & (t < hi)])
    t = np.unique(np.concatenate(cuts))
    mid = 0.5 * (t[:-1] + t[1:])
    values = cmap.lookup(mu[None, :] + mid[:, None] * d[None, :]) - cmap.outside_cost
    mass = np.diff(ndtr(t / sigma))
    return float(cmap.outside_cost + values @ mass)


def _conditional(cmap: CostMap, mu: FloatArray, a: float, b: float, c: float) -> float:
    """Full-rank correlated Σ = [[a, b], [b, c]] by Gauss–Legendre over x of the exact
    conditional y masses (module docstring)."""
    sx = np.sqrt(a)
    slope = b / a
    s = np.sqrt(c - b * b / a)
    xe, ye = cmap.x_edges(), cmap.y_edges()
    lo, hi = mu[0] - WINDOW_SIGMAS * sx, mu[0] + WINDOW_SIGMAS * sx
    # Length scales of the integrand in x: the x density and each conditional transition.
    transition = s / abs(slope)
    # A uniform mesh resolves the density; sharp transitions get graded points below.
    h = 0.5 * sx if transition < 0.5 * sx else 0.5 * min(sx, transition)
    cuts = [xe[(xe > lo) & (xe < hi)], np.linspace(lo, hi, int(np.ceil((hi - lo) / h)) + 1)]
    if transition < 0.5 * sx:
        # Where m(x) crosses a row edge the integrand turns fast: grade the mesh there.
        cross = mu[0] + (ye - mu[1]) / slope
        cross = cross[(cross > lo) & (cross < hi)]
        offsets = transition * np.array([0.0, 0.5, 1, 2, 4, 8, 16])
        cuts.append((cross[:, None] + np.concatenate([-offsets, offsets])[None, :]).ravel())
    t = np.unique(np.clip(np.concatenate(cuts), lo, hi))
    left, width = t[:-1], np.diff(t)
    nodes = (left[:, None] + 0.5 * width[:, None] * (_GL_NODES + 1)).ravel()
    weights = (0.5 * width[:, None] * _GL_WEIGHTS).ravel()
    ix = np.floor((nodes - cmap.origin[0]) / cmap.resolution).astype(np.int64)
    keep = (ix >= 0) & (ix < cmap.shape[1])
    nodes, weights, ix = nodes[keep], weights[keep], ix[keep]
    if len(nodes) == 0:
        return cmap.outside_cost
    density = np.exp(-0.5 * ((nodes - mu[0]) / sx) ** 2) / (sx * np.sqrt(2 * np.pi))
    cond_mean = mu[1] + slope * (nodes - mu[0])
    # Rows within reach of any conditional mean in the window.
    ylo = cond_mean.min() - WINDOW_SIGMAS * s
    yhi = cond_mean.max() + WINDOW_SIGMAS * s
    iy_lo = max(0, int(np.floor((ylo - cmap.origin[1]) / cmap.resolution)))
    iy_hi = min(cmap.shape[0], int(np.floor((yhi - cmap.origin[1]) / cmap.resolution)) + 1)
    if iy_hi <= iy_lo:
        return cmap.outside_cost
    rows = ye[iy_lo : iy_hi + 1]
    cdf = ndtr((rows[None, :] - cond_mean[:, None]) / s)
    masses = np.diff(cdf, axis=1)
    mprime = cmap.values[iy_lo:iy_hi, :] - cmap.outside_cost
    column_values = np.einsum("ny,yn->n", masses, mprime[:, ix])
    return float(cmap.outside_cost + np.sum(weights * density * column_values))
