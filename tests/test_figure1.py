"""The paper's Figure 1 as a scenario (coordinator/evaluation/figure1.py): the decision is the
argmax of the recorded scores in both settings, it changes with sensing as the VOA values say,
and the VOA values are what the simulator does (AECD)."""

from __future__ import annotations

from functools import cache
from typing import Any

import numpy as np
import pytest
from scipy.stats import t as student_t

from coordinator.evaluation import figure1
from robots.model.mapfiles import load_map
from robots.model.mapgen import figure1_map

RUNS = 20_000


@cache
def result() -> dict[str, Any]:
    return figure1.run(runs=RUNS, seed=3)


def test_the_bundled_map_is_the_generator_s() -> None:
    assert np.array_equal(load_map("example:figure1").values, figure1_map())


@pytest.mark.slow
def test_decision_is_the_argmax_of_the_recorded_scores_and_flips_with_sensing() -> None:
    res = result()
    decisions = {}
    for setting, row in res["settings"].items():
        scores = {rid: r["score"] for rid, r in row["robots"].items()}
        best = max(sorted(scores), key=lambda rid: scores[rid])  # ties: the lower id
        assert row["decision"] == best, (setting, scores)
        decisions[setting] = row["decision"]
    assert decisions["without_sensing"] != decisions["with_sensing"]
    blind, sensing = (res["settings"][s]["robots"] for s in figure1.SETTINGS)
    # As the VOA values say: sensing lowers robot 1's value below robot 2's, which has no
    # landmark in range and keeps its value.
    assert blind["r1"]["voa"] > blind["r2"]["voa"] > sensing["r1"]["voa"]
    assert sensing["r2"]["voa"] == blind["r2"]["voa"]
    assert sensing["r1"]["fixed_steps"] and not sensing["r2"]["fixed_steps"]
    assert decisions == res["paper_expects"]


@pytest.mark.slow
def test_figure1_values_are_inside_the_monte_carlo_intervals() -> None:
    res = result()
    rows = [r for s in res["settings"].values() for r in s["robots"].values()]
    # Bonferroni over the four (setting, robot) values at family-wise 1%.
    widen = student_t.ppf(1 - 0.01 / 8, RUNS - 1) / student_t.ppf(0.995, RUNS - 1)
    for r in rows:
        lo, hi = r["aecd_ci99"]
        half = widen * (hi - lo) / 2
        assert abs(r["voa"] - r["aecd"]) <= half, r


def test_another_landmarks_file_is_taken(tmp_path: Any) -> None:
    far = tmp_path / "far.yaml"
    far.write_text("landmarks: [{x: 5, y: 55}]\nsensing: {range: 2.0, cov: [0.5, 0.0, 0.5]}\n")
    _, landmarks, robots = figure1.load(far)
    assert landmarks.points.tolist() == [[5.0, 55.0]]
    assert all(r.fixes is None for r in robots)
    assert [r.step for r in robots] == [45, 45]
