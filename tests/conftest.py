"""Fixtures shared by several test modules."""

from __future__ import annotations

import numpy as np
import pytest

from coordinator.costmap import CostMap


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
