"""Smoothed maps (coordinator/voa/smoothed_maps.py): the interpolated expected costs against the
direct windowed sums they stand for, within the proven bound, and the cache around them."""

from __future__ import annotations

import numpy as np
import pytest

from coordinator.voa import gaussian_cost, smoothed_maps
from coordinator.voa.smoothed_maps import (
    SMOOTHED_EPS,
    chebyshev_points,
    lagrange_weights,
    panel_error,
    panel_nodes,
    smoothed_map,
)
from robots.model.costmap import CostMap


def test_panel_nodes_meet_the_bound_and_the_bound_falls() -> None:
    n = panel_nodes()
    assert panel_error(n) <= SMOOTHED_EPS < panel_error(n - 1)
    assert all(panel_error(k + 1) < panel_error(k) for k in range(4, 40))


def test_lagrange_weights_reproduce_polynomials_and_nodes() -> None:
    for n in (5, 6, 23):
        nodes = chebyshev_points(n)
        u = np.concatenate([np.linspace(-0.5, 0.5, 17), nodes[:2]])
        weights = lagrange_weights(n, u)
        poly = np.polynomial.Polynomial(np.arange(1.0, n + 1))  # degree n − 1: exact
        np.testing.assert_allclose(weights @ poly(nodes), poly(u), rtol=0, atol=1e-12)
        np.testing.assert_array_equal(weights[-2:], np.eye(n)[:2])


@pytest.mark.parametrize("sd_cells", [1.5, 6.0, 40.0])
def test_interpolated_costs_within_the_bound(sd_cells: float) -> None:
    """Random map with negative values, off-grid cost, means on and off the grid and on
    panel edges: every value within SMOOTHED_EPS·max|M'| of the direct sum (the bound is
    ~1e-13; rounding of the direct sums themselves is ~1e-16)."""
    rng = np.random.default_rng(int(sd_cells * 10))
    values = rng.normal(size=(70, 90))
    cmap = CostMap(values, resolution=0.05, origin=(-1.2, 0.4), outside_cost=0.3)
    sx, sy = sd_cells * 0.05, 0.7 * sd_cells * 0.05
    smooth = smoothed_map(cmap, sx, sy, gaussian_cost._grid_direct_rows)
    centres = np.concatenate(
        [rng.uniform(-3.0, 5.0, (12, 2)), [[-1.2 + smooth.side[0], 0.4 + 2 * smooth.side[1]]]]
    )
    offsets_x = np.linspace(-0.6, 0.6, 7) * sd_cells * 0.05
    offsets_y = np.linspace(-0.4, 0.5, 5) * sd_cells * 0.05
    got = smooth.grid(centres, offsets_x, offsets_y)
    want = gaussian_cost._grid_direct(cmap, centres, offsets_x, offsets_y, sx, sy)
    scale = float(np.abs(values - 0.3).max())
    assert np.abs(got - want).max() <= SMOOTHED_EPS * scale
    # The same panels answer a second call (nothing rebuilt), with the same values.
    built = smooth.panel_count
    np.testing.assert_array_equal(smooth.grid(centres, offsets_x, offsets_y), got)
    assert smooth.panel_count == built and smooth.cost(centres, offsets_x, offsets_y)[0] == 0


def test_panels_built_a_row_at_a_time_equal_the_direct_tables() -> None:
    """``_grid_direct_rows`` (panels of a row sharing A_y·M') gives the direct rule's tables,
    for centres on the grid, near it and far off it (outside_cost exactly)."""
    rng = np.random.default_rng(5)
    cmap = CostMap(rng.normal(size=(60, 80)), resolution=0.1, origin=(-2.0, 1.0), outside_cost=0.4)
    sd = 0.35
    nodes = chebyshev_points(9) * 3 * sd
    ky, kx = np.meshgrid(np.arange(-3, 8), np.arange(-4, 10), indexing="ij")
    centres = np.stack([-2.0 + (kx.ravel() + 0.5) * 1.05, 1.0 + (ky.ravel() + 0.5) * 1.05], -1)
    centres = np.concatenate([centres, [[-40.0, 3.0], [3.0, 60.0]]])
    got = gaussian_cost._grid_direct_rows(cmap, centres, nodes, nodes, sd, 0.8 * sd)
    want = gaussian_cost._grid_direct(cmap, centres, nodes, nodes, sd, 0.8 * sd)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-14)
    np.testing.assert_array_equal(got[-2:], 0.4)


