"""Exact expected cost of Gaussians over a cost map (spec voa-model.md §7).

``E M(N(μ, Σ))`` is the Gaussian integrated over every cell, plus the mass off the grid
times the outside cost.  Writing ``M' = M − outside_cost`` it is
``outside_cost + Σ_cells M'[cell]·P(cell)``, so the mass beyond the grid needs no term.

Methods, chosen per Gaussian:

* **separable** (diagonal Σ, including zero variances): per axis the cell masses are
  differences of the normal CDF at the cell edges (a zero variance is a step).  Only a
  window of ±``WINDOW_SIGMAS`` standard deviations is summed; the neglected mass is at most
  ``4·Φ(−8.5) ≈ 4e-17`` of ``max|M'|``.  The per-axis masses come from
  ``axis_masses`` (CDFs only inside each window and the grid; rows of one shared s.d. by
  a Taylor expansion around a few reference rows).  The contraction with ``M'`` is batched
  three ways by a cost model (``_separable``): one dense BLAS product over the whole grid
  (small grids, wide windows, rare window shapes), one product per 8×8-cell tile of means
  (many Gaussians of one window shape, e.g. the paper recipe's corrective steps), or a
  gathered window per Gaussian.
* **mixture** (full-rank correlated Σ with |ρ| ≤ ``MIXTURE_RHO``): Σ split into a diagonal
  part and a rank-one part along which the Gaussian is a continuous mixture of diagonal
  ones; the mixture integral by the trapezoid rule (spectrally accurate: the integrand is
  entire), each node a separable Gaussian.  Its aliasing bound is ``_MIXTURE_EPS``; tested
  against the conditional method and Genz's algorithm.  5–15× cheaper than the conditional
  method where both apply.
* **conditional** (the other full-rank correlated Σ): ``P(cell) = ∫ φ_x(x)·[Φ((y₁−m(x))/s) −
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

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.special import ndtr

from coordinator.voa.axis_masses import (
    axis_masses,
    hermite_series,
    shared_axis_masses,
    shared_rows_of_one_sd,
    taylor_terms,
)
from coordinator.voa.smoothed_maps import smoothed_map
from robots.model.costmap import CostMap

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
#: Dense batches hold their per-axis rows in about this many elements (a few MB: the rows
#: stay in cache between being built and being multiplied).
_DENSE_CHUNK_ELEMENTS = 1 << 19
_GL_NODES, _GL_WEIGHTS = np.polynomial.legendre.leggauss(12)


def expected_costs(cmap: CostMap, means: ArrayLike, covs: ArrayLike) -> FloatArray:
    """``E M(N(μ_g, Σ_g))`` for means (G, 2) and covariances (G, 2, 2) → (G,)."""
    mu = np.asarray(means, dtype=np.float64).reshape(-1, 2)
    cov = np.asarray(covs, dtype=np.float64).reshape(-1, 2, 2)
    if len(mu) != len(cov):
        raise ValueError(f"{len(mu)} means but {len(cov)} covariances")
    a, b, c = cov[:, 0, 0], cov[:, 0, 1], cov[:, 1, 1]
    if not b.any():  # all diagonal (the common case: world-frame axis-aligned noise)
        return _separable(cmap, mu, np.sqrt(a), np.sqrt(c))
    out = np.empty(len(mu))
    diag = np.abs(b) <= DIAGONAL_RHO * np.sqrt(a * c)
    if diag.any():
        out[diag] = _separable(cmap, mu[diag], np.sqrt(a[diag]), np.sqrt(c[diag]))
    line = ~diag & (a * c - b * b <= RANK_ONE_DET * a * c)
    for g in np.flatnonzero(line):
        out[g] = _line(cmap, mu[g], cov[g])
    full = ~diag & ~line
    # (full rank: both variances are positive there)
    mixture = full.copy()
    mixture[full] = np.abs(b[full]) <= MIXTURE_RHO * np.sqrt(a[full] * c[full])
    if mixture.any():
        out[mixture] = _mixture(cmap, mu[mixture], a[mixture], b[mixture], c[mixture])
    conditional = full & ~mixture
    if conditional.any():
        out[conditional] = _conditional(
            cmap, mu[conditional], a[conditional], b[conditional], c[conditional]
        )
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


def shared_diagonal_costs(cmap: CostMap, means: ArrayLike, sx: float, sy: float) -> FloatArray:
    """``E M(N(μ_g, diag(sx², sy²)))`` for means (G, 2) sharing one covariance → (G,): from
    the map's smoothed map for that covariance (``SmoothedMap.at``, within ``SMOOTHED_EPS``
    of ``max|M'|``) where the cost model prefers it — many means of a wide Gaussian, or
    panels already built — else by ``diagonal_expected_costs``."""
    mu = np.asarray(means, dtype=np.float64).reshape(-1, 2)
    if SMOOTHED and len(mu) and sx > 0 and sy > 0:
        smooth = smoothed_map(cmap, sx, sy, _grid_direct_rows)
        build, query = smooth.point_cost(mu)
        r = cmap.resolution
        ny, nx = cmap.shape
        wx = 2 * WINDOW_SIGMAS * sx / r + 3
        wy = 2 * WINDOW_SIGMAS * sy / r + 3
        # The separable rule per mean: a dense product or a gathered window, the cheaper
        # (in products of a dense one: see ``_DENSE_NS_PER_CELL``).
        per_mean = min(nx * ny, _WINDOW_NS_PER_CELL / _DENSE_NS_PER_CELL * wx * wy)
        direct = len(mu) * per_mean
        if query < direct and build + query <= SMOOTHED_BUILD_RATIO * direct:
            return smooth.at(mu)
    return diagonal_expected_costs(cmap, mu, np.full(len(mu), sx), np.full(len(mu), sy))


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
    # The half-width h is rounded up to a multiple of max(1, ⌊h/4⌋) cells: a wider window
    # changes nothing, costs at most ~25% more cells, and the few distinct shapes make few
    # batches (each has a fixed cost).
    wx = 2 * _rounded_half_width(WINDOW_SIGMAS * sx / r) + 1
    wy = 2 * _rounded_half_width(WINDOW_SIGMAS * sy / r) + 1
    # Window shapes are gathered in batches of one shape; a batch whose gathering would cost
    # more than one dense product over the whole grid per Gaussian goes dense instead (see
    # ``_DENSE_NS_PER_CELL``): large windows, and the few Gaussians of a rare shape.
    dense_cost = _DENSE_NS_PER_CELL * nx * ny
    smallest = int((wx * wy).min())
    # Tiles only pay for many Gaussians whose tile windows are well inside the grid (point
    # masses, the narrowest windows, never need them).
    spread = (sx > 0) | (sy > 0)
    tile_side = int(np.minimum(wx, wy)[spread].min(initial=max(nx, ny))) + _TILE
    no_tiles = len(mu) < _TILED_MIN or 2 * tile_side * tile_side >= nx * ny
    if no_tiles and dense_cost <= _WINDOW_NS_PER_CELL * smallest:  # small grids: all dense
        return _separable_dense_chunked(cmap, mu, sx, sy, np.arange(len(mu)), np.empty(len(mu)))
    keys = wx * (ny + nx + 2) + wy
    order = np.argsort(keys, kind="stable")
    bounds = np.flatnonzero(np.diff(keys[order])) + 1
    groups = np.split(order, bounds)
    result = np.empty(len(mu))
    windowed: list[NDArray[np.int64]] = []
    dense: list[NDArray[np.int64]] = []
    for group in groups:
        kx, ky = int(wx[group[0]]), int(wy[group[0]])
        window_cost = _WINDOW_BATCH_NS + len(group) * _WINDOW_NS_PER_CELL * kx * ky
        tile_cells = (kx + _TILE) * (ky + _TILE)
        if kx >= nx or ky >= ny:
            dense.append(group)
        elif (
            len(group) >= _TILED_MIN
            and 2 * tile_cells < nx * ny
            and len(group) >= _TILE_FILL * _tiles_used(cmap, mu[group])
        ):
            step = max(1, _DENSE_CHUNK_ELEMENTS // (kx + ky + 2 * _TILE))
            for s in range(0, len(group), step):
                part = group[s : s + step]
                result[part] = _separable_tiled(
                    cmap, mu[part], sx[part], sy[part], kx // 2, ky // 2
                )
        elif len(group) * dense_cost <= window_cost:
            dense.append(group)
        else:
            windowed.append(group)
    if dense:
        _separable_dense_chunked(cmap, mu, sx, sy, np.concatenate(dense), result)
    for group in windowed:
        kx, ky = int(wx[group[0]]), int(wy[group[0]])
        step = max(1, _CHUNK_ELEMENTS // (kx * ky))
        for s in range(0, len(group), step):
            part = group[s : s + step]
            result[part] = _separable_window(cmap, mu[part], sx[part], sy[part], kx, ky)
    return result


#: Measured costs (ns, one core) behind the dense/windowed choice of ``_separable``: a dense
#: BLAS product per grid cell and Gaussian, a gathered window per cell, and a window batch's
#: fixed cost (a dozen numpy calls).
_DENSE_NS_PER_CELL = 0.05
_WINDOW_NS_PER_CELL = 2.0
_WINDOW_BATCH_NS = 25_000.0


#: Side (cells) of the tiles of ``_separable_tiled``, and the fewest Gaussians of one window
#: shape that take it.
_TILE = 8
_TILED_MIN = 64
#: ... and that fill its tiles with at least this many Gaussians each on average (sparse
#: tiles copy a window for few Gaussians: then dense products are cheaper).
_TILE_FILL = 24
_SLOT = 32


def _separable_tiled(
    cmap: CostMap, mu: FloatArray, sx: FloatArray, sy: FloatArray, hx: int, hy: int
) -> FloatArray:
    """Diagonal Gaussians of one window shape (half-widths hx, hy cells around the cell of
    the mean), many of them: the means are binned into tiles of ``_TILE``² cells, and each
    tile's Gaussians are contracted with the one map window that covers all their windows
    (``_TILE + 2h`` cells a side) by a matrix product — BLAS speed on a window a little
    wider than each Gaussian's, and one window copy per tile instead of one per Gaussian.
    Tiles are cut into slots of ``_SLOT`` Gaussians, padded, and go through one batched
    product."""
    r = cmap.resolution
    ny, nx = cmap.shape
    ox, oy = cmap.origin
    g = len(mu)
    tx = (np.floor((mu[:, 0] - ox) / r).astype(np.int64) // _TILE).clip(-1, nx // _TILE + 1)
    ty = (np.floor((mu[:, 1] - oy) / r).astype(np.int64) // _TILE).clip(-1, ny // _TILE + 1)
    # First cell of each Gaussian's tile window, and the window's width.
    x0, y0 = tx * _TILE - hx, ty * _TILE - hy
    wx, wy = _TILE + 2 * hx + 1, _TILE + 2 * hy + 1
    # Slots of at most _SLOT Gaussians of one tile (tiles are filled unevenly — where the
    # candidates' discs overlap — so padding every tile to the fullest would waste work):
    # sort by tile, cut each tile's run into slots, give each Gaussian its rank in its slot.
    key = (ty + 1) * (nx // _TILE + 3) + (tx + 1)
    order = np.argsort(key, kind="stable")
    sorted_key = key[order]
    start = np.flatnonzero(np.r_[True, sorted_key[1:] != sorted_key[:-1]])
    in_tile = np.arange(g) - np.repeat(start, np.diff(np.r_[start, g]))
    first = np.flatnonzero(in_tile % _SLOT == 0)
    sizes = np.diff(np.r_[first, g])
    k, most = len(first), int(sizes.max())
    # The rows are built straight in the padded (slot, rank) layout: padding entries get a
    # mean far off the grid, hence zero rows.
    src = np.full(k * most, -1)
    src[np.repeat(np.arange(k), sizes) * most + in_tile % _SLOT] = order
    valid = src >= 0
    pick = np.where(valid, src, 0)
    lead = order[first]
    far = -1e9

    def rows(
        t: FloatArray, sd: FloatArray, h: int, t0: NDArray[np.int64], n: int, w: int
    ) -> FloatArray:
        t_pad = np.where(valid, t[pick], far)
        return _tile_rows(t_pad, sd[pick], h, np.repeat(t0[lead], most), n, w).reshape(k, most, w)

    bx = rows((mu[:, 0] - ox) / r, sx / r, hx, x0, nx, wx)
    by = rows((mu[:, 1] - oy) / r, sy / r, hy, y0, ny, wy)
    # Map windows per slot from the zero-padded grid (off the grid M' = 0).
    pad = max(ny, nx) + max(wx, wy)
    window = _windows(_padded(cmap, pad), wy, wx)[y0[lead] + pad, x0[lead] + pad]
    values = np.einsum("kgx,kgx->kg", by @ window, bx).ravel()
    out = np.empty(g)
    out[src[valid]] = values[valid]
    return cmap.outside_cost + out


def _tiles_used(cmap: CostMap, mu: FloatArray) -> int:
    """How many of ``_separable_tiled``'s tiles hold the means ``mu`` — or a lower bound
    (the tiles a line across the means' extent needs) when that already shows them too
    sparse to fill ``_TILE_FILL`` per tile."""
    cell = np.floor((mu - np.asarray(cmap.origin)) / cmap.resolution).astype(np.int64) // _TILE
    extent = cell.max(axis=0) - cell.min(axis=0) + 1
    if len(mu) < _TILE_FILL * int(extent.max()):
        return int(extent.max())
    return len(np.unique(cell[:, 1] * (cmap.shape[1] // _TILE + 3) + cell[:, 0]))


#: A standard deviation shared by at least this many rows of a tiled batch gets its rows
#: from ``shared_rows_of_one_sd`` (a few CDFs for all of them) instead of CDFs per row.
_SHARED_SD_ROWS = 32


def _tile_rows(
    t: FloatArray, s: FloatArray, h: int, t0: NDArray[np.int64], n: int, width: int
) -> FloatArray:
    """Per-axis masses (G, width) of ``_separable_tiled`` in the tile windows starting at
    cell ``t0`` (means t and s.d. s in cell units, windows of half-width h around each
    mean's cell).  Rows whose s.d. many others share, and whose own window lies inside
    their tile window, come from ``shared_rows_of_one_sd`` shifted into place; the rest
    from ``axis_masses`` (cut to the grid; beyond it M' = 0 either way)."""
    rows = np.zeros((len(t), width))
    offset = np.floor(t).astype(np.int64) - h - t0  # own window's first cell in the tile's
    rest = (offset < 0) | (offset + 2 * h + 1 > width)
    values, counts = np.unique(s[~rest], return_counts=True)
    for sd in values[counts >= _SHARED_SD_ROWS]:
        sel = np.flatnonzero(~rest & (s == sd))
        flat = (sel * width + offset[sel])[:, None] + np.arange(2 * h + 1)
        rows.ravel()[flat] = shared_rows_of_one_sd(t[sel], float(sd), h)
    rest |= ~np.isin(s, values[counts >= _SHARED_SD_ROWS])
    if rest.any():
        sel = np.flatnonzero(rest)
        rows[sel] = axis_masses(
            t[sel] - t0[sel], s[sel], np.clip(n - t0[sel], 0, width), width, WINDOW_SIGMAS
        )
    return rows


def _rounded_half_width(reach: FloatArray) -> NDArray[np.int64]:
    h = np.ceil(reach).astype(np.int64) + 1
    q = np.maximum(1, h // 4)
    return np.asarray(q * -(-h // q), dtype=np.int64)


def _separable_dense_chunked(
    cmap: CostMap,
    mu: FloatArray,
    sx: FloatArray,
    sy: FloatArray,
    sel: NDArray[np.int64],
    result: FloatArray,
) -> FloatArray:
    """``result[sel]`` by ``_separable_dense`` in pieces of bounded memory."""
    step = max(1, 4096)
    if len(sel) <= step:
        result[sel] = _separable_dense(cmap, mu[sel], sx[sel], sy[sel])
        return result
    for s in range(0, len(sel), step):
        part = sel[s : s + step]
        result[part] = _separable_dense(cmap, mu[part], sx[part], sy[part])
    return result


def _separable_dense(cmap: CostMap, mu: FloatArray, sx: FloatArray, sy: FloatArray) -> FloatArray:
    """Diagonal Gaussians by one dense product ``A_y M' A_xᵀ`` over the whole grid, with the
    per-axis masses of ``axis_masses`` (windowed CDFs).  A Gaussian whose two rows coincide
    (on the diagonal of a square grid, e.g. every step of a diagonal path) computes one."""
    r = cmap.resolution
    ny, nx = cmap.shape
    ox, oy = cmap.origin
    g = len(mu)
    tx, ty = (mu[:, 0] - ox) / r, (mu[:, 1] - oy) / r
    sxr, syr = sx / r, sy / r
    if nx == ny and ox == oy:
        other = np.flatnonzero((tx != ty) | (sxr != syr))
    else:
        other = np.arange(g)
    # One call for the x rows and the y rows that differ from them.
    t = np.concatenate([tx, ty[other]])
    s = np.concatenate([sxr, syr[other]])
    n = np.concatenate([np.full(g, nx), np.full(len(other), ny)])
    rows = axis_masses(t, s, n, max(nx, ny), WINDOW_SIGMAS)
    ax = rows[:g, :nx]
    if len(other) == g:
        ay = rows[g:, :ny]
    elif len(other) == 0:
        ay = ax
    else:
        ay = ax.copy()
        ay[other] = rows[g:, :ny]
    return cmap.outside_cost + np.einsum("gx,gx->g", ay @ _padded(cmap, 0), ax)


def _padded(cmap: CostMap, pad: int) -> FloatArray:
    """``M' = M − outside`` with a zero border of ``pad`` cells: off-grid cells cost nothing."""
    cache = cmap.__dict__.setdefault("_padded_cache", {})
    if pad not in cache:
        cache[pad] = np.pad(cmap.values - cmap.outside_cost, pad)
    return cache[pad]


def _windows(values: FloatArray, wy: int, wx: int) -> FloatArray:
    """Read-only view (…, wy, wx) of every wy×wx window of ``values``: indexing it with
    window starts copies whole blocks, far faster than gathering cell by cell."""
    return np.lib.stride_tricks.sliding_window_view(values, (wy, wx))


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
    xe = ox + r * (ix0[:, None] + np.arange(wx + 1, dtype=np.float64))
    ye = oy + r * (iy0[:, None] + np.arange(wy + 1, dtype=np.float64))
    ax = np.diff(_edge_cdf(xe, mu[:, 0], sx), axis=1)
    ay = np.diff(_edge_cdf(ye, mu[:, 1], sy), axis=1)
    pad = max(ny, nx)  # windows narrower than the grid never leave this border
    window = _windows(_padded(cmap, pad), wy, wx)[iy0 + pad, ix0 + pad]
    return cmap.outside_cost + np.einsum("gx,gx->g", (ay[:, None, :] @ window)[:, 0, :], ax)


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
    like ``_separable``.  Both standard deviations must be positive.

    Where it is cheaper (wide Gaussians, or panels already built by an earlier call) the
    values come from the map's ``smoothed_maps.SmoothedMap`` for this covariance instead:
    Chebyshev interpolation on panels of exact values, within ``SMOOTHED_EPS`` of
    ``max|M'|`` (its bound is proven in that module)."""
    c = np.asarray(centres, dtype=np.float64).reshape(-1, 2)
    ox = np.asarray(offsets_x, dtype=np.float64)
    oy = np.asarray(offsets_y, dtype=np.float64)
    if SMOOTHED and len(c) and ox.size and oy.size:
        smooth = smoothed_map(cmap, sx, sy, _grid_direct_rows)
        build, query = smooth.cost(c, ox, oy)
        direct = _grid_direct_cost(cmap, c, ox, oy, sx, sy)
        if query < direct and build + query <= SMOOTHED_BUILD_RATIO * direct:
            return smooth.grid(c, ox, oy)
    return _grid_direct(cmap, c, ox, oy, sx, sy)


#: Route ``grid_expected_costs`` through smoothed maps where the cost model prefers them.
SMOOTHED = True
#: Panels are built when their queries then cost less than the direct rule and building
#: them costs at most this many direct evaluations: they serve every later call with the
#: same map and covariance (other robots, the next refinement level), so a first call may
#: pay more than the direct rule would.
SMOOTHED_BUILD_RATIO = 4.0


def _grid_direct_cost(
    cmap: CostMap, c: FloatArray, ox: FloatArray, oy: FloatArray, sx: float, sy: float
) -> float:
    """Work of ``_grid_direct`` in the units of ``SmoothedMap.cost``: per centre a window
    copy and the product ``A_y M' A_xᵀ``."""
    wx = _window_start(cmap, c[:1, 0], ox, sx, 0)[1]
    wy = _window_start(cmap, c[:1, 1], oy, sy, 1)[1]
    return float(len(c) * (len(oy) * wy * wx + 10.0 * wy * wx + len(oy) * wx * len(ox)))


def _grid_direct(
    cmap: CostMap, c: FloatArray, ox: FloatArray, oy: FloatArray, sx: float, sy: float
) -> FloatArray:
    """``grid_expected_costs`` by windowed sums (exact up to ``WINDOW_SIGMAS``)."""
    mx, ix0, my, iy0 = _grid_window_masses(cmap, c, ox, oy, sx, sy)
    windows = _windows(_padded(cmap, 0), my.shape[2], mx.shape[2])
    return cmap.outside_cost + (my @ windows[iy0, ix0]) @ np.swapaxes(mx, 1, 2)


def _grid_direct_rows(
    cmap: CostMap, c: FloatArray, ox: FloatArray, oy: FloatArray, sx: float, sy: float
) -> FloatArray:
    """``_grid_direct`` for centres that share rows, e.g. the panels of a smoothed map
    (``smoothed_maps``): centres with the same y share their y masses and map rows, so
    ``A_y M'`` is one product over the whole width per row of centres, and each centre
    then costs only its x product ``(A_y M')[:, window]·A_xᵀ`` (no map window copied)."""
    out = np.zeros((len(c), len(oy), len(ox)))
    # Centres whose means all lie WINDOW_SIGMAS s.d. off the grid see M' = 0 (to the
    # window's neglected mass): outside_cost exactly, nothing to compute.
    r = cmap.resolution
    ny, nx = cmap.shape
    x0, y0 = cmap.origin
    reach_x, reach_y = WINDOW_SIGMAS * sx, WINDOW_SIGMAS * sy
    live = np.flatnonzero(
        (c[:, 0] + ox.max() + reach_x > x0)
        & (c[:, 0] + ox.min() - reach_x < x0 + nx * r)
        & (c[:, 1] + oy.max() + reach_y > y0)
        & (c[:, 1] + oy.min() - reach_y < y0 + ny * r)
    )
    if len(live) == 0:
        return cmap.outside_cost + out
    mx, ix0, my, iy0 = _grid_window_masses(cmap, c[live], ox, oy, sx, sy)
    values = _padded(cmap, 0)
    wy, wx = my.shape[2], mx.shape[2]
    first, inverse = np.unique(c[live, 1], return_index=True, return_inverse=True)[1:]
    order = np.argsort(inverse, kind="stable")
    bounds = np.flatnonzero(np.diff(inverse.ravel()[order])) + 1
    for row, group in zip(first, np.split(order, bounds), strict=True):
        # A_y·M' over the columns this row's windows cover.
        lo, hi = int(ix0[group].min()), int(ix0[group].max()) + wx
        smoothed = my[row] @ values[iy0[row] : iy0[row] + wy, lo:hi]  # (N_y, hi − lo)
        windows = np.lib.stride_tricks.sliding_window_view(smoothed, wx, axis=1)
        block = windows[:, ix0[group] - lo].transpose(1, 0, 2)
        out[live[group]] = np.matmul(block, np.swapaxes(mx[group], 1, 2))
    return cmap.outside_cost + out


def _window_start(
    cmap: CostMap, centre: FloatArray, offsets: FloatArray, sd: float, axis: int
) -> tuple[NDArray[np.int64], int]:
    """First cell (K,) and width of the window along ``axis`` that holds ±``WINDOW_SIGMAS``·sd
    around every mean ``centre[k] + offsets[a]``, moved into the grid and cut to it (off the
    grid ``M' = 0``, so the cells it gives up are off the grid)."""
    r = cmap.resolution
    n = cmap.shape[1 - axis]
    o = cmap.origin[axis]
    span = float(offsets.max() - offsets.min()) + 2 * WINDOW_SIGMAS * sd
    width = min(int(np.ceil(span / r)) + 2, n)
    start = np.floor((centre + offsets.min() - WINDOW_SIGMAS * sd - o) / r).astype(np.int64)
    return np.clip(start, 0, n - width), width


def _grid_window_masses(
    cmap: CostMap, c: FloatArray, offsets_x: FloatArray, offsets_y: FloatArray, sx: float, sy: float
) -> tuple[FloatArray, NDArray[np.int64], FloatArray, NDArray[np.int64]]:
    """Cell masses (K, N, w) along x and along y of ``grid_expected_costs``, in the windows of
    ``_window_start``.  Offsets within ``_TAYLOR_REACH`` s.d. of their midpoint take
    ``_taylor_masses`` (one CDF per edge for all N offsets); wider ones direct CDFs, each
    mean's row only within ±``WINDOW_SIGMAS`` s.d. (``axis_masses``), rows shared between
    means and axes where they coincide.  Two identical axes (a centre on the diagonal of a
    square grid, the same offsets and s.d.) are computed once."""
    k = len(c)
    ix0, wx = _window_start(cmap, c[:, 0], offsets_x, sx, 0)
    iy0, wy = _window_start(cmap, c[:, 1], offsets_y, sy, 1)
    same_axes = (
        sx == sy
        and cmap.origin[0] == cmap.origin[1]
        and np.array_equal(offsets_x, offsets_y)
        and np.array_equal(c[:, 0], c[:, 1])
        and np.array_equal(ix0, iy0)
        and wx == wy
    )
    taylor_x = _taylor_terms(0.5 * float(offsets_x.max() - offsets_x.min()) / sx)
    taylor_y = _taylor_terms(0.5 * float(offsets_y.max() - offsets_y.min()) / sy)
    if same_axes and taylor_x is not None:
        mx = _taylor_masses(cmap, c[:, 0], offsets_x, sx, 0, ix0, wx, taylor_x)
        return mx, ix0, mx, iy0
    if taylor_x is not None and taylor_y is not None:
        mx = _taylor_masses(cmap, c[:, 0], offsets_x, sx, 0, ix0, wx, taylor_x)
        my = _taylor_masses(cmap, c[:, 1], offsets_y, sy, 1, iy0, wy, taylor_y)
        return mx, ix0, my, iy0
    r = cmap.resolution
    x0, y0 = cmap.origin
    # Means in cell units from each window's first cell.
    tx = ((c[:, 0, None] + offsets_x[None, :] - x0) / r - ix0[:, None]).ravel()
    ty = ((c[:, 1, None] + offsets_y[None, :] - y0) / r - iy0[:, None]).ravel()
    t = np.concatenate([tx, ty])
    s = np.concatenate([np.full(tx.size, sx / r), np.full(ty.size, sy / r)])
    n = np.concatenate([np.full(tx.size, wx), np.full(ty.size, wy)]).astype(np.int64)
    rows = shared_axis_masses(t, s, n, max(wx, wy), WINDOW_SIGMAS)
    mx = rows[: tx.size, :wx].reshape(k, len(offsets_x), wx)
    my = rows[tx.size :, :wy].reshape(k, len(offsets_y), wy)
    return mx, ix0, my, iy0


def _taylor_masses(
    cmap: CostMap,
    centre: FloatArray,
    offsets: FloatArray,
    sd: float,
    axis: int,
    start: NDArray[np.int64],
    width: int,
    terms: int,
) -> FloatArray:
    """Cell masses (K, N, width) along ``axis`` for the means ``centre[k] + offsets[a]`` in the
    windows from cell ``start[k]``, by a Taylor expansion in the offset t around the offsets'
    midpoint: ``Φ(z − t/sd) = Φ(z) − φ(z)·Σ_{m≥1} (t/sd)^m/m!·He_{m−1}(z)`` (He:
    probabilists' Hermite polynomials), so one CDF and one density per edge serve all N
    offsets.  The series is differenced over the edges first, and its sum over the M terms
    is one matrix product for every centre and offset."""
    r = cmap.resolution
    o = cmap.origin[axis]
    edges = o + r * (start[:, None] + np.arange(width + 1))
    mid = 0.5 * float(offsets.max() + offsets.min())
    z = (edges - (centre + mid)[:, None]) / sd  # (K, E)
    phi = np.exp(-0.5 * z * z) / np.sqrt(2 * np.pi)
    series = hermite_series(z, phi, terms)  # φ(z)·He_{m−1}(z), m = 1…M
    powers = ((offsets - mid)[:, None] / sd) ** np.arange(1, terms + 1) / np.cumprod(
        np.arange(1.0, terms + 1)
    )  # (N, M): (t/sd)^m / m!
    d_series = np.diff(series, axis=2).reshape(terms, -1)  # (M, K·w)
    correction = (powers @ d_series).reshape(len(offsets), len(centre), width)
    return np.asarray(
        np.diff(ndtr(z), axis=1)[:, None, :] - correction.transpose(1, 0, 2), dtype=np.float64
    )


#: Offsets within this many s.d. of their midpoint take ``_taylor_masses``.
_TAYLOR_REACH = 0.5


def _taylor_terms(reach: float) -> int | None:
    """Terms M of ``_taylor_masses`` for offsets within ``reach`` s.d. (None beyond
    ``_TAYLOR_REACH``: direct CDFs then)."""
    return None if reach > _TAYLOR_REACH else taylor_terms(reach)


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


def _conditional(
    cmap: CostMap, mu: FloatArray, a: FloatArray, b: FloatArray, c: FloatArray
) -> FloatArray:
    """Full-rank correlated Σ = [[a, b], [b, c]] by Gauss–Legendre over x of the exact
    conditional y masses (module docstring), for many Gaussians at once.

    The x window is cut to the grid's columns (off the grid ``M' = 0``).  Each Gaussian
    gets its own breakpoints: the cell x-edges, a uniform mesh, and graded points around
    every x where the conditional mean crosses one of the grid's row edges (also just
    outside the window: the transition reaches in).  A batch stores them padded with the
    window's right end, cut to the longest list; padding only adds panels of zero width.
    Gaussians are sorted by their work so that a batch pads little."""
    r = cmap.resolution
    ny, nx = cmap.shape
    ox, oy = cmap.origin
    sx = np.sqrt(a)
    slope = b / a
    s = np.sqrt(c - b * b / a)
    # Length scales of the integrand in x: the x density and each conditional transition.
    transition = s / np.abs(slope)
    graded = transition < 0.5 * sx
    # A uniform mesh resolves the density; sharp transitions get graded points.
    h = np.where(graded, sx, np.minimum(sx, transition))
    lo = np.maximum(mu[:, 0] - WINDOW_SIGMAS * sx, ox)
    hi = np.minimum(mu[:, 0] + WINDOW_SIGMAS * sx, ox + r * nx)
    # Range of the conditional mean over the window.
    m_lo = mu[:, 1] + np.minimum(slope * (lo - mu[:, 0]), slope * (hi - mu[:, 0]))
    m_hi = m_lo + np.abs(slope) * (hi - lo)
    # Grid row edges whose crossing grades the mesh, and grid rows any node can reach.
    reach = _GRADING[-1] * s
    e_lo = np.clip(np.ceil((m_lo - reach - oy) / r), 0, ny + 1)
    e_hi = np.clip(np.floor((m_hi + reach - oy) / r), -1, ny)
    n_cross = np.where(graded, np.maximum(e_hi - e_lo + 1, 0), 0).astype(np.int64)
    y_lo = np.clip(np.floor((m_lo - WINDOW_SIGMAS * s - oy) / r), 0, ny)
    # (up to one row past the top: ``_conditional_sum`` needs the window to end either
    # above every conditional mean's reach or in that zero row)
    y_hi = np.clip(np.floor((m_hi + WINDOW_SIGMAS * s - oy) / r), -1, ny)
    n_rows = np.maximum(y_hi - y_lo + 1, 0).astype(np.int64)
    n_mesh = np.ceil((hi - lo) / h).astype(np.int64)
    edge0 = np.where(graded, e_lo, -1.0)
    out = np.full(len(mu), cmap.outside_cost)
    live = np.flatnonzero((hi > lo) & (n_rows > 0))

    def breakpoints(g: NDArray[np.int64]) -> FloatArray:
        return _breakpoints(
            cmap, mu[g], slope[g], s[g], lo[g], hi[g], n_mesh[g], edge0[g], n_cross[g]
        )

    # Pass 1: how many breakpoints each Gaussian really has (cheap next to the masses).
    n_cuts = np.zeros(len(mu), dtype=np.int64)
    bound = n_mesh + np.ceil((hi - lo) / r).astype(np.int64) + _GRADES.size * n_cross + 3
    for g in _chunks(live, bound[live]):
        t = breakpoints(g)
        n_cuts[g] = (t < hi[g, None]).sum(axis=1) + 1
    # Pass 2: batches of bounded size, padded little: sorted by rows in buckets of ~20%,
    # then by breakpoints.
    bucket = np.floor(np.log(np.maximum(n_rows, 1)) / np.log(1.2))
    order = live[np.lexsort((n_cuts[live], bucket[live]))]
    for g in _chunks(order, n_cuts[order] * _GL_NODES.size, n_rows[order]):
        t = breakpoints(g)[:, : int(n_cuts[g].max())]
        out[g] = _conditional_sum(
            cmap, mu[g], sx[g], slope[g], s[g], t, y_lo[g].astype(np.int64), int(n_rows[g].max())
        )
    return out


#: Correlations |ρ| up to this take ``_mixture``; beyond it the nodes it needs grow like
#: 1/√(1 − |ρ|) and ``_conditional`` is cheaper.
MIXTURE_RHO = 0.9
#: Aliasing and truncation target of ``_mixture``, relative to ``max|M'|``.
_MIXTURE_EPS = 1e-13


def mixture_split(
    a: FloatArray, b: FloatArray, c: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, NDArray[np.int64]]:
    """``_mixture``'s split of Σ = [[a, b], [b, c]] (full rank): the s.d. (sx, sy) of its
    diagonal part D, its rank-one direction v = (vx, vy), and the trapezoid rule in t — the
    spacing Δ and the half-count h of the nodes k·Δ, |k| ≤ h."""
    rho = b / np.sqrt(a * c)
    abs_rho = np.abs(rho)
    log_eps = -math.log(_MIXTURE_EPS)
    step = 2 * np.pi / np.sqrt(2 * log_eps * (1 + abs_rho) / (1 - abs_rho))
    half = np.ceil(math.sqrt(2 * log_eps) / step).astype(np.int64)
    vx = np.sqrt(abs_rho * a)
    vy = np.sign(rho) * np.sqrt(abs_rho * c)
    sx = np.sqrt((1 - abs_rho) * a)
    sy = np.sqrt((1 - abs_rho) * c)
    return sx, sy, vx, vy, step, half


def mixture_nodes(
    step: FloatArray, half: NDArray[np.int64]
) -> tuple[NDArray[np.int64], FloatArray, FloatArray]:
    """The trapezoid nodes of ``mixture_split``'s rules laid out flat: for each node its rule
    (owner), its t = k·Δ (|k| ≤ h) and its weight Δ·φ(t)."""
    counts = 2 * half + 1
    owner = np.repeat(np.arange(len(step)), counts)
    k = np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts + half, counts)
    t = k * step[owner]
    return owner, t, step[owner] * np.exp(-0.5 * t * t) / math.sqrt(2 * math.pi)


def _mixture(
    cmap: CostMap, mu: FloatArray, a: FloatArray, b: FloatArray, c: FloatArray
) -> FloatArray:
    """Correlated Σ = [[a, b], [b, c]] as a continuous mixture of diagonal Gaussians:
    ``Σ = D + v vᵀ`` with ``D = (1 − |ρ|)·diag(a, c)`` and ``v = √|ρ|·(√a, sign(ρ)·√c)``, so
    ``N(μ, Σ) = E_t N(μ + t v, D)`` with t ~ N(0, 1), and the t integral by the trapezoid
    rule on ``_separable`` expected costs.

    The integrand ``φ(t)·S_D(μ + t v)`` is entire; a map mode ξ enters with frequency ξ·v in
    t, damped by ``exp(−ξᵀDξ/2)``, so the trapezoid rule with spacing Δ aliases at most
    ``exp(−(2π/Δ)²(1 − |ρ|)/(2(1 + |ρ|)))`` of ``max|M'|`` (the worst mode balances the
    damping against the distance to the alias); Δ makes that ``_MIXTURE_EPS``, and t is cut at
    ``√(2 ln(1/_MIXTURE_EPS))`` (the mass beyond is smaller still).  Tested against
    ``_conditional`` (itself tested against Genz's algorithm)."""
    sx, sy, vx, vy, step, half = mixture_split(a, b, c)
    owner, t, weights = mixture_nodes(step, half)
    means = mu[owner] + t[:, None] * np.stack([vx[owner], vy[owner]], axis=-1)
    values = _separable(cmap, means, sx[owner], sy[owner])
    sums = np.bincount(owner, weights=weights * values, minlength=len(mu))
    return np.asarray(sums, dtype=np.float64)


def _chunks(
    order: NDArray[np.int64], size_a: NDArray[np.int64], size_b: NDArray[np.int64] | None = None
) -> list[NDArray[np.int64]]:
    """Consecutive pieces of ``order`` whose padded work ``len · max(size_a) · max(size_b)``
    stays below ``_CHUNK_ELEMENTS`` (at least one element each)."""
    pieces = []
    begin = 0
    while begin < len(order):
        cost = np.arange(1, len(order) - begin + 1) * np.maximum.accumulate(size_a[begin:])
        if size_b is not None:
            cost = cost * np.maximum.accumulate(size_b[begin:])
        end = begin + max(1, int(np.searchsorted(cost, _CHUNK_ELEMENTS, side="right")))
        pieces.append(order[begin:end])
        begin = end
    return pieces


#: Graded breakpoints around a crossing of a row edge, in units of the transition width.
_GRADING = np.array([0.0, 0.5, 1, 2, 4, 8, 16])
_GRADES = np.concatenate([-_GRADING[:0:-1], _GRADING])


def _breakpoints(
    cmap: CostMap,
    mu: FloatArray,
    slope: FloatArray,
    s: FloatArray,
    lo: FloatArray,
    hi: FloatArray,
    n_mesh: NDArray[np.int64],
    edge0: FloatArray,
    n_cross: NDArray[np.int64],
) -> FloatArray:
    """Sorted x breakpoints (G, K) of ``_conditional``: a mesh of ``n_mesh`` intervals on
    [lo, hi], the cell x-edges inside, and graded points around the crossings of the row
    edges ``edge0 … edge0 + n_cross − 1``; padded at the end with ``hi``."""
    r = cmap.resolution
    ox, oy = cmap.origin
    g = len(mu)
    span = hi - lo
    lo_c, hi_c = lo[:, None], hi[:, None]
    k = np.arange(int(n_mesh.max()) + 1, dtype=np.float64)
    uniform = np.where(k <= n_mesh[:, None], lo_c + span[:, None] * k / n_mesh[:, None], hi_c)
    xe = ox + r * (np.floor((lo - ox) / r)[:, None] + np.arange(int(np.ceil(span.max() / r)) + 2))
    cuts = [uniform, xe]
    width = int(n_cross.max())
    if width:
        # Where m(x) = μ_y + slope·(x − μ_x) crosses a row edge the integrand turns fast.
        j = np.arange(width)
        ye = oy + r * (edge0[:, None] + j)
        cross = mu[:, 0, None] + (ye - mu[:, 1, None]) / slope[:, None]
        graded = (cross[:, :, None] + (s / np.abs(slope))[:, None, None] * _GRADES).reshape(g, -1)
        valid = np.repeat(j < n_cross[:, None], _GRADES.size, axis=1)
        cuts.append(np.where(valid, graded, hi_c))
    t = np.concatenate(cuts, axis=1)
    # Points outside the window become padding.
    return np.sort(np.where((t >= lo_c) & (t < hi_c), t, hi_c), axis=1)


def _conditional_sum(
    cmap: CostMap,
    mu: FloatArray,
    sx: FloatArray,
    slope: FloatArray,
    s: FloatArray,
    t: FloatArray,
    row0: NDArray[np.int64],
    n_rows: int,
) -> FloatArray:
    """``_conditional`` for one batch: Gauss–Legendre on the panels between breakpoints
    ``t`` of the conditional masses of rows ``row0 … row0 + n_rows − 1`` (past the grid:
    zeros)."""
    r = cmap.resolution
    ny, nx = cmap.shape
    ox, oy = cmap.origin
    g = len(mu)
    left, width_t = t[:, :-1], np.diff(t, axis=1)
    nodes = (left[:, :, None] + 0.5 * width_t[:, :, None] * (_GL_NODES + 1)).reshape(g, -1)
    weights = (0.5 * width_t[:, :, None] * _GL_WEIGHTS).reshape(g, -1)
    z = (nodes - mu[:, 0, None]) / sx[:, None]
    density = np.exp(-0.5 * z * z) / (sx[:, None] * np.sqrt(2 * np.pi))
    cond_mean = mu[:, 1, None] + slope[:, None] * (nodes - mu[:, 0, None])
    # Summation by parts over the rows: Σ_k M'_k (Φ(e_{k+1}) − Φ(e_k)) =
    # M'_top + Σ_k Φ(e_k)(M'_{k−1} − M'_k), since the window's top edge has Φ = 1 and its
    # bottom edge Φ = 0 to within Φ(−WINDOW_SIGMAS): one CDF per row and no differences.
    # Rows past the grid and off-grid columns read zeros.  A window may start at the row
    # just above the grid (row ny) in a batch whose widest window has ny + 1 rows, so the
    # padding must hold ny + 1 rows above the grid.
    pad = max(ny, nx) + 1
    mp = _padded(cmap, pad)
    dp = _row_differences(cmap, pad)
    stride = mp.shape[1]
    ix = np.clip(np.floor((nodes - ox) / r).astype(np.int64), -1, nx) + pad
    base = (row0[:, None] + pad) * stride + ix  # flat index of (row0, column) per node
    top = mp.ravel()[base + (n_rows - 1) * stride]
    z = oy + r * (row0[:, None, None] + np.arange(n_rows)) - cond_mean[:, :, None]
    z *= (1.0 / s)[:, None, None]
    cdf = ndtr(z, out=z)
    diffs = dp.ravel()[base[:, :, None] + stride * np.arange(n_rows)]
    column_values = top + np.einsum("gny,gny->gn", cdf, diffs)
    return cmap.outside_cost + np.einsum("gn,gn->g", weights * density, column_values)


def _row_differences(cmap: CostMap, pad: int) -> FloatArray:
    """``M'[iy − 1, ix] − M'[iy, ix]`` on the zero-padded grid of ``_padded``."""
    cache = cmap.__dict__.setdefault("_row_difference_cache", {})
    if pad not in cache:
        mp = _padded(cmap, pad)
        d = np.zeros_like(mp)
        d[1:] = mp[:-1] - mp[1:]
        d[0] = -mp[0]
        cache[pad] = d
    return cache[pad]
