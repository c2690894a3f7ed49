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

from coordinator.costmap import CostMap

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
    diff = np.asarray(u, dtype=np.float64)[:, None] - nodes[None, :]
    exact = diff == 0.0
    safe = np.where(exact, 1.0, diff)
    terms = bary / safe
    out = terms / terms.sum(axis=1, keepdims=True)
    hit = exact.any(axis=1)
    if hit.any():
        out[hit] = exact[hit].astype(np.float64)
    return np.asarray(out, dtype=np.float64)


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
        self._panels: dict[tuple[int, int], FloatArray] = {}

    @property
    def nbytes(self) -> int:
        return len(self._panels) * self.n * self.n * 8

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

    @staticmethod
    def _keys(
        x_lo: IntArray, y_lo: IntArray, span_x: int, span_y: int
    ) -> tuple[list[tuple[int, int]], IntArray]:
        """The distinct panels (iy, ix) of every centre's sub-lattice of span_y × span_x
        panels, and each sub-lattice entry's index among them (K, span_y, span_x)."""
        iy = y_lo[:, None, None] + np.arange(span_y)[None, :, None]
        ix = x_lo[:, None, None] + np.arange(span_x)[None, None, :]
        # One integer code per panel (a 1-D unique is far cheaper than a row-wise one).
        x0, y0 = int(x_lo.min()), int(y_lo.min())
        width = int(x_lo.max()) - x0 + span_x
        codes, inverse = np.unique(((iy - y0) * width + (ix - x0)).ravel(), return_inverse=True)
        listed = [(int(c // width) + y0, int(c % width) + x0) for c in codes]
        return listed, inverse.reshape(len(x_lo), span_y, span_x)

    def _build(self, keys: list[tuple[int, int]]) -> None:
        if not keys:
            return
        ox, oy = self.cmap.origin
        k = np.array(keys, dtype=np.float64)
        centres = np.stack(
            [ox + (k[:, 1] + 0.5) * self.side[0], oy + (k[:, 0] + 0.5) * self.side[1]], axis=-1
        )
        tables = self._direct(
            self.cmap,
            centres,
            self._nodes * self.side[0],
            self._nodes * self.side[1],
            self.sd[0],
            self.sd[1],
        )
        for key, table in zip(keys, tables, strict=True):
            self._panels[key] = table

    def grid(self, centres: FloatArray, offsets_x: FloatArray, offsets_y: FloatArray) -> FloatArray:
        """S at ``c_k + (a, b)`` for every centre and pair of offsets → (K, len(oy), len(ox)),
        like ``gaussian_cost.grid_expected_costs``: the panels each centre's offsets reach
        (built now if missing), each interpolated at the queries inside it by two matrix
        products ``W_y·T·W_xᵀ`` (one batched product over every centre and panel)."""
        c = np.asarray(centres, dtype=np.float64).reshape(-1, 2)
        offsets_x = np.asarray(offsets_x, dtype=np.float64)
        offsets_y = np.asarray(offsets_y, dtype=np.float64)
        px, ux, py, uy, x_lo, y_lo, span_x, span_y = self._spans(c, offsets_x, offsets_y)
        listed, which = self._keys(x_lo, y_lo, span_x, span_y)
        self._build([key for key in listed if key not in self._panels])
        n = self.n
        k_count = len(c)
        # Each axis' queries binned per (centre, panel): Lagrange rows padded to the fullest
        # panel (zero rows add nothing), and where each query's value lands.
        wx, rel_x, slot_x = _binned_weights(n, px - x_lo[:, None], ux, span_x)
        wy, rel_y, slot_y = _binned_weights(n, py - y_lo[:, None], uy, span_y)
        stack = np.stack([self._panels[key] for key in listed])  # (U, n, n): [y node, x node]
        out = np.empty((k_count, len(offsets_y), len(offsets_x)))
        # In pieces of centres whose gathered panels stay within _PIECE elements.
        step = max(1, _PIECE // (span_y * span_x * n * n))
        for s in range(0, k_count, step):
            g = slice(s, s + step)
            tables = stack[which[g]]  # (k, Sy, Sx, n_y, n_x)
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

    def cost(
        self, centres: FloatArray, offsets_x: FloatArray, offsets_y: FloatArray
    ) -> tuple[float, float]:
        """Work (cell products) of ``grid`` for these queries: building the panels still
        missing (each a direct table of n² means), and the interpolation products."""
        c = np.asarray(centres, dtype=np.float64).reshape(-1, 2)
        x_lo, y_lo, span_x, span_y = self._spans(c, offsets_x, offsets_y)[4:]
        missing = [
            key for key in self._keys(x_lo, y_lo, span_x, span_y)[0] if key not in self._panels
        ]
        r = self.cmap.resolution
        ny, nx = self.cmap.shape
        wx = min(nx, self.side[0] / r + 17 * self.sd[0] / r)
        wy = min(ny, self.side[1] / r + 17 * self.sd[1] / r)
        # (the direct rule shares A_y·M' along a row of panels: ``_grid_direct_rows``)
        n_rows = len({key[0] for key in missing})
        build = self.n * (n_rows * wy * nx + len(missing) * wx * self.n)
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
