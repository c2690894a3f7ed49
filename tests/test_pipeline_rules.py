"""The VOA pipeline's sizing rule: chunks hold about CHUNK_BUDGET_S of engine time."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from coordinator.service.core import Service
from coordinator.service.pipeline import CHUNK_BUDGET_S
from coordinator.service.store import Store
from coordinator.service.voa_pool import MAX_CHUNK
from coordinator.settings import CoordinatorSettings
from robots.model.costmap import CostMap


@pytest.mark.parametrize(
    ("job_s", "chunk"),
    [
        (None, 1),  # nothing measured yet: one job, the first answer comes back early
        (0.2, 1),  # a fine map's table: a belief must not wait behind 15 others
        (CHUNK_BUDGET_S / 4, 4),
        (1e-4, MAX_CHUNK),  # the small map: round trips would cost as much as the work
        (0.0, MAX_CHUNK),
    ],
)
def test_a_chunk_holds_about_the_budget_of_engine_time(
    tmp_path: Path, job_s: float | None, chunk: int
) -> None:
    store = Store(tmp_path / "voa.db")
    try:
        service = Service(CoordinatorSettings(), store, CostMap(np.zeros((4, 4))))
        service.pipeline._job_seconds = job_s
        assert service.pipeline._chunk_size() == chunk
    finally:
        store.close()
