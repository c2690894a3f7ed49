"""Generators for the paper's maps and paths (spec voa-model.md §9). Pure: no I/O.

Every generator returns a plain ``(ny, nx)`` float64 array indexed ``[iy, ix]``; wrap it in
:class:`coordinator.costmap.CostMap` (resolution 1 m, origin (0, 0) as in the paper).
Randomness comes from ``rng_or_seed``: an int seed or a ``numpy.random.Generator``
(which is advanced, so successive calls on one Generator give different maps).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike
from scipy.ndimage import gaussian_filter

from coordinator.costmap import FloatArray

Seed = int | np.random.Generator
Point = tuple[float, float]


def _shape2(shape: tuple[int, int]) -> tuple[int, int]:
    ny, nx = (int(n) for n in shape)
    if ny <= 0 or nx <= 0:
        raise ValueError(f"map shape must be two positive sizes, got {shape!r}")
    return ny, nx


def paper_impulses(
    rng_or_seed: Seed, shape: tuple[int, int] = (100, 100), impulses: int = 25
) -> FloatArray:
    """The unblurred map: ``impulses`` unit impulses at uniformly random cells, (ny, nx).

    Cells drawn twice hold 2, and so on, so ``result.sum() == impulses``.
    """
    ny, nx = _shape2(shape)
    if impulses < 1:
        raise ValueError(f"need at least one impulse, got {impulses}")
    rng = np.random.default_rng(rng_or_seed)
    cells = rng.integers(0, ny * nx, size=impulses)
    counts = np.bincount(cells, minlength=ny * nx).astype(np.float64)
    return counts.reshape(ny, nx)


def paper_random_map(
    rng_or_seed: Seed,
    shape: tuple[int, int] = (100, 100),
    impulses: int = 25,
    sigma: float = 6**0.5,
) -> FloatArray:
    """The paper's random risk map, (ny, nx), values in [0, 1] with maximum exactly 1.

    ``paper_impulses`` blurred by a Gaussian of ``sigma`` cells truncated at 4σ (zero
    padding outside the grid, so risk fades towards the edges), then divided by its maximum.
    For the same seed it equals the blur of ``paper_impulses(seed, shape, impulses)``.
    """
    if not sigma > 0:
        raise ValueError(f"sigma must be positive, got {sigma}")
    blurred = gaussian_filter(
        paper_impulses(rng_or_seed, shape, impulses), sigma=sigma, mode="constant", truncate=4.0
    )
    # The blur of a non-negative, non-zero field has a positive peak; x / x is exactly 1.0.
    return np.asarray(blurred / blurred.max(), dtype=np.float64)


def paper_path(rng_or_seed: Seed) -> tuple[Point, Point]:
    """Start and goal (m) of the paper's straight path: (10a, 10b) → (10c, 10d),
    with a, b drawn uniformly from {1, 2} and c, d from {6, 7}."""
    rng = np.random.default_rng(rng_or_seed)
    a, b = rng.integers(1, 3, size=2)
    c, d = rng.integers(6, 8, size=2)
    return (10.0 * a, 10.0 * b), (10.0 * c, 10.0 * d)


def distance_to_polyline(points: ArrayLike, waypoints: ArrayLike) -> FloatArray:
    """Euclidean distance from each of ``points`` (..., 2) to the polyline ``waypoints``
    (N, 2), N ≥ 1 (one waypoint is a single point); result has shape (...)."""
    w = np.asarray(waypoints, dtype=np.float64)
    if w.ndim != 2 or w.shape[0] < 1 or w.shape[1] != 2:
        raise ValueError(f"waypoints must have shape (N, 2) with N >= 1, got {w.shape}")
    p = np.asarray(points, dtype=np.float64)
    flat = p.reshape(-1, 1, 2)
    a, b = (w[:-1], w[1:]) if len(w) > 1 else (w, w)
    ab = b - a
    length2 = np.einsum("sk,sk->s", ab, ab)
    # Zero-length segments (repeated waypoints) reduce to their start point.
    safe = np.where(length2 > 0, length2, 1.0)
    t = np.clip(np.einsum("psk,sk->ps", flat - a, ab) / safe, 0.0, 1.0)
    nearest = a + t[..., None] * ab
    dist = np.linalg.norm(flat - nearest, axis=-1).min(axis=1)
    return dist.reshape(p.shape[:-1])


def example1_reward_map(
    waypoints: ArrayLike,
    rng_or_seed: Seed,
    shape: tuple[int, int] = (100, 100),
    reward: float = 2.0,
    width: float = 3.0,
) -> FloatArray:
    """Supplementary Example 1: random risk plus a reward (negative values) along the path.

    ``M[iy, ix] = risk[iy, ix] - reward * exp(-d² / (2 width²))`` where ``risk`` is
    ``paper_random_map(rng_or_seed, shape)`` and ``d`` (cells = m) is the distance from the
    cell centre ``(ix + 0.5, iy + 0.5)`` to the polyline through ``waypoints`` (N, 2) in
    map coordinates (resolution 1, origin (0, 0)). The distance form rewards the whole path
    evenly, endpoints included. A cell the path crosses has d ≤ √2/2, so with the defaults
    its value is ≤ 1 - 2·exp(-1/36) ≈ -0.95; cells more than ~4·``width`` away keep
    essentially the plain risk (≥ 0). Shape (ny, nx).
    """
    if not reward >= 0:
        raise ValueError(f"reward must be non-negative, got {reward}")
    if not width > 0:
        raise ValueError(f"width must be positive, got {width}")
    ny, nx = _shape2(shape)
    risk = paper_random_map(rng_or_seed, (ny, nx))
    iy, ix = np.mgrid[0:ny, 0:nx]
    centres = np.stack([ix + 0.5, iy + 0.5], axis=-1)
    d = distance_to_polyline(centres, waypoints)
    return risk - reward * np.exp(-(d**2) / (2.0 * width**2))
