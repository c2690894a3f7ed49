"""Fast exact localization (spec voa-model.md §6) for noise that does not depend on the
direction driven and is axis-aligned: ``Q = diag(qx, qy)`` in the world frame (or the
paper's isotropic ``ΔΣ·I₂`` in either frame).

Every length here is in units of the plan's step length ``s`` (``engine.in_step_units``
expresses the problem so: lengths ×1/s, variances ×1/s²), so a corrective step has length
1 and ``m' = round(r)`` for ``x_l`` at distance r from ``p_l`` (the spec's ``round(d / s)``).

Then every kernel of §6 is an integer multiple of Q: corrective step j has ``j·Q`` and
step j of the resumed plan after ``m'`` corrective steps has ``m'·Q + Σ_{l→l+j} = (m'+j)·Q``.
The outer expectation over ``x_l ~ N(p_l, Σ_l)`` is the same polar quadrature around
``p_l`` as the general rule in ``engine.py`` — Gauss–Legendre in r, the trapezoid rule in θ,
truncated at the same radius — but organised so the map is touched far less often:

* **Resumed plan.**  After ``m' = n`` corrective steps the agent stands at
  ``p_l + (r − n)·e(θ)``, within ½ step of ``p_l``, so the mean of resumed step j lies in the
  square ``p_{l+j} + [−½, ½]²``.  ``S_K(y) = E M(N(y, K·Q))`` is smooth there (its spectrum
  falls like ``exp(−σ_K²|ξ|²/2)``), so it is replaced by its tensor Chebyshev interpolant
  on that square (``chebyshev_nodes``, N² values from two matrix products, see
  ``gaussian_cost.grid_expected_costs``); N is picked per K from the interpolation error
  bound ``_interpolation_error``.  The tables ``S_K`` on the square around ``p_k`` do not
  depend on the candidate, so all candidates share them; the outer density enters only
  through N×N weight matrices (the polar rule applied to the Lagrange basis), whose
  polar rule can be made fine at almost no cost.
* **Corrective path.**  Step j is at ``p_l + (r − j)·e(θ)`` for ``r ≥ j − ½`` (all annuli
  with ``m' ≥ j``): a smooth function of (r, θ) on the whole range, so it gets its own
  radial Gauss–Legendre panels (no break at the annulus edges) and, on the circle of
  radius ``|r − j|`` that its means sweep, only as many θ nodes as a kernel of s.d.
  ``σ_j`` needs there (``_corrective_angles``).

**Isotropic outer density** (``Σ_l = σ_l²·I``, e.g. the paper's setting with a zero
initial belief) takes faster rules for both parts, built on exact circle integrals of the
Chebyshev interpolants (section "isotropic outer density" below):

* resumed plan: the same tables, integrated against ``φ_l(r)·r`` in r only (the θ-sum of
  the weight matrices is replaced by exact circle integrals);
* corrective path: far from ``p_l`` the trapezoid rule on a lattice shared by all
  candidates (one ``grid_expected_costs`` call per step j), near ``p_l`` (the 1/|z|
  singularity of the corrective position's density and the wrapped part of annulus j)
  the circle integrals of an interpolant on a square around ``p_l``; an erfc ramp of
  ``RAMP_SDS``·σ_j splits the two.

Error per kernel and level, relative to ``max|M'|`` times the mass: ``ε = TABLE_EPS·0.01^level``
for the lattice's aliasing (the integrand's spectrum at 2π/h) and the radial rules, and the
ε of level ``max(level, 1)`` (``_table_level``) for every interpolant
(``_interpolation_error``) and for the ramp's tails (½ erfc τ = ε); the outer truncation at
``R`` is the same as the polar rule's.

The rule is indexed by ``level``; ``engine._localization_exact`` refines it until two
levels agree to the requested tolerance.  Levels 0 and 1 share their tables (resumed-plan
and near-box interpolants, each within its proven bound at level 1's ε): the tables are
most of the work, and a level-0 rule with its own coarser tables would cost nearly as much
as level 1 for an answer that is thrown away.  So the check between them compares the
quadrature rules (lattices, radial and angular nodes); from level 2 on the tables are
refined too.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.special import erfc, erfcinv

from coordinator.voa.gaussian_cost import (
    expected_costs,
    grid_expected_costs,
    mixture_nodes,
    mixture_split,
    shared_diagonal_costs,
)
from robots.model.costmap import CostMap

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: Target of the interpolation error bound per resumed kernel at level 0, relative to
#: ``max|M'|``; each level divides it by 100.
TABLE_EPS = 1e-9
#: Radial Gauss–Legendre panels of the corrective terms span this many kernel s.d.
PANEL_SDS = 3.5


@dataclass(frozen=True)
class StepQ:
    """The per-step noise ``Q`` when it is the same for every step (world frame, or isotropic
    in any frame) and positive definite: every kernel of §6 is then ``K·Q`` for an integer K.

    A diagonal Q gives separable kernels.  A correlated one is split as in
    ``gaussian_cost._mixture``, ``Q = D + v vᵀ`` with D diagonal, so ``N(μ, K·Q)`` is the
    mixture over t ~ N(0, 1) of ``N(μ + t·√K·v, K·D)``: every table of a kernel is a weighted
    sum of separable tables on shifted grids (trapezoid nodes in t, aliasing below 1e-13
    of ``max|M'|``).  Sizing rules use the smallest s.d. of ``K·Q``, which bounds the
    smoothness of ``E M(N(·, K·Q))`` in every direction."""

    q: FloatArray  # (2, 2)
    #: Smallest eigenvalue of Q.
    smallest: float
    #: s.d. of the separable part per unit K (Q's own when diagonal, else D's)
    sd: tuple[float, float]
    #: Mixture direction v per unit K, and trapezoid nodes t with weights (empty if diagonal).
    v: FloatArray
    t: FloatArray
    w: FloatArray

    @classmethod
    def of(cls, q: FloatArray) -> StepQ:
        q = np.asarray(q, dtype=np.float64)
        smallest = float(np.linalg.eigvalsh(q)[0])
        a, b, c = float(q[0, 0]), float(q[0, 1]), float(q[1, 1])
        if b == 0.0:
            return cls(
                q, smallest, (math.sqrt(a), math.sqrt(c)), np.zeros(2), np.zeros(0), np.zeros(0)
            )
        sx, sy, vx, vy, step, half = mixture_split(np.array([a]), np.array([b]), np.array([c]))
        t, w = mixture_nodes(step, half)[1:]
        return cls(q, smallest, (float(sx[0]), float(sy[0])), np.array([vx[0], vy[0]]), t, w)

    @property
    def diagonal(self) -> bool:
        return self.t.size == 0

    def grid_costs(
        self,
        cmap: CostMap,
        centres: FloatArray,
        offsets_x: FloatArray,
        offsets_y: FloatArray,
        k: float,
    ) -> FloatArray:
        """``E M(N(c + (a, b), k·Q))`` on the tensor grid of offsets around every centre,
        like ``grid_expected_costs``."""
        sx, sy = math.sqrt(k) * self.sd[0], math.sqrt(k) * self.sd[1]
        if self.diagonal:
            return grid_expected_costs(cmap, centres, offsets_x, offsets_y, sx, sy)
        # Every shifted copy of every centre in one call, then the weighted sum over t.
        shift = math.sqrt(k) * self.v
        shifted = centres[:, None, :] + self.t[None, :, None] * shift
        tables = grid_expected_costs(cmap, shifted.reshape(-1, 2), offsets_x, offsets_y, sx, sy)
        tables = tables.reshape(len(centres), self.t.size, len(offsets_y), len(offsets_x))
        return np.asarray(np.einsum("ptyx,t->pyx", tables, self.w), dtype=np.float64)

    def point_costs(self, cmap: CostMap, means: FloatArray, k: FloatArray) -> FloatArray:
        """``E M(N(μ_g, k_g·Q))`` for means (G, 2) and multiples k (G,)."""
        if self.diagonal:
            # Means of one multiple share a covariance: ``shared_diagonal_costs`` may take
            # them from the map's smoothed map for it (many means of wide kernels).
            out = np.empty(len(means))
            values, inverse = np.unique(k, return_inverse=True)
            inverse = inverse.ravel()
            for u, kk in enumerate(values):
                sel = np.flatnonzero(inverse == u)
                root = math.sqrt(float(kk))
                out[sel] = shared_diagonal_costs(
                    cmap, means[sel], root * self.sd[0], root * self.sd[1]
                )
            return out
        return expected_costs(cmap, means, k[:, None, None] * self.q)


@dataclass(frozen=True)
class OuterDensity:
    """``x_l ~ N(p_l, Σ_l)`` in polar coordinates around ``p_l``, truncated as in §6's
    rule: annuli of constant ``m' = round(r)`` up to ``OUTER_SIGMAS`` s.d. (+ ½), r in
    steps."""

    step: int
    centre: FloatArray
    inv: FloatArray  # Σ_l⁻¹
    norm: float  # 1 / (2π √det Σ_l)
    lam: FloatArray  # eigenvalues of Σ_l, ascending
    #: (n, r_lo, r_hi) per annulus
    annuli: list[tuple[int, float, float]]

    @property
    def radius(self) -> float:
        return self.annuli[-1][2]

    def density(self, r: FloatArray, cos: FloatArray, sin: FloatArray) -> FloatArray:
        """``φ_l(r·e(θ))`` from r and e(θ) = (cos, sin)."""
        a, b, c = self.inv[0, 0], self.inv[0, 1], self.inv[1, 1]
        quad = r * r * (a * cos * cos + 2 * b * cos * sin + c * sin * sin)
        return self.norm * np.exp(-0.5 * quad)

    def angular_modes(self, r: float) -> int:
        """θ nodes the anisotropy of φ_l needs on the circle of radius r: in Σ_l's eigenbasis
        φ_l ∝ exp(−a·cos 2θ'), a = r²(1/λ₀ − 1/λ₁)/4, whose Fourier coefficients are the
        Bessel I_k(a), negligible beyond k ≈ a + 6√a + 6 (modes 2k)."""
        return int(self.angular_modes_at(np.array([r]))[0])

    def angular_modes_at(self, r: FloatArray) -> IntArray:
        """``angular_modes`` for every radius in r."""
        a = 0.25 * r * r * (1.0 / self.lam[0] - 1.0 / self.lam[1])
        modes = np.ceil(2 * (a + 6 * np.sqrt(np.maximum(a, 0.0)) + 6)).astype(np.int64)
        return np.where(a <= 1e-12, 0, modes)


def outer_density(
    step: int, centre: FloatArray, cov: FloatArray, outer_sigmas: float
) -> OuterDensity:
    """The truncated polar description of N(p_l, Σ_l); Σ_l must have full rank."""
    lam = np.asarray(np.linalg.eigvalsh(cov), dtype=np.float64)
    r_max = outer_sigmas * math.sqrt(lam[1])
    annuli = []
    for n in range(math.floor(r_max + 0.5) + 1):
        lo, hi = (0.0, 0.5) if n == 0 else (n - 0.5, n + 0.5)
        annuli.append((n, lo, min(hi, r_max + 0.5)))
    inv = np.asarray(np.linalg.inv(cov), dtype=np.float64)
    norm = 1.0 / (2 * math.pi * math.sqrt(float(np.linalg.det(cov))))
    return OuterDensity(step, np.asarray(centre, dtype=np.float64), inv, norm, lam, annuli)


def expected_after(
    cmap: CostMap,
    points: FloatArray,
    q: StepQ,
    outers: list[OuterDensity],
    level: int,
    tables: TableCache | None = None,
) -> FloatArray:
    """``E_{x_l}[G(x_l)]`` of §6 (corrective path plus resumed plan) per candidate.

    ``tables`` (optional, a fresh dict per map, plan and noise) keeps the resumed-plan
    tables between calls: a kernel whose table size is the same at two levels (large
    kernels) has the very same table at both, so a refinement reuses it.

    Isotropic outer densities (Σ_l ∝ I, e.g. the paper's setting) take the circle-integral
    rules ``_corrective_isotropic`` and ``_resumed_isotropic``; the others the polar rules
    ``_corrective`` and ``_resumed``."""
    out = np.zeros(len(outers))
    iso = [c for c, o in enumerate(outers) if _isotropic(o)]
    other = [c for c, o in enumerate(outers) if not _isotropic(o)]
    if iso:
        sel = [outers[c] for c in iso]
        out[iso] = _corrective_isotropic(cmap, q, sel, level, tables) + _resumed_isotropic(
            cmap, points, q, sel, level, tables
        )
    if other:
        sel = [outers[c] for c in other]
        out[other] = _corrective(cmap, q, sel, level) + _resumed(
            cmap, points, q, sel, level, tables
        )
    return out


# --- resumed plan: shared interpolation tables ---------------------------------------------


def chebyshev_nodes(n: int) -> FloatArray:
    """Chebyshev points of the first kind on [−½, ½]."""
    return 0.5 * np.cos((2 * np.arange(n) + 1) * np.pi / (2 * n))


def lagrange_basis(n: int, x: FloatArray) -> FloatArray:
    """Values (n, len(x)) at x ∈ [−½, ½] (clipped to it) of the Lagrange basis of
    ``chebyshev_nodes(n)``, by the barycentric formula with the nodes' weights
    ``(−1)^a sin((2a+1)π/2n)`` (numerically stable for Chebyshev points; one vectorised pass,
    no recurrence); a point on a node gets that node's unit row."""
    y = np.clip(np.asarray(x, dtype=np.float64).ravel(), -0.5, 0.5)
    nodes, weights = _barycentric(n)
    diff = y[:, None] - nodes[None, :]
    exact = diff == 0.0
    terms = weights / np.where(exact, 1.0, diff)
    out = terms / terms.sum(axis=1, keepdims=True)
    hit = exact.any(axis=1)
    if hit.any():
        out[hit] = exact[hit]
    return np.ascontiguousarray(out.T)


@functools.lru_cache(maxsize=64)
def _barycentric(n: int) -> tuple[FloatArray, FloatArray]:
    """Nodes and barycentric weights of ``lagrange_basis`` (cached, read-only)."""
    nodes = chebyshev_nodes(n)
    a = np.arange(n)
    weights = np.asarray((-1.0) ** a * np.sin((2 * a + 1) * np.pi / (2 * n)), dtype=np.float64)
    nodes.setflags(write=False)
    weights.setflags(write=False)
    return nodes, weights


def _interpolation_error(n: int, sigma: float) -> float:
    """Bound on the Chebyshev interpolation error of ``S_K`` on a unit square, relative to
    ``max|M'|``: a Fourier mode ξ of the map, damped by ``exp(−σ²ξ²/2)``, is interpolated
    with error ≤ 2|J_n(ξ/2)| ≤ 2(ξ/4)ⁿ/n!; the worst ξ is √n/σ.  Both axes count."""
    return float(4 * (math.sqrt(n) / (4 * sigma)) ** n * math.exp(-n / 2) / math.factorial(n))


def _table_level(level: int) -> int:
    """The level whose ε the interpolation tables of ``level`` meet (module docstring)."""
    return max(level, 1)


def _table_size(sigma: float, level: int) -> int:
    """Interpolation-table size N for kernels of s.d. ``sigma`` at ``level`` (at most 40)."""
    return min(40, _box_size(sigma, TABLE_EPS * 0.01 ** _table_level(level)))


def _resumed(
    cmap: CostMap,
    points: FloatArray,
    q: StepQ,
    outers: list[OuterDensity],
    level: int,
    tables: TableCache | None = None,
) -> FloatArray:
    """``Σ_j E[S_{(m'+j)Q}(p_{l+j} + y_{m'} − p_l)]`` per candidate, with ``S_K`` on the
    square around ``p_k`` replaced by its N×N Chebyshev interpolant (module docstring)."""
    terms = _resumed_terms(points, outers, q.smallest, level)
    weights = {size: _annulus_weights(outers, size, level) for size in set(terms.sizes.values())}
    total = np.zeros(len(outers))
    for size, group, table, inverse in _resumed_tables(cmap, points, q, terms, tables):
        w = weights[size][terms.cand[group], terms.annulus[group]]  # (G, N_y, N_x)
        contrib = np.einsum("gab,gab->g", w, table[inverse])
        total += np.bincount(terms.cand[group], weights=contrib, minlength=len(outers))
    return total


@dataclass(frozen=True)
class _ResumedTerms:
    """Every (candidate, annulus n, resumed step j) of the resumed plan: kernel K = n + j at
    point k = l + j, and the Chebyshev table size each kernel needs."""

    cand: NDArray[np.int64]
    annulus: NDArray[np.int64]
    point: NDArray[np.int64]
    kernel: NDArray[np.int64]
    sizes: dict[int, int]


def _resumed_terms(
    points: FloatArray, outers: list[OuterDensity], q_min: float, level: int
) -> _ResumedTerms:
    m = len(points) - 1
    cand, ann, k_pt = [], [], []
    for c, o in enumerate(outers):
        ns = np.array([a[0] for a in o.annuli])
        js = np.arange(1, m - o.step + 1)
        nn, jj = np.meshgrid(ns, js, indexing="ij")
        cand.append(np.full(nn.size, c))
        ann.append(nn.ravel())
        k_pt.append(o.step + jj.ravel())
    c_all = np.concatenate(cand)
    n_all = np.concatenate(ann)
    k_all = np.concatenate(k_pt)
    kern = n_all + (k_all - np.array([o.step for o in outers])[c_all])
    sizes = {int(kk): _table_size(math.sqrt(kk * q_min), level) for kk in np.unique(kern)}
    return _ResumedTerms(c_all, n_all, k_all, kern, sizes)


#: Resumed-plan tables by (kernel K, table size, points): see ``expected_after``.
#: ... and near-box circle integrals by (−j, table size, centres and box side).
TableCache = dict[tuple[int, int, bytes], FloatArray]


def _resumed_tables(
    cmap: CostMap,
    points: FloatArray,
    q: StepQ,
    terms: _ResumedTerms,
    tables: TableCache | None = None,
) -> Iterator[tuple[int, NDArray[np.int64], FloatArray, NDArray[np.int64]]]:
    """Per kernel K: its table size, the terms using it, ``S_K`` on the Chebyshev grid of
    each distinct point's square (P, N, N), and each term's index into those tables."""
    order = np.argsort(terms.kernel, kind="stable")
    bounds = np.flatnonzero(np.diff(terms.kernel[order])) + 1
    for group in np.split(order, bounds):
        kk = int(terms.kernel[group[0]])
        size = terms.sizes[kk]
        nodes = chebyshev_nodes(size)
        pts, inverse = np.unique(terms.point[group], return_inverse=True)
        key = (kk, size, pts.tobytes())
        if tables is not None and key in tables:
            table = tables[key]
        else:
            table = q.grid_costs(cmap, points[pts], nodes, nodes, kk)
            if tables is not None:
                tables[key] = table
        yield size, group, table, inverse


def _annulus_weights(outers: list[OuterDensity], size: int, level: int) -> FloatArray:
    """``W[c, n]`` (C, n_max+1, N, N): the outer density's polar rule over annulus n of
    candidate c applied to the tensor Lagrange basis at the offset ``y = (r − n)·e(θ)``, so
    that ``⟨W[c, n], S_K(p_k + ξ)⟩`` is that annulus' share of ``E[S_K(p_k + y)]``.

    The integrand is a polynomial of degree < N per axis times φ_l: Gauss–Legendre with
    N + 4 nodes in r and 2N + 2 trapezoid nodes in θ (the product of two basis functions
    has trigonometric degree 2N − 2; plus what φ_l's anisotropy needs) integrate it to
    rounding error."""
    n_ann = max(len(o.annuli) for o in outers)
    out = np.zeros((len(outers), n_ann, size, size))
    gx, gw = np.polynomial.legendre.leggauss(size + 4 + 2 * level)
    for c, o in enumerate(outers):
        n_theta = 2 * size + 2 + 2 * level + o.angular_modes(o.radius)
        theta = (np.arange(n_theta) + 0.5) * (2 * np.pi / n_theta)
        cos, sin = np.cos(theta), np.sin(theta)
        ann = np.array(o.annuli)
        n, lo, hi = ann[:, 0], ann[:, 1], ann[:, 2]
        r = lo[:, None] + (hi - lo)[:, None] * 0.5 * (gx + 1)  # (A, R)
        wr = (hi - lo)[:, None] * 0.5 * gw
        dens = o.density(r[:, :, None], cos, sin)  # (A, R, T)
        w = (wr * r)[:, :, None] * dens * (2 * np.pi / n_theta)
        # Offsets along e(θ); every full annulus n ≥ 1 has the same ones, so the basis is
        # evaluated once per distinct row.
        s = (lo - n)[:, None] + (hi - lo)[:, None] * 0.5 * (gx + 1)
        rows, which = np.unique(s, axis=0, return_inverse=True)
        for u, row in enumerate(rows):
            sel = np.flatnonzero(which.ravel() == u)
            lx = lagrange_basis(size, np.outer(row, cos).ravel()).reshape(size, len(row), -1)
            ly = lagrange_basis(size, np.outer(row, sin).ravel()).reshape(size, len(row), -1)
            # Σ_{r,t} ly[y,r,t]·w[a,r,t]·lx[x,r,t] as one batched BLAS product per row.
            weighted = ly.reshape(size, 1, -1) * w[sel].reshape(1, len(sel), -1)
            out[c, sel] = np.matmul(weighted.transpose(1, 0, 2), lx.reshape(size, -1).T)
    return out


# --- corrective path: direct polar rule, one kernel per step --------------------------------


def _corrective_angles(rho: FloatArray, sigma: float, level: int) -> IntArray:
    """Trapezoid nodes on the circle of radius ρ swept by a kernel of s.d. σ: its Fourier
    modes in θ are Bessel J_k(ρ|ξ|) damped by exp(−σ²ξ²/2), negligible for k well above
    ``ρ·√(2 ln 1/ε)/σ``."""
    gain = 4.0 + 1.5 * level
    return np.ceil(gain * np.abs(rho) / sigma).astype(np.int64) + 6 + 4 * level


def _corrective(cmap: CostMap, q: StepQ, outers: list[OuterDensity], level: int) -> FloatArray:
    """``E[Σ_{j ≤ m'} S_{jQ}(x_l + j·u)]`` per candidate: for each j the region r ≥ j − ½
    (where m' ≥ j) in radial Gauss–Legendre panels of ``PANEL_SDS`` s.d., and on each
    radius the θ nodes ``_corrective_angles`` of the circle of means it sweeps."""
    q_min = q.smallest
    gx, gw = np.polynomial.legendre.leggauss(6 + 2 * level)
    means, weights, owner, sds = [], [], [], []
    for c, o in enumerate(outers):
        r_hi = o.radius
        sd_outer = math.sqrt(o.lam[0])
        for j in range(1, len(o.annuli)):
            sigma = math.sqrt(j * q_min)
            lo = j - 0.5
            panels = max(1, int(np.ceil((r_hi - lo) / (PANEL_SDS * min(sigma, sd_outer)))))
            edges = np.linspace(lo, r_hi, panels + 1)
            half = 0.5 * np.diff(edges)
            r = (edges[:-1, None] + half[:, None] * (gx + 1)).ravel()
            wr = (half[:, None] * gw).ravel()
            # The density's anisotropy needs its modes at each node's own radius (they
            # grow like r²), the kernel's those of the circle its means sweep.
            counts = _corrective_angles(r - j, sigma, level) + o.angular_modes_at(r)
            idx = np.repeat(np.arange(len(r)), counts)
            start = np.cumsum(counts) - counts
            theta = (np.arange(idx.size) - start[idx] + 0.5) * (2 * np.pi / counts[idx])
            cos, sin = np.cos(theta), np.sin(theta)
            rr = r[idx]
            w = wr[idx] * rr * (2 * np.pi / counts[idx]) * o.density(rr, cos, sin)
            rho = rr - j
            means.append(o.centre + np.stack([rho * cos, rho * sin], -1))
            weights.append(w)
            owner.append(np.full(w.size, c))
            sds.append(np.full(w.size, float(j)))
    mu = np.concatenate(means)
    k = np.concatenate(sds)
    values = q.point_costs(cmap, mu, k)
    sums = np.bincount(
        np.concatenate(owner), weights=np.concatenate(weights) * values, minlength=len(outers)
    )
    return np.asarray(sums, dtype=np.float64)


# --- isotropic outer density: circle integrals of interpolants, shared lattices -----------
#
# When Σ_l = σ_l²·I the outer density depends on r only, so every term of §6 is an integral
# over radii of circle integrals ``A(ρ) = ∫₀^{2π} S(c + ρ·e(θ)) dθ`` of a kernel's expected
# cost around some centre c, against a radial weight.  Two tools do this without evaluating
# any Gaussian per candidate and quadrature node:
#
# * **Circle integrals of a Chebyshev interpolant.**  For the N×N tensor interpolant of S
#   on a square ``c + 2a·[−½, ½]²`` the circle integral at radius ρ ≤ a is a polynomial of
#   degree N − 1 in ``u = (ρ/2a)²`` (only even powers of cos θ, sin θ survive), so it is
#   known exactly from its values at N Chebyshev nodes in u ∈ [0, ¼]; those values are
#   ``⟨B(ρ_i), T⟩`` with the table T and the basis circle integrals B (``_circle_basis``,
#   the trapezoid rule with 2N nodes is exact for them).  Any radial weight w then enters
#   through the 1-D moments ``μ_i = ∫ w(ρ)·L_i(u(ρ)) dρ`` of the Lagrange basis in u.
#   The error is the interpolation error of S on the square (``_interpolation_error``).
# * **A shared lattice** (corrective steps far from p_l, below).


@functools.lru_cache(maxsize=64)
def _gauss_legendre(n: int) -> tuple[FloatArray, FloatArray]:
    """Gauss–Legendre nodes and weights on [−1, 1] (cached, read-only)."""
    x, w = np.polynomial.legendre.leggauss(n)
    x.setflags(write=False)
    w.setflags(write=False)
    return x, w


def _isotropic(o: OuterDensity) -> bool:
    return bool(o.lam[0] >= o.lam[1] * (1.0 - 1e-12))


@functools.lru_cache(maxsize=16)
def _circle_basis(n: int) -> FloatArray:
    """``B[i, b, a] = ∫₀^{2π} ℓ_b(ρ_i sin θ)·ℓ_a(ρ_i cos θ) dθ`` (n, n, n) for the Chebyshev
    basis on [−½, ½] and ``ρ_i = √u_i`` at the Chebyshev nodes u_i of [0, ¼]: exact by the
    trapezoid rule with 2n nodes (the integrand is a trigonometric polynomial of degree
    ≤ 2n − 2).  Read-only: shared by every call."""
    rho = np.sqrt(_u_nodes(n))
    n_theta = 2 * n
    theta = (np.arange(n_theta) + 0.5) * (2 * np.pi / n_theta)
    lx = lagrange_basis(n, np.outer(rho, np.cos(theta)).ravel()).reshape(n, n, n_theta)
    ly = lagrange_basis(n, np.outer(rho, np.sin(theta)).ravel()).reshape(n, n, n_theta)
    out = np.matmul(ly.transpose(1, 0, 2), lx.transpose(1, 2, 0)) * (2 * np.pi / n_theta)
    out.setflags(write=False)
    return np.asarray(out, dtype=np.float64)


def _u_nodes(n: int) -> FloatArray:
    """Chebyshev nodes of u = ρ² ∈ [0, ¼] (ρ in units of the table's side)."""
    return np.asarray((chebyshev_nodes(n) + 0.5) / 4.0, dtype=np.float64)


def _u_basis(n: int, u: FloatArray) -> FloatArray:
    """Lagrange basis (n, len(u)) of ``_u_nodes(n)`` at u ∈ [0, ¼]."""
    return lagrange_basis(n, 4.0 * u - 0.5)


def _circle_integrals(tables: FloatArray) -> FloatArray:
    """(G, n) circle integrals at the radii of ``_circle_basis`` of (G, n, n) tables."""
    g, n = tables.shape[0], tables.shape[1]
    basis = _circle_basis(n).reshape(n, n * n)
    return np.asarray(tables.reshape(g, n * n) @ basis.T, dtype=np.float64)


def _radial_density(o: OuterDensity, r: FloatArray) -> FloatArray:
    """φ_l at radius r for an isotropic outer density."""
    return np.asarray(o.norm * np.exp(-0.5 * r * r / o.lam[1]), dtype=np.float64)


def _resumed_isotropic(
    cmap: CostMap,
    points: FloatArray,
    q: StepQ,
    outers: list[OuterDensity],
    level: int,
    tables: TableCache | None = None,
) -> FloatArray:
    """``_resumed`` for isotropic outer densities: the same tables ``S_K`` on the unit square
    around ``p_k`` and the same interpolation error, but the outer expectation over annulus
    n of candidate c is ``∫ φ_l(r)·r·A(|r − n|) dr`` with A the circle integral of the
    interpolant (exact, see above), by Gauss–Legendre in r with N + 4 + 2·level nodes (the
    integrand is a polynomial of degree 2N − 2 in r times φ_l·r)."""
    terms = _resumed_terms(points, outers, q.smallest, level)
    moments = {size: _annulus_moments(outers, size, level) for size in set(terms.sizes.values())}
    total = np.zeros(len(outers))
    for size, group, table, inverse in _resumed_tables(cmap, points, q, terms, tables):
        circles = _circle_integrals(table)  # (P, N)
        mu = moments[size][terms.cand[group], terms.annulus[group]]  # (G, N)
        contrib = np.einsum("gi,gi->g", mu, circles[inverse])
        total += np.bincount(terms.cand[group], weights=contrib, minlength=len(outers))
    return total


def _annulus_moments(outers: list[OuterDensity], size: int, level: int) -> FloatArray:
    """``μ[c, n, i] = ∫_{annulus n} φ_c(r)·r·L_i((r − n)²) dr`` (C, n_max+1, N)."""
    n_ann = max(len(o.annuli) for o in outers)
    out = np.zeros((len(outers), n_ann, size))
    gx, gw = _gauss_legendre(size + 4 + 2 * level)
    for c, o in enumerate(outers):
        ann = np.array(o.annuli)
        n, lo, hi = ann[:, 0], ann[:, 1], ann[:, 2]
        r = lo[:, None] + (hi - lo)[:, None] * 0.5 * (gx + 1)  # (A, R)
        wr = (hi - lo)[:, None] * 0.5 * gw * r * _radial_density(o, r)
        basis = _u_basis(size, ((r - n[:, None]) ** 2).ravel()).reshape(size, *r.shape)
        out[c, : len(ann)] = np.einsum("iar,ar->ai", basis, wr)
    return out


#: Width of the ramp between the near and the far corrective rule, in s.d. of the kernel.
RAMP_SDS = 0.6


def _level_eps(level: int) -> float:
    return TABLE_EPS * 0.01**level


def _corrective_isotropic(
    cmap: CostMap,
    q: StepQ,
    outers: list[OuterDensity],
    level: int,
    tables: TableCache | None = None,
) -> FloatArray:
    """``E[Σ_{j ≤ m'} S_{jQ}(x_l + j·u)]`` per candidate for isotropic outer densities.

    Corrective step j is at ``p_l + ρ·e`` with ρ = |r − j|: r = j + ρ (the main branch,
    ρ ≤ R − j) or r = j − ρ (the wrapped part of annulus j, ρ ≤ ½), so the term is
    ``∫ w_j(ρ)·A_j(ρ) dρ`` with ``w_j(ρ) = φ(j+ρ)(j+ρ)·[ρ ≤ R−j] + φ(j−ρ)(j−ρ)·[ρ ≤ ½]`` and
    A_j the circle integral of ``S_j = E M(N(·, jQ))`` around p_l — or, in the plane,
    ``∫ S_j(p_l + z)·w_j(|z|)/|z| dz``.  The main branch is split by the ramp
    ``χ(ρ) = ½ erfc((s_c − ρ)/δ)`` (δ = ``RAMP_SDS``·σ_j, s_c = τδ with ½ erfc τ = ε):

    * **far**, ``w·χ/|z|``: smooth (χ(0) ≤ ε removes the 1/|z|), so the trapezoid rule on
      a lattice of spacing h is spectrally accurate: its error is the integrand's spectrum
      at 2π/h, at most ``exp(−(2π/h)²/(2(1/σ_j² + 2/δ²)))`` (the kernel's Gaussian damping
      convolved with the ramp's); h is chosen so that this is below ε.  ``S_j`` on the
      lattice does not depend on the candidate: one ``grid_expected_costs`` call per j
      serves them all, and a candidate costs one weighted sum.
    * **near**, the wrapped part and ``w·(1 − χ)``: supported in ρ ≤ a = 2τδ, so it is the
      1-D integral of the exact circle integrals of the Chebyshev interpolant of ``S_j`` on
      the square ``p_l + [−a, a]²`` (error: the interpolation bound, ε).
    When the whole disc ρ ≤ R − j fits in the square (large j) there is no far part."""
    eps = _level_eps(level)
    # The near boxes and the ramp that bounds them are those of the table level, so that
    # levels 0 and 1 share the boxes (``tables``); the lattice is the level's own.
    eps_table = _level_eps(_table_level(level))
    tau = _erfc_quantile(eps_table)
    big_l = -math.log(eps) + 3.0
    q_min = q.smallest
    n_max = max(len(o.annuli) for o in outers) - 1
    total = np.zeros(len(outers))
    for j in range(1, n_max + 1):
        sigma = math.sqrt(j * q_min)
        delta = RAMP_SDS * sigma
        s_c = tau * delta
        a = 2 * tau * delta
        live = [c for c, o in enumerate(outers) if len(o.annuli) > j]
        size = _box_size(sigma / (2 * a), eps_table)
        nodes = 2 * a * chebyshev_nodes(size)
        centres = np.array([outers[c].centre for c in live])
        key = (-j, size, centres.tobytes() + np.float64(a).tobytes())
        if tables is not None and key in tables:
            circles = tables[key]
        else:
            circles = _circle_integrals(q.grid_costs(cmap, centres, nodes, nodes, j))
            if tables is not None:
                tables[key] = circles
        far = [c for c in live if outers[c].radius - j > a]
        total[live] += _near_sums([outers[c] for c in live], j, a, size, s_c, delta, circles, level)
        if not far:
            continue
        h = 2 * math.pi / math.sqrt(2 * big_l * (1 / sigma**2 + 2 / delta**2))
        lo = np.min([outers[c].centre - (outers[c].radius - j) for c in far], axis=0)
        hi = np.max([outers[c].centre + (outers[c].radius - j) for c in far], axis=0)
        ix = np.arange(math.floor(lo[0] / h), math.ceil(hi[0] / h) + 1)
        iy = np.arange(math.floor(lo[1] / h), math.ceil(hi[1] / h) + 1)
        xs, ys = h * ix, h * iy
        lattice = q.grid_costs(cmap, np.zeros((1, 2)), xs, ys, j)[0]
        for c in far:
            o = outers[c]
            reach = o.radius - j
            cx = slice(
                int(np.searchsorted(xs, o.centre[0] - reach)),
                int(np.searchsorted(xs, o.centre[0] + reach, side="right")),
            )
            cy = slice(
                int(np.searchsorted(ys, o.centre[1] - reach)),
                int(np.searchsorted(ys, o.centre[1] + reach, side="right")),
            )
            dx = xs[cx] - o.centre[0]
            dy = ys[cy] - o.centre[1]
            rho = np.add.outer(dy * dy, dx * dx)
            np.sqrt(rho, out=rho)
            r = rho + j
            # w(ρ)/ρ = φ(j + ρ)(j + ρ)/ρ, cut at ρ = R − j; φ's constant factor at the end.
            # (in place: these arrays are the bulk of the far rule's work)
            w = np.multiply(r, r)
            w *= -0.5 / o.lam[1]
            np.exp(w, out=w)
            w *= r
            w /= np.maximum(rho, 1e-300, out=r)
            np.copyto(w, 0.0, where=rho > reach)
            # The ramp differs from 1 (by more than ε) only in the square |Δ| < a.
            ry = slice(int(np.searchsorted(dy, -a)), int(np.searchsorted(dy, a)))
            rx = slice(int(np.searchsorted(dx, -a)), int(np.searchsorted(dx, a)))
            w[ry, rx] *= 0.5 * erfc((s_c - rho[ry, rx]) / delta)
            total[c] += h * h * o.norm * float(np.einsum("yx,yx->", w, lattice[cy, cx]))
    return total


def _erfc_quantile(eps: float) -> float:
    """τ with ½ erfc(τ) = eps."""
    return float(erfcinv(2 * eps))


def _box_size(sigma: float, eps: float) -> int:
    """Smallest even N ≥ 4 with ``_interpolation_error(N, σ) ≤ eps`` (in logarithms)."""
    n = 4
    while n < 400:
        log_err = (
            math.log(4) + n * math.log(math.sqrt(n) / (4 * sigma)) - n / 2 - math.lgamma(n + 1)
        )
        if log_err <= math.log(eps):
            break
        n += 2
    return n


def _near_sums(
    outers: list[OuterDensity],
    j: int,
    a: float,
    size: int,
    s_c: float,
    delta: float,
    circles: FloatArray,
    level: int,
) -> FloatArray:
    """``∫ w_near(ρ)·A(ρ) dρ`` per candidate (rows of ``circles``, the circle integrals of
    each one's interpolant at the nodes of ``_circle_basis``), for all candidates at once,
    with ``A_interp(ρ) = Σ_i A(ρ_i)·L_i((ρ/2a)²)``: Gauss–Legendre on [0, ½] for the
    wrapped part and on [0, min(a, R − j)] for the main branch times 1 − χ.  With A the
    circle integral of an N×N interpolant the integrand is a polynomial of degree 2N − 2
    in ρ times smooth factors (φ on the scale σ_l, the ramp on δ = a/(2τ)); N + 24 +
    4·level nodes.  The wrapped
    part's nodes are the same for every candidate, and so are the main branch's wherever
    it reaches the square's half-side a (all but the last steps): the basis is evaluated
    once per distinct set of nodes."""
    gx, gw = _gauss_legendre(size + 24 + 4 * level)
    norm = np.array([o.norm for o in outers])[:, None]
    lam = np.array([o.lam[1] for o in outers])[:, None]
    reach = np.array([o.radius for o in outers]) - j
    # Wrapped part of annulus j: r = j − ρ, ρ ∈ [0, ½] (annulus j always reaches r = j).
    rho = 0.25 * (gx + 1)
    r = j - rho
    w = 0.25 * gw * norm * np.exp(-0.5 * r * r / lam) * r  # (C, n)
    out = np.einsum("cn,cn->c", w, circles @ _u_basis(size, (rho / (2 * a)) ** 2))
    # Main branch ρ ∈ [0, min(a, R − j)], times 1 − χ where the far rule takes the rest.
    sel = np.flatnonzero(reach > 0)
    if len(sel) == 0:
        return np.asarray(out, dtype=np.float64)
    top = np.minimum(a, reach[sel])[:, None]
    rho = 0.5 * top * (gx + 1)  # (S, n)
    r = j + rho
    w = 0.5 * top * gw * norm[sel] * np.exp(-0.5 * r * r / lam[sel]) * r
    ramped = reach[sel] > a
    if ramped.any():
        w[ramped] *= 1.0 - 0.5 * erfc((s_c - rho[ramped]) / delta)
    # The basis once per distinct set of nodes (those reaching a all share one).
    rows, inverse = np.unique(top[:, 0], return_inverse=True)
    nodes = 0.5 * rows[:, None] * (gx + 1)
    basis = _u_basis(size, ((nodes / (2 * a)) ** 2).ravel()).reshape(size, len(rows), -1)
    per_node = np.einsum("ci,icn->cn", circles[sel], basis[:, inverse.ravel()])
    out[sel] += np.einsum("cn,cn->c", w, per_node)
    return np.asarray(out, dtype=np.float64)
