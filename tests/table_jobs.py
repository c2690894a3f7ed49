"""Real VOA table jobs for the pools' tests (the local process pool's and the Dask one's):
a small random map, the paper recipe's settings and robots on straight plans across it.
The one copy: test modules import them from here."""

from __future__ import annotations

import queue

import numpy as np

from coordinator.decide.scoring import TableJob, TableResult
from coordinator.service.voa_pool import MAX_CHUNK, Pool
from coordinator.settings import CoordinatorSettings
from robots.model.costmap import CostMap
from robots.model.motion import MotionNoise, Plan

# The paper recipe: these tests are about the pool, and it is the cheaper method here.
SETTINGS = CoordinatorSettings(
    kinds=["relocation", "localization"],
    max_candidates=4,
    helper_home=(8.0, 8.0),
    localization_method="paper",
)
CMAP = CostMap(np.random.default_rng(3).random((20, 20)))


def score(pool: Pool, jobs: list[TableJob], timeout: float = 30.0) -> list[TableResult]:
    """Submit ``jobs`` in chunks and wait for every result."""
    got: queue.Queue[list[TableResult]] = queue.Queue()
    chunks = [jobs[i : i + MAX_CHUNK] for i in range(0, len(jobs), MAX_CHUNK)]
    for chunk in chunks:
        pool.submit(chunk, got.put)
    return [r for _ in chunks for r in got.get(timeout=timeout)]


def job(i: int, step: int = 2, cov: float = 0.4) -> TableJob:
    plan = Plan.from_waypoints([[2.0 + i % 3, 2.0], [14.0, 12.0 + i % 2]])
    c = ((cov, 0.0), (0.0, cov))
    ahead = tuple(range(step + 1, plan.m))
    return TableJob(f"r{i}", f"p{i}", plan, MotionNoise.isotropic(0.2), step, c, 0, ahead)
