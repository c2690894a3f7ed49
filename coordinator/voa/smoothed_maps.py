"""Smoothed maps: the expected cost of one diagonal covariance tabulated once per map (§7).

For a fixed ``Σ = diag(sx², sy²)`` the expected cost ``S(μ) = E M(N(μ, Σ))`` is the map
convolved with the Gaussian — a smooth function of the mean.  A :class:`SmoothedMap`
holds S at the Chebyshev points of a lattice of square-ish panels (``PANEL_SDS`` s.d. a
side, anchored at the map's origin, built only where asked for and kept), and evaluates
S anywhere by tensor Chebyshev interpolation in the panel that holds the point.  So a
Gaussian costs O(n²) once its panel exists, instead of O(wx·wy) cells of the map; the
panels depend only on the map and the covariance, so every robot and call with the same
map and noise shares them (``smoothed_map``: a per-map LRU bounded in bytes).

**Error bound.**  Along x, ``S(·, μy)`` is a piecewise-constant function bounded by
``B = max|M'|`` (``M' = M − outside_cost``: the y masses sum to at most 1) convolved with
the normal density of s.d. sx, so its n-th derivative is at most ``B·‖φ^(n)‖₁ ≤
B·√(n!)/sxⁿ`` (Cauchy–Schwarz with ``∫He_n² φ = n!``).  Chebyshev interpolation at n
points of the first kind on a panel of half-width a errs by at most
``aⁿ‖f^(n)‖/(2ⁿ⁻¹ n!)``, so with ``a = PANEL_SDS·sx/2``:
``e_n = 2·(PANEL_SDS/4)ⁿ/√(n!)·B``.  The same holds along y, and interpolating in x then
in y errs by at most ``(1 + Λ_n)·e_n`` with Λ_n ≤ 1 + (2/π)·ln n the Lebesgue constant of
the nodes.  n is the least with ``(1 + Λ_n)·e_n ≤ SMOOTHED_EPS·B`` (``panel_nodes``); the
panel values themselves are the exact windowed sums of ``gaussian_cost`` (neglected mass
below 4e-17 of B).  ``tests/test_smoothed_maps.py`` checks the bound against direct sums.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from robots.model.costmap import CostMap

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: Interpolation error bound per value, relative to ``max|M'|``: below the 1e-11 the exact
#: localization's level 1 asks of each table, so one set of panels serves levels 0–1.
SMOOTHED_EPS = 1e-13
#: Panel side in standard deviations of the axis (larger: fewer panels, more nodes each).
PANEL_SDS = 3.0
#: Bytes of panels kept per map (least recently used covariances are dropped first).
CACHE_BYTES = 256 << 20

#: Builds exact tables ``(K, n, n)`` at panel centres: ``(cmap, centres, offsets_x,
#: offsets_y, sx, sy)``, i.e. ``gaussian_cost``'s direct tensor-grid rule.
DirectRule = Callable[[CostMap, FloatArray, FloatArray, FloatArray, float, float], FloatArray]


def panel_error(n: int) -> float:
    """The bound ``(1 + Λ_n)·e_n`` of the module docstring, relative to ``max|M'|``."""
    lebesgue = 1.0 + 2.0 / math.pi * math.log(max(n, 1))
    log_e = math.log(2.0) + n * math.log(PANEL_SDS / 4.0) - 0.5 * math.lgamma(n + 1)
    return (1.0 + lebesgue) * math.exp(log_e)


def panel_nodes(eps: float = SMOOTHED_EPS) -> int:
    """Least number of Chebyshev nodes per panel axis with ``panel_error(n) ≤ eps``."""
    n = 2
    while panel_error(n) > eps:
        n += 1
    return n


def chebyshev_points(n: int) -> FloatArray:
    """Chebyshev points of the first kind on [−½, ½], ascending."""
    return np.asarray(-0.5 * np.cos((2 * np.arange(n) + 1) * np.pi / (2 * n)), dtype=np.float64)


