"""Fast exact localization (spec voa-model.md §6) for noise that does not depend on the
direction driven and is axis-aligned: ``Q = diag(qx, qy)`` in the world frame (or the
paper's isotropic ``ΔΣ·I₂`` in either frame).

Then every kernel of §6 is an integer multiple of Q: corrective step j has ``j·Q`` and
step j of the resumed plan after ``m'`` corrective steps has ``m'·Q + Σ_{l→l+j} = (m'+j)·Q``.
The outer expectation over ``x_l ~ N(p_l, Σ_l)`` is the same polar quadrature around
``p_l`` as the general rule in ``engine.py`` — Gauss–Legendre in r, the trapezoid rule in θ,
truncated at the same radius — but organised so the map is touched far less often:

* **Resumed plan.**  After ``m' = n`` corrective steps the agent stands at
  ``p_l + (r − n)·e(θ)``, within ½ m of ``p_l``, so the mean of resumed step j lies in the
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

The rule is indexed by ``level``; ``engine._localization_exact`` refines it until two
levels agree to the requested tolerance.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from coordinator.costmap import CostMap
from coordinator.gaussian_cost import diagonal_expected_costs, grid_expected_costs

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: Target of the interpolation error bound per resumed kernel at level 0, relative to
#: ``max|M'|``; each level divides it by 100.
TABLE_EPS = 1e-9
#: Radial Gauss–Legendre panels of the corrective terms span this many kernel s.d.
PANEL_SDS = 3.5


@dataclass(frozen=True)
class OuterDensity:
    """``x_l ~ N(p_l, Σ_l)`` in polar coordinates around ``p_l``, truncated as in §6's
    rule: annuli of constant ``m' = round(r)`` up to ``OUTER_SIGMAS`` s.d. (+ ½)."""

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
        a = 0.25 * r * r * (1.0 / self.lam[0] - 1.0 / self.lam[1])
        return 0 if a <= 1e-12 else int(np.ceil(2 * (a + 6 * np.sqrt(a) + 6)))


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
    q: tuple[float, float],
    outers: list[OuterDensity],
    level: int,
) -> FloatArray:
    """``E_{x_l}[G(x_l)]`` of §6 (corrective path plus resumed plan) per candidate."""
    return _corrective(cmap, q, outers, level) + _resumed(cmap, points, q, outers, level)


# --- resumed plan: shared interpolation tables ---------------------------------------------


def chebyshev_nodes(n: int) -> FloatArray:
    """Chebyshev points of the first kind on [−½, ½]."""
    return 0.5 * np.cos((2 * np.arange(n) + 1) * np.pi / (2 * n))


def lagrange_basis(n: int, x: FloatArray) -> FloatArray:
    """Values (n, len(x)) at x ∈ [−½, ½] of the Lagrange basis of ``chebyshev_nodes(n)``,
    written as ``ℓ_a = Σ_p c_pa T_p(2x)`` (the discrete cosine transform), which is
    stable and needs no division by ``x − ξ_a``."""
    p = np.arange(n)[:, None]
    a = np.arange(n)[None, :]
    c = (2.0 / n) * np.cos(p * (2 * a + 1) * np.pi / (2 * n))
    c[0] *= 0.5
    t = np.cos(p * np.arccos(np.clip(2 * x, -1.0, 1.0))[None, :])
    return c.T @ t


def _interpolation_error(n: int, sigma: float) -> float:
    """Bound on the Chebyshev interpolation error of ``S_K`` on a unit square, relative to
    ``max|M'|``: a Fourier mode ξ of the map, damped by ``exp(−σ²ξ²/2)``, is interpolated
    with error ≤ 2|J_n(ξ/2)| ≤ 2(ξ/4)ⁿ/n!; the worst ξ is √n/σ.  Both axes count."""
    return float(4 * (math.sqrt(n) / (4 * sigma)) ** n * math.exp(-n / 2) / math.factorial(n))


def _table_size(sigma: float, level: int) -> int:
    eps = TABLE_EPS * 0.01**level
    n = 4
    while _interpolation_error(n, sigma) > eps and n < 40:
        n += 2
    return n


def _resumed(
    cmap: CostMap,
    points: FloatArray,
    q: tuple[float, float],
    outers: list[OuterDensity],
    level: int,
) -> FloatArray:
    """``Σ_j E[S_{(m'+j)Q}(p_{l+j} + y_{m'} − p_l)]`` per candidate, with ``S_K`` on the
    square around ``p_k`` replaced by its N×N Chebyshev interpolant (module docstring)."""
    m = len(points) - 1
    q_min = min(q)
    # Every (candidate, annulus n, resumed step j): kernel K = n + j at point k = l + j.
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
    weights = {size: _annulus_weights(outers, size, level) for size in set(sizes.values())}
    total = np.zeros(len(outers))
    order = np.argsort(kern, kind="stable")
    bounds = np.flatnonzero(np.diff(kern[order])) + 1
    for group in np.split(order, bounds):
        kk = int(kern[group[0]])
        size = sizes[kk]
        nodes = chebyshev_nodes(size)
        pts, inverse = np.unique(k_all[group], return_inverse=True)
        table = grid_expected_costs(
            cmap, points[pts], nodes, nodes, math.sqrt(kk * q[0]), math.sqrt(kk * q[1])
        )
        w = weights[size][c_all[group], n_all[group]]  # (G, N_y, N_x)
        contrib = np.einsum("gab,gab->g", w, table[inverse])
        total += np.bincount(c_all[group], weights=contrib, minlength=len(outers))
    return total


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
            out[c, sel] = np.einsum("yrt,art,xrt->ayx", ly, w[sel], lx, optimize=True)
    return out


# --- corrective path: direct polar rule, one kernel per step --------------------------------


def _corrective_angles(rho: FloatArray, sigma: float, level: int) -> IntArray:
    """Trapezoid nodes on the circle of radius ρ swept by a kernel of s.d. σ: its Fourier
    modes in θ are Bessel J_k(ρ|ξ|) damped by exp(−σ²ξ²/2), negligible for k well above
    ``ρ·√(2 ln 1/ε)/σ``."""
    gain = 4.0 + 1.5 * level
    return np.ceil(gain * np.abs(rho) / sigma).astype(np.int64) + 6 + 4 * level


def _corrective(
    cmap: CostMap, q: tuple[float, float], outers: list[OuterDensity], level: int
) -> FloatArray:
    """``E[Σ_{j ≤ m'} S_{jQ}(x_l + j·u)]`` per candidate: for each j the region r ≥ j − ½
    (where m' ≥ j) in radial Gauss–Legendre panels of ``PANEL_SDS`` s.d., and on each
    radius the θ nodes ``_corrective_angles`` of the circle of means it sweeps."""
    q_min = min(q)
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
            counts = _corrective_angles(r - j, sigma, level) + o.angular_modes(r_hi)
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
    values = diagonal_expected_costs(cmap, mu, np.sqrt(k * q[0]), np.sqrt(k * q[1]))
    sums = np.bincount(
        np.concatenate(owner), weights=np.concatenate(weights) * values, minlength=len(outers)
    )
    return np.asarray(sums, dtype=np.float64)
