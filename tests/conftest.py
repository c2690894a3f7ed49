"""Fixtures shared by several test modules."""

from __future__ import annotations

import os

import numpy as np
import pytest

from robots.model.costmap import CostMap


@pytest.fixture(scope="session")
def fine_floor_map() -> CostMap:
    """A small room at 0.05 m, in metres as a ROS map_server map would give it: 6 m × 5 m
    (120 × 100 cells) with a negative origin, 0.15 m walls (cost 1) round it, an interior
    wall at x ≈ 2 m with a 0.9 m doorway, a table and a shelf (cost 1), free floor 0 and
    the unknown space outside at 0.5 (``outside_cost``)."""
    grid = np.zeros((100, 120))
    grid[:3, :] = grid[-3:, :] = 1.0
    grid[:, :3] = grid[:, -3:] = 1.0
    grid[:, 58:61] = 1.0  # interior wall, x ∈ [1.9, 2.05) m
    grid[40:58, 58:61] = 0.0  # its doorway, y ∈ [0, 0.9) m
    grid[70:82, 20:36] = 1.0  # table
    grid[12:20, 85:110] = 1.0  # shelf
    return CostMap(grid, resolution=0.05, origin=(-1.0, -2.0), outside_cost=0.5)


@pytest.fixture
def no_voa_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    """No ``VOA_*`` variable from the caller's environment for the test's duration (settings
    read from the environment see only what the test sets)."""
    for name in list(os.environ):
        if name.startswith("VOA_"):
            monkeypatch.delenv(name)


#: Modules whose tests start real processes (router, robots, drone-sim, coordinator, workers).
PROCESS_MODULES = {
    "test_leadership",
    "test_standby",
    "test_api",
    "test_closed_loop",
    "test_coordinator_process",
    "test_demo",
    "test_deployment",
    "test_drone_vehicle",
    "test_fleet_e2e",
    "test_loadbench",
    "test_pilot",
    "test_restart_in_flight",
    "test_robot_process",
    "test_voa_dask",
    "test_voa_pool",
}
#: Modules of long statistical or whole-program runs (tens of seconds to minutes each).
SLOW_MODULES = {"test_acceptance", "test_bench", "test_reproduce", "test_mismatch"}


@pytest.hookimpl(tryfirst=True)  # before ``-m`` selects on the markers set here
def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Mark every test ``process``, ``slow`` or else ``unit`` (``pytest -m unit``: the fast
    in-process subset, under a minute), by its module, or by its own ``@pytest.mark.process``
    / ``@pytest.mark.slow`` (an in-process oracle or Monte Carlo check of more than about a
    second in an otherwise fast module); a test with either is never ``unit``."""
    for item in items:
        module = item.module.__name__.rsplit(".", 1)[-1] if item.module else ""
        if module in PROCESS_MODULES:
            item.add_marker(pytest.mark.process)
        if module in SLOW_MODULES:
            item.add_marker(pytest.mark.slow)
        if not any(item.get_closest_marker(name) for name in ("process", "slow")):
            item.add_marker(pytest.mark.unit)


# A throwaway PostgreSQL server, for the store's tests on both databases and the standby's.
from postgres import postgres_server, postgres_url  # noqa: E402, F401