def lagrange_weights(n: int, u: FloatArray) -> FloatArray:
    """Values (len(u), n) of the Lagrange basis of ``chebyshev_points(n)`` at u ∈ [−½, ½],
    by the barycentric formula (weights ``(−1)^j sin((2j+1)π/2n)``; stable for these
    nodes); a point on a node gets that node's unit row."""
    nodes = chebyshev_points(n)
    j = np.arange(n)
    bary = (-1.0) ** j * np.sin((2 * j + 1) * np.pi / (2 * n))
    # (the nodes are −½·cos θ_j, a reflection of the classical ones: same weights up to a
    # common factor, which cancels)
    u = np.asarray(u, dtype=np.float64).ravel()
    # Four passes over (len(u), n) in place (scattered means need millions of rows); a
    # point on a node divides by zero, which shows in its row's sum and is fixed after.
    out = np.subtract(u[:, None], nodes[None, :])
    with np.errstate(divide="ignore", invalid="ignore"):
        np.divide(bary, out, out=out)
        total = out.sum(axis=1)
        out /= total[:, None]
    hit = ~np.isfinite(total)
    if hit.any():
        out[hit] = (u[hit, None] == nodes[None, :]).astype(np.float64)
    return out


class SmoothedMap:
    """``E M(N(μ, diag(sx², sy²)))`` on one map, tabulated on Chebyshev panels (module
    docstring).  Lengths in the map's unit; ``sx, sy > 0``."""

    def __init__(self, cmap: CostMap, sx: float, sy: float, direct: DirectRule) -> None:
        self.cmap = cmap
        self.sd = (float(sx), float(sy))
        self.side = (PANEL_SDS * float(sx), PANEL_SDS * float(sy))
        self.n = panel_nodes()
        self._direct = direct
        self._nodes = chebyshev_points(self.n)
        # Panels built so far, (count, n, n) in a store that doubles when full, and the slot
        # of panel (iy, ix) at ``_slots[iy − _first[0], ix − _first[1]]`` (−1: not built):
        # lookups of whole sub-lattices are then one indexing operation.
        self._store = np.empty((0, self.n, self.n))
        self._count = 0
        self._slots = np.full((0, 0), -1, dtype=np.int64)
        self._first = (0, 0)

    @property
    def panel_count(self) -> int:
        return self._count

    @property
    def nbytes(self) -> int:
        return self._count * self.n * self.n * 8

    def _locate(self, coord: FloatArray, axis: int) -> tuple[IntArray, FloatArray]:
        """Panel index and local coordinate in [−½, ½) of each coordinate along ``axis``."""
        x = (coord - self.cmap.origin[axis]) / self.side[axis]
        index = np.floor(x)
        return index.astype(np.int64), x - index - 0.5

    def _spans(
        self, c: FloatArray, offsets_x: FloatArray, offsets_y: FloatArray
    ) -> tuple[IntArray, FloatArray, IntArray, FloatArray, IntArray, IntArray, int, int]:
        """Panels and local coordinates of every query, each centre's first panel per axis
        and the widest span (panels) of any centre's offsets per axis."""
        px, ux = self._locate(c[:, 0, None] + offsets_x[None, :], 0)
        py, uy = self._locate(c[:, 1, None] + offsets_y[None, :], 1)
        x_lo, y_lo = px.min(axis=1), py.min(axis=1)
        span_x = int((px.max(axis=1) - x_lo).max()) + 1
        span_y = int((py.max(axis=1) - y_lo).max()) + 1
        return px, ux, py, uy, x_lo, y_lo, span_x, span_y

    def _lattice(
        self, x_lo: IntArray, y_lo: IntArray, span_x: int, span_y: int
    ) -> tuple[IntArray, IntArray]:
        """``_slots`` indices (rows (K, span_y, 1), columns (K, 1, span_x)) of every centre's
        sub-lattice of panels, the index grown first where it does not hold them."""
        self._grow(x_lo, y_lo, span_x, span_y)
        iy = (y_lo - self._first[0])[:, None, None] + np.arange(span_y)[None, :, None]
        ix = (x_lo - self._first[1])[:, None, None] + np.arange(span_x)[None, None, :]
        return iy, ix

    def _grow(self, x_lo: IntArray, y_lo: IntArray, span_x: int, span_y: int) -> None:
        """Grow the slot index (if needed) to hold every centre's sub-lattice of panels."""
        lo = (int(y_lo.min()), int(x_lo.min()))
        hi = (int(y_lo.max()) + span_y, int(x_lo.max()) + span_x)
        rows, cols = self._slots.shape
        first = self._first
        inside = (
            rows > 0
            and lo[0] >= first[0]
            and lo[1] >= first[1]
            and hi[0] <= first[0] + rows
            and hi[1] <= first[1] + cols
        )
        if not inside:
            # The union of both ranges, with room to spare on each side.
            if rows:
                lo = (min(lo[0], first[0]), min(lo[1], first[1]))
                hi = (max(hi[0], first[0] + rows), max(hi[1], first[1] + cols))
            margin = (max(4, (hi[0] - lo[0]) // 2), max(4, (hi[1] - lo[1]) // 2))
            new_first = (lo[0] - margin[0], lo[1] - margin[1])
            shape = (hi[0] - lo[0] + 2 * margin[0], hi[1] - lo[1] + 2 * margin[1])
            slots = np.full(shape, -1, dtype=np.int64)
            if rows:
                r0, c0 = first[0] - new_first[0], first[1] - new_first[1]
                slots[r0 : r0 + rows, c0 : c0 + cols] = self._slots
            self._slots, self._first = slots, new_first

    def _missing(self, iy: IntArray, ix: IntArray) -> tuple[IntArray, IntArray]:
        """The distinct panels (``_slots`` indices) of a sub-lattice not built yet."""
        iy_b, ix_b = np.broadcast_arrays(iy, ix)
        absent = self._slots[iy_b, ix_b] < 0
        if not absent.any():
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
        width = self._slots.shape[1]
        codes = np.unique(iy_b[absent] * width + ix_b[absent])
        return codes // width, codes % width

    def _build(self, iy: IntArray, ix: IntArray) -> None:
        """Tables of the panels at ``_slots`` indices (iy, ix), stored and indexed."""
        if len(iy) == 0:
            return
        ox, oy = self.cmap.origin
        ky = (iy + self._first[0]).astype(np.float64)
        kx = (ix + self._first[1]).astype(np.float64)
        centres = np.stack([ox + (kx + 0.5) * self.side[0], oy + (ky + 0.5) * self.side[1]], -1)
        tables = self._direct(
            self.cmap,
            centres,
            self._nodes * self.side[0],
            self._nodes * self.side[1],
            self.sd[0],
            self.sd[1],
        )
        need = self._count + len(iy)
        if need > len(self._store):
            store = np.empty((max(need, 2 * len(self._store), 16), self.n, self.n))
            store[: self._count] = self._store[: self._count]
            self._store = store
        self._store[self._count : need] = tables
        self._slots[iy, ix] = np.arange(self._count, need)
        self._count = need

    def grid(self, centres: FloatArray, offsets_x: FloatArray, offsets_y: FloatArray) -> FloatArray:
        """S at ``c_k + (a, b)`` for every centre and pair of offsets → (K, len(oy), len(ox)),
        like ``gaussian_cost.grid_expected_costs``: the panels each centre's offsets reach
        (built now if missing), each interpolated at the queries inside it by two matrix
        products ``W_y·T·W_xᵀ`` (one batched product over every centre and panel)."""
        c = np.asarray(centres, dtype=np.float64).reshape(-1, 2)
        offsets_x = np.asarray(offsets_x, dtype=np.float64)
        offsets_y = np.asarray(offsets_y, dtype=np.float64)
        px, ux, py, uy, x_lo, y_lo, span_x, span_y = self._spans(c, offsets_x, offsets_y)
        iy, ix = self._lattice(x_lo, y_lo, span_x, span_y)
        self._build(*self._missing(iy, ix))
        which = self._slots[iy, ix]  # (K, span_y, span_x) store slots
        n = self.n
        k_count = len(c)
        # Each axis' queries binned per (centre, panel): Lagrange rows padded to the fullest
        # panel (zero rows add nothing), and where each query's value lands.
        wx, rel_x, slot_x = _binned_weights(n, px - x_lo[:, None], ux, span_x)
        wy, rel_y, slot_y = _binned_weights(n, py - y_lo[:, None], uy, span_y)
        out = np.empty((k_count, len(offsets_y), len(offsets_x)))
        # In pieces of centres whose gathered panels stay within _PIECE elements.
        step = max(1, _PIECE // (span_y * span_x * n * n))
        for s in range(0, k_count, step):
            g = slice(s, s + step)
            tables = self._store[which[g]]  # (k, Sy, Sx, n_y, n_x)
            # x first, then y, per panel: (k, Sy, Sx, n_y, a) then (k, Sy, Sx, b, a).
            along_x = np.matmul(tables, np.swapaxes(wx[g], -1, -2)[:, None])
            blocks = np.matmul(wy[g][:, :, None], along_x)
            kk = np.arange(blocks.shape[0])[:, None, None]
            out[g] = blocks[
                kk,
                rel_y[g][:, :, None],
                rel_x[g][:, None, :],
                slot_y[g][:, :, None],
                slot_x[g][:, None, :],
            ]
        return out

    def at(self, means: FloatArray) -> FloatArray:
        """S at scattered means (G, 2) → (G,): each mean's panel (built now if missing)
        interpolated there.  The means are sorted by panel and cut into slots of at most
        ``_SLOT`` means of one panel, so that each slot is one row of a batched product
        ``W_y·T`` (a panel is read once per slot, not once per mean)."""
        mu = np.asarray(means, dtype=np.float64).reshape(-1, 2)
        g = len(mu)
        if g == 0:
            return np.zeros(0)
        px, ux = self._locate(mu[:, 0], 0)
        py, uy = self._locate(mu[:, 1], 1)
        iy, ix = self._lattice(px, py, 1, 1)
        iy, ix = iy[:, 0, 0], ix[:, 0, 0]
        self._build(*self._missing(iy, ix))
        slot = self._slots[iy, ix]
        order = np.argsort(slot, kind="stable")
        ordered = slot[order]
        start = np.flatnonzero(np.r_[True, ordered[1:] != ordered[:-1]])
        rank = np.arange(g) - np.repeat(start, np.diff(np.r_[start, g]))
        first = np.flatnonzero(rank % _SLOT == 0)  # each slot's first mean (sorted order)
        marker = np.zeros(g, dtype=np.int64)
        marker[first] = 1
        chunk = np.cumsum(marker) - 1  # each sorted mean's slot (ascending)
        within = rank % _SLOT
        n = self.n
        out = np.empty(g)
        # Blocks of _SLOTS_PER_BLOCK slots, so that the padded weights and the panels they
        # read stay in cache (a whole call's would be tens of MB for a million means).
        for s in range(0, len(first), _SLOTS_PER_BLOCK):
            lo = first[s]
            hi = first[s + _SLOTS_PER_BLOCK] if s + _SLOTS_PER_BLOCK < len(first) else g
            k = min(_SLOTS_PER_BLOCK, len(first) - s)
            c, w = chunk[lo:hi] - s, within[lo:hi]
            wy = np.zeros((k, _SLOT, n))
            wx = np.zeros((k, _SLOT, n))
            wy[c, w] = lagrange_weights(n, uy[order[lo:hi]])
            wx[c, w] = lagrange_weights(n, ux[order[lo:hi]])
            rows = np.matmul(wy, self._store[ordered[first[s : s + k]]])  # (k, slot, n_x)
            out[order[lo:hi]] = np.einsum("ksa,ksa->ks", rows, wx)[c, w]
        return out

    def point_cost(self, means: FloatArray) -> tuple[float, float]:
        """Work of ``at`` in the units of ``cost``: the panels still missing and the
        per-mean interpolation (a slot row of n² products, and the weights)."""
        mu = np.asarray(means, dtype=np.float64).reshape(-1, 2)
        if len(mu) == 0:
            return 0.0, 0.0
        px = self._locate(mu[:, 0], 0)[0]
        py = self._locate(mu[:, 1], 1)[0]
        iy, ix = self._lattice(px, py, 1, 1)
        miss_y = self._missing(iy[:, 0, 0], ix[:, 0, 0])[0]
        r = self.cmap.resolution
        ny, nx = self.cmap.shape
        wx = min(nx, self.side[0] / r + 17 * self.sd[0] / r)
        wy = min(ny, self.side[1] / r + 17 * self.sd[1] / r)
        build = self.n * (len(np.unique(miss_y)) * wy * nx + len(miss_y) * wx * self.n)
        return float(build), float(_INTERP_FACTOR * len(mu) * self.n * (self.n + 4))

    def cost(
        self, centres: FloatArray, offsets_x: FloatArray, offsets_y: FloatArray
    ) -> tuple[float, float]:
        """Work (cell products) of ``grid`` for these queries: building the panels still
        missing (each a direct table of n² means), and the interpolation products."""
        c = np.asarray(centres, dtype=np.float64).reshape(-1, 2)
        x_lo, y_lo, span_x, span_y = self._spans(c, offsets_x, offsets_y)[4:]
        miss_y = self._missing(*self._lattice(x_lo, y_lo, span_x, span_y))[0]
        r = self.cmap.resolution
        ny, nx = self.cmap.shape
        wx = min(nx, self.side[0] / r + 17 * self.sd[0] / r)
        wy = min(ny, self.side[1] / r + 17 * self.sd[1] / r)
        # (the direct rule shares A_y·M' along a row of panels: ``_grid_direct_rows``)
        n_rows = len(np.unique(miss_y))
        build = self.n * (n_rows * wy * nx + len(miss_y) * wx * self.n)
        # Per centre and panel the products W_y·T·W_xᵀ with the queries padded to the
        # fullest panel (about an even share of each axis, plus one).
        most_x = -(-len(offsets_x) // span_x) + 1
        most_y = -(-len(offsets_y) // span_y) + 1
        n = self.n
        query = len(c) * span_x * span_y * most_x * n * (n + most_y)
        return float(build), float(_INTERP_FACTOR * query)


def _binned_weights(
    n: int, rel: IntArray, u: FloatArray, span: int
) -> tuple[FloatArray, IntArray, IntArray]:
    """Lagrange rows of the queries of each centre binned by panel: ``w`` (K, span, most, n)
    with query a of centre k in row ``slot[k, a]`` of panel ``rel[k, a]`` (``most``: the
    fullest panel's count; the other rows zero), and ``rel``, ``slot`` (K, A)."""
    k_count, a_count = rel.shape
    key = (np.arange(k_count)[:, None] * span + rel).ravel()
    counts = np.bincount(key, minlength=k_count * span)
    order = np.argsort(key, kind="stable")
    first = np.cumsum(counts) - counts
    slot = np.empty(key.size, dtype=np.int64)
    slot[order] = np.arange(key.size) - first[key[order]]
    most = int(counts.max())
    w = np.zeros((k_count * span, most, n))
    w[key, slot] = lagrange_weights(n, u.ravel())
    return w.reshape(k_count, span, most, n), rel, slot.reshape(k_count, a_count)


#: Elements of one gathered piece in ``SmoothedMap.grid``.
_PIECE = 1 << 21
#: Means of one panel per row of ``SmoothedMap.at``'s batched product, and rows per block.
_SLOT = 32
_SLOTS_PER_BLOCK = 256
#: Relative cost of an interpolation product (small batched matrix products) against a
#: cell product of a table's matrix product.
_INTERP_FACTOR = 2.0


def smoothed_map(cmap: CostMap, sx: float, sy: float, direct: DirectRule) -> SmoothedMap:
    """The map's :class:`SmoothedMap` for ``diag(sx², sy²)``, kept on the map object in an
    LRU bounded by ``CACHE_BYTES`` (a service that keeps its map object keeps the panels
    across robots and calls)."""
    cache: OrderedDict[tuple[float, float], SmoothedMap] = cmap.__dict__.setdefault(
        "_smoothed_maps", OrderedDict()
    )
    key = (float(sx), float(sy))
    if key in cache:
        cache.move_to_end(key)
        return cache[key]
    total = sum(s.nbytes for s in cache.values())
    while cache and total > CACHE_BYTES:
        total -= cache.popitem(last=False)[1].nbytes
    cache[key] = SmoothedMap(cmap, sx, sy, direct)
    return cache[key]
