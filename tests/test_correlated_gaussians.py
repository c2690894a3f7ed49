"""Correlated Gaussians: the mixture method against the conditional method and Genz."""

from __future__ import annotations

import numpy as np
import pytest

from coordinator.voa import gaussian_cost, oracle
from coordinator.voa.gaussian_cost import FULL_COV_RTOL, MIXTURE_RHO, expected_costs
from coordinator.voa.localization_quadrature import StepQ
from robots.model.costmap import CostMap


def correlated(rng: np.random.Generator, n: int, rho_max: float) -> np.ndarray:
    sd = rng.uniform(0.1, 3.0, (n, 2))
    rho = rng.uniform(-rho_max, rho_max, n)
    cov = np.empty((n, 2, 2))
    cov[:, 0, 0], cov[:, 1, 1] = sd[:, 0] ** 2, sd[:, 1] ** 2
    cov[:, 0, 1] = cov[:, 1, 0] = rho * sd[:, 0] * sd[:, 1]
    return cov


@pytest.mark.parametrize(
    ("shape", "resolution", "origin", "outside"),
    [
        ((16, 16), 1.0, (0.0, 0.0), 0.0),
        ((9, 11), 0.7, (-2.0, 1.0), 0.4),
        ((30, 40), 1.0, (3, -1), -0.3),
    ],
)
def test_mixture_equals_conditional(
    shape: tuple[int, int], resolution: float, origin: tuple[float, float], outside: float
) -> None:
    rng = np.random.default_rng(shape[0])
    cmap = CostMap(
        rng.random(shape) - 0.3, resolution=resolution, origin=origin, outside_cost=outside
    )
    # Means on, near and well off the grid (the outside cost then dominates).
    lo = np.array(origin) - 5
    hi = np.array(origin) + np.array(shape[::-1]) * resolution + 5
    mu = rng.uniform(lo, hi, (1500, 2))
    cov = correlated(rng, len(mu), MIXTURE_RHO)
    a, b, c = cov[:, 0, 0], cov[:, 0, 1], cov[:, 1, 1]
    mixture = gaussian_cost._mixture(cmap, mu, a, b, c)
    conditional = gaussian_cost._conditional(cmap, mu, a, b, c)
    scale = np.abs(cmap.values - cmap.outside_cost).max()
    np.testing.assert_allclose(mixture, conditional, rtol=0, atol=FULL_COV_RTOL * scale)


def test_mixture_matches_genz_and_is_chosen(monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(11)
    cmap = CostMap(rng.random((6, 7)) - 0.5, resolution=0.8, origin=(-1.0, 0.5), outside_cost=0.3)
    mu = rng.uniform([-3.0, -2.0], [6.0, 7.0], (20, 2))
    cov = correlated(rng, len(mu), MIXTURE_RHO)
    calls: list[int] = []
    real = gaussian_cost._mixture

    def spy(*args: np.ndarray) -> np.ndarray:
        calls.append(len(args[1]))
        return real(*args)

    monkeypatch.setattr(gaussian_cost, "_mixture", spy)
    fast = expected_costs(cmap, mu, cov)
    assert calls == [len(mu)]  # every one of them went through the mixture
    slow = np.array([oracle.oracle_expected_cost(cmap, m, s) for m, s in zip(mu, cov, strict=True)])
    scale = np.abs(cmap.values - cmap.outside_cost).max()
    np.testing.assert_allclose(fast, slow, rtol=0, atol=FULL_COV_RTOL * scale)


def test_step_q_tables_equal_single_gaussians() -> None:
    # The localization rule's kernel tables for a correlated world-frame Q (a mixture of
    # separable tables on shifted grids) against one correlated Gaussian per node.
    rng = np.random.default_rng(12)
    cmap = CostMap(rng.random((12, 14)) - 0.4, outside_cost=0.5)
    q = StepQ.of(np.array([[0.25, -0.08], [-0.08, 0.15]]))
    centres = np.array([[3.2, 4.7], [0.4, 11.5], [13.8, 2.1]])
    nodes = np.linspace(-0.5, 0.5, 5)
    for k in (1, 4, 13):
        tables = q.grid_costs(cmap, centres, nodes, nodes + 0.1, k)
        means = centres[:, None, None, :] + np.stack(
            np.meshgrid(nodes, nodes + 0.1, indexing="xy"), axis=-1
        )
        single = expected_costs(
            cmap, means.reshape(-1, 2), np.broadcast_to(k * q.q, (means.size // 2, 2, 2))
        )
        scale = np.abs(cmap.values - cmap.outside_cost).max()
        np.testing.assert_allclose(tables.ravel(), single, rtol=0, atol=FULL_COV_RTOL * scale)
        points = q.point_costs(cmap, means.reshape(-1, 2), np.full(means.size // 2, float(k)))
        np.testing.assert_allclose(points, single, rtol=0, atol=1e-15)