def test_panel_store_grows_across_distant_queries() -> None:
    """Queries far apart (the panel index grows both ways, the store doubles) still read
    the right panels: each call agrees with the direct rule."""
    rng = np.random.default_rng(6)
    cmap = CostMap(rng.random((50, 50)), resolution=0.1)
    sd = 0.2
    smooth = smoothed_map(cmap, sd, sd, gaussian_cost._grid_direct_rows)
    offsets = np.linspace(-0.5, 0.5, 5)
    scale = float(np.abs(cmap.values).max())
    for centre in ([2.5, 2.5], [-1.0, 4.0], [6.0, -1.5], [2.6, 2.4], [4.8, 4.9]):
        c = np.array([centre])
        got = smooth.grid(c, offsets, offsets)
        want = gaussian_cost._grid_direct(cmap, c, offsets, offsets, sd, sd)
        assert np.abs(got - want).max() <= SMOOTHED_EPS * scale
    assert smooth.nbytes == smooth.panel_count * smooth.n**2 * 8 > 0


def test_scattered_means_within_the_bound() -> None:
    """``SmoothedMap.at`` (means sorted into slots of one panel) against the direct sums:
    means on and off the grid, many in one panel (several slots), one on a panel corner."""
    rng = np.random.default_rng(7)
    values = rng.normal(size=(60, 70))
    cmap = CostMap(values, resolution=0.05, origin=(0.3, -0.2), outside_cost=-0.1)
    sx, sy = 0.2, 0.15
    smooth = smoothed_map(cmap, sx, sy, gaussian_cost._grid_direct_rows)
    corner = [[0.3 + 2 * smooth.side[0], -0.2 + smooth.side[1]]]
    means = np.concatenate(
        [rng.uniform(-1.0, 4.5, (700, 2)), rng.normal([1.5, 1.0], 0.02, (100, 2)), corner]
    )
    got = smooth.at(means)
    want = gaussian_cost.diagonal_expected_costs(
        cmap, means, np.full(len(means), sx), np.full(len(means), sy)
    )
    assert np.abs(got - want).max() <= SMOOTHED_EPS * float(np.abs(values + 0.1).max())
    np.testing.assert_array_equal(smooth.at(means[::-1]), got[::-1])


def test_shared_diagonal_costs_and_step_kernels_agree_with_single_gaussians() -> None:
    """The corrective steps' kernels (``StepQ.point_costs``, one covariance per multiple)
    through ``shared_diagonal_costs``: the same values as one Gaussian at a time."""
    from coordinator.voa.localization_quadrature import StepQ

    rng = np.random.default_rng(8)
    cmap = CostMap(rng.random((150, 150)), resolution=0.05)
    means = rng.uniform(0.5, 7.0, (3000, 2))
    k = rng.integers(1, 4, len(means)).astype(np.float64)
    q = np.diag([0.04, 0.09])
    got = StepQ.of(q).point_costs(cmap, means, k)
    assert smoothed_map(cmap, 0.2, 0.3, gaussian_cost._grid_direct_rows).panel_count
    want = gaussian_cost.expected_costs(cmap, means, k[:, None, None] * q)
    np.testing.assert_allclose(got, want, rtol=0, atol=SMOOTHED_EPS)


def test_grid_expected_costs_take_panels_and_agree_with_single_gaussians() -> None:
    """Wide Gaussians on a fine map go through the panels (once built), and the public
    rule still agrees with one Gaussian at a time."""
    rng = np.random.default_rng(3)
    cmap = CostMap(rng.random((160, 160)), resolution=0.05)
    sd = 1.0  # 20 cells
    centres = rng.uniform(1.0, 7.0, (40, 2))
    offsets = np.linspace(-0.1, 0.1, 6)
    grid = gaussian_cost.grid_expected_costs(cmap, centres, offsets, offsets, sd, sd)
    assert smoothed_map(cmap, sd, sd, gaussian_cost._grid_direct_rows).panel_count
    mx, my = np.meshgrid(offsets, offsets, indexing="xy")
    means = (centres[:, None, :] + np.stack([mx.ravel(), my.ravel()], -1)[None]).reshape(-1, 2)
    single = gaussian_cost.expected_costs(
        cmap, means, np.broadcast_to(sd**2 * np.eye(2), (len(means), 2, 2))
    )
    np.testing.assert_allclose(grid.ravel(), single, rtol=0, atol=SMOOTHED_EPS)


def test_cache_is_per_map_and_bounded(monkeypatch: pytest.MonkeyPatch) -> None:
    cmap = CostMap(np.ones((30, 30)))
    first = smoothed_map(cmap, 2.0, 2.0, gaussian_cost._grid_direct)
    assert smoothed_map(cmap, 2.0, 2.0, gaussian_cost._grid_direct) is first
    first.grid(np.array([[15.0, 15.0]]), np.zeros(1), np.zeros(1))
    monkeypatch.setattr(smoothed_maps, "CACHE_BYTES", first.nbytes - 1)
    smoothed_map(cmap, 3.0, 3.0, gaussian_cost._grid_direct)  # over budget: the LRU goes
    assert smoothed_map(cmap, 2.0, 2.0, gaussian_cost._grid_direct) is not first
    other = CostMap(np.ones((30, 30)))
    assert smoothed_map(other, 3.0, 3.0, gaussian_cost._grid_direct) is not smoothed_map(
        cmap, 3.0, 3.0, gaussian_cost._grid_direct
    )
