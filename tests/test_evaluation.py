"""The paper's statistics on hand-made inputs."""

from __future__ import annotations

import numpy as np
import pytest

from coordinator.evaluation.statistics import (
    agreement_share,
    cordiality,
    gap_table,
    rank_of_best_aecd,
    wilson,
)


def test_rank_of_best_aecd() -> None:
    voa = np.array([[0.3, 0.1, 0.2], [0.1, 0.2, 0.3], [0.5, 0.4, 0.3]])
    aecd = np.array([[0.3, 0.1, 0.2], [0.3, 0.2, 0.1], [0.1, 0.5, 0.0]])
    # map 0: best AECD is candidate 0, VOA rank 1; map 1: candidate 0, VOA rank 3;
    # map 2: candidate 1, VOA rank 2.
    assert rank_of_best_aecd(voa, aecd).tolist() == [1, 3, 2]
    shares = cordiality(voa, aecd)
    assert shares["top1"].value == pytest.approx(1 / 3)
    assert shares["top2"].value == pytest.approx(2 / 3)
    assert shares["top3"].value == pytest.approx(1.0)
    # Within 20%: map 0 exact; map 1 chosen 0.1 vs best 0.3 (no); map 2 chosen 0.1 vs 0.5 (no).
    assert shares["top1_within_20pct"].value == pytest.approx(1 / 3)


def test_within_20pct_accepts_close_candidates() -> None:
    voa = np.array([[0.5, 0.4]])
    aecd = np.array([[0.85, 1.0]])
    assert cordiality(voa, aecd)["top1"].value == 0.0
    assert cordiality(voa, aecd)["top1_within_20pct"].value == 1.0


def test_gap_table() -> None:
    voa = np.array([[1.0, 0.9, 0.5, 0.0], [2.0, 1.0, 1.0, 0.0]])
    gaps = gap_table(voa)
    assert gaps["voa1_voa2_pct"] == pytest.approx(100 * (0.1 + 0.5) / 2)
    assert gaps["voa1_voa3_pct"] == pytest.approx(100 * (0.5 + 0.5) / 2)


def test_agreement_share() -> None:
    voa = np.array([[0.0, 1.0]])
    aecd = np.array([[0.05, 0.5]])
    assert agreement_share(voa, aecd, np.array([[0.1, 0.1]])) == 0.5


def test_wilson_interval_contains_the_share() -> None:
    s = wilson(60, 100)
    assert s.lo < 0.6 < s.hi
    assert s.hi - s.lo == pytest.approx(0.19, abs=0.01)
    assert wilson(0, 10).lo == 0.0
