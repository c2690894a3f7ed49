"""Correlated Gaussians: the mixture method against the conditional method and Genz."""

from __future__ import annotations

import numpy as np
import pytest

from coordinator import gaussian_cost, oracle
from coordinator.costmap import CostMap
from coordinator.gaussian_cost import FULL_COV_RTOL, MIXTURE_RHO, expected_costs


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
