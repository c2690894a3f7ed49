"""The per-axis cell masses behind the separable expected costs (coordinator/voa/axis_masses.py)
against the plain CDF differences they stand for, and the dense/windowed choice."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.special import ndtr

from coordinator.voa import oracle
from coordinator.voa.axis_masses import axis_masses, shared_axis_masses
from coordinator.voa.gaussian_cost import WINDOW_SIGMAS, diagonal_expected_costs
from robots.model.costmap import CostMap


def direct_rows(t: np.ndarray, s: np.ndarray, n: np.ndarray, width: int) -> np.ndarray:
    out = np.zeros((len(t), width))
    edges = np.arange(width + 1, dtype=np.float64)
    for g in range(len(t)):
        if s[g] > 0:
            cdf = ndtr((edges - t[g]) / s[g])
        else:
            cdf = (t[g] < edges).astype(np.float64)
        out[g, : n[g]] = np.diff(cdf)[: n[g]]
    return out


def test_axis_masses_equal_cdf_differences() -> None:
    rng = np.random.default_rng(7)
    t = np.concatenate([rng.uniform(-8.0, 30.0, 40), [3.0, 0.0, 19.999, -0.5, 20.0]])
    s = np.concatenate([rng.uniform(0.05, 6.0, 40), [0.0, 0.0, 0.0, 0.0, 0.0]])
    n = rng.choice([20, 14], size=len(t))
    fast = axis_masses(t, s, n, 20, WINDOW_SIGMAS)
    np.testing.assert_allclose(fast, direct_rows(t, s, n, 20), rtol=0, atol=4e-16)
    # Point masses: a mean on an edge belongs to the cell above it; off the axis, nothing.
    assert fast[40, 3] == 1.0 and fast[41, 0] == 1.0 and fast[42, 19] == (n[42] == 20)
    assert not fast[43].any() and not fast[44].any()


def test_shared_rows_are_the_rows() -> None:
    rng = np.random.default_rng(8)
    t = rng.uniform(0.0, 12.0, 30).round(1)
    s = rng.choice([0.4, 1.3], size=30)
    n = rng.choice([12, 9], size=30)
    np.testing.assert_array_equal(
        shared_axis_masses(t, s, n, 12, WINDOW_SIGMAS), axis_masses(t, s, n, 12, WINDOW_SIGMAS)
    )


def test_many_diagonal_gaussians_match_oracle() -> None:
    # Enough Gaussians of one window shape for the windowed batches, a few of rare shapes
    # (those go dense), zero variances, means on the diagonal (shared rows) and off the map.
    rng = np.random.default_rng(9)
    cmap = CostMap(rng.random((30, 30)) - 0.4, resolution=0.5, origin=(-1.0, 2.0), outside_cost=0.3)
    means = rng.uniform([-3.0, 0.0], [16.0, 19.0], size=(160, 2))
    means[:20, 1] = means[:20, 0] + 3.0  # the same normalised coordinate on both axes
    sx = np.concatenate([np.full(120, 0.3), rng.uniform(0.0, 4.0, 40)])
    sy = np.concatenate([np.full(120, 0.3), rng.uniform(0.0, 4.0, 40)])
    sx[150:] = 0.0
    fast = diagonal_expected_costs(cmap, means, sx, sy)
    picks = list(range(0, 160, 7)) + list(range(150, 160))
    slow = [
        oracle.oracle_expected_cost(cmap, means[g], np.diag([sx[g] ** 2, sy[g] ** 2]))
        for g in picks
    ]
    np.testing.assert_allclose(fast[picks], slow, rtol=1e-12, atol=1e-14)


def test_grid_expected_costs_equal_single_gaussians() -> None:
    # Offsets within half a s.d. (the Taylor rows), wider ones (direct rows), a centre on the
    # diagonal (both axes shared), centres near the map edge.
    from coordinator.voa.gaussian_cost import expected_costs, grid_expected_costs

    rng = np.random.default_rng(10)
    cmap = CostMap(rng.random((25, 25)) - 0.5, origin=(0.0, 0.0), outside_cost=0.2)
    centres = np.array([[7.3, 7.3], [1.2, 20.5], [23.9, 12.1]])
    for offsets, sd in ((0.5 * np.cos(np.arange(6) * 0.6), 1.7), (np.linspace(-3, 3, 7), 0.6)):
        grid = grid_expected_costs(cmap, centres, offsets, offsets, sd, sd * 1.0)
        means = (
            centres[:, None, None, :]
            + np.stack(np.meshgrid(offsets, offsets, indexing="xy"), -1)[None]
        )
        single = expected_costs(
            cmap, means.reshape(-1, 2), np.broadcast_to(sd**2 * np.eye(2), (means.size // 2, 2, 2))
        ).reshape(grid.shape)
        np.testing.assert_allclose(grid, single, rtol=1e-13, atol=1e-15)


def test_tiled_batches_match_oracle() -> None:
    # Enough Gaussians of one window shape for the tiled batches: crowded in one tile (more
    # than one slot), spread over the map, past its edges, with a non-zero outside cost.
    from coordinator.voa.gaussian_cost import _TILED_MIN

    rng = np.random.default_rng(11)
    cmap = CostMap(rng.random((60, 50)) - 0.3, resolution=0.8, origin=(1.0, -2.0), outside_cost=0.4)
    n = 3 * _TILED_MIN
    means = np.concatenate(
        [
            rng.uniform([3.0, 3.0], [5.0, 5.0], (n, 2)),
            rng.uniform([-4.0, -6.0], [46.0, 50.0], (n, 2)),
        ]
    )
    sd = np.full(len(means), 0.9)
    fast = diagonal_expected_costs(cmap, means, sd, sd)
    picks = list(range(0, len(means), 23))
    slow = [oracle.oracle_expected_cost(cmap, means[g], 0.81 * np.eye(2)) for g in picks]
    np.testing.assert_allclose(fast[picks], slow, rtol=1e-12, atol=1e-14)


def test_rows_of_one_sd_equal_cdf_differences() -> None:
    from coordinator.voa.axis_masses import shared_rows_of_one_sd

    rng = np.random.default_rng(12)
    for s in (0.2, 0.45, 1.0, 3.3):
        h = int(np.ceil(WINDOW_SIGMAS * s)) + 1
        t = np.concatenate([rng.uniform(-5.0, 40.0, 300), [3.0, 7.999999, -2.5]])
        rows = shared_rows_of_one_sd(t, s, h)
        first = np.floor(t) - h
        width = 2 * h + 1
        direct = direct_rows(t - first, np.full(len(t), s), np.full(len(t), width), width)
        np.testing.assert_allclose(rows, direct, rtol=0, atol=1e-15)


def test_tiled_batches_far_off_the_grid(monkeypatch: pytest.MonkeyPatch) -> None:
    # Means many tiles off the grid (their tiles are clamped to the one next to the grid)
    # whose wide Gaussians still reach it, beside a crowd that makes the batch tiled.
    from coordinator.voa import gaussian_cost

    tiled = []
    real = gaussian_cost._separable_tiled
    monkeypatch.setattr(gaussian_cost, "_separable_tiled", lambda *a: tiled.append(1) or real(*a))
    rng = np.random.default_rng(13)
    cmap = CostMap(rng.random((120, 110)) - 0.5, origin=(0.0, 0.0), outside_cost=0.3)
    means = np.concatenate(
        [
            rng.uniform([40.0, 40.0], [56.0, 56.0], (1500, 2)),
            np.column_stack([rng.uniform(-12.0, -8.5, 40), rng.uniform(20.0, 60.0, 40)]),
            np.column_stack([rng.uniform(20.0, 60.0, 40), rng.uniform(128.5, 132.0, 40)]),
        ]
    )
    sd = np.full(len(means), 1.2)
    fast = diagonal_expected_costs(cmap, means, sd, sd)
    assert tiled
    picks = [0, 1, 1500, 1501, 1502, 1540, 1541, 1542]
    slow = [oracle.oracle_expected_cost(cmap, means[g], 1.44 * np.eye(2)) for g in picks]
    np.testing.assert_allclose(fast[picks], slow, rtol=1e-12, atol=1e-16)
