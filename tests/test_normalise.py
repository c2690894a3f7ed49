"""Normalisation strategies, feasibility and the decision rule of spec §10 (ties included)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from coordinator.decide.normalise import (
    MIN_FLIGHT_S,
    HelperConfig,
    Scored,
    candidate_lattice,
    choose,
    feasible_intercepts,
    normalise,
)
from robots.model.motion import Plan


def test_strategies() -> None:
    voa = [2.0, -1.0, 4.0]
    kw = {"path_length": 8.0, "remaining_cost": 4.0, "flight_s": [2.0, 0.5, 4.0]}
    assert normalise("none", voa, **kw) == voa  # type: ignore[arg-type]
    assert normalise("path_length", voa, **kw) == [0.25, -0.125, 0.5]  # type: ignore[arg-type]
    assert normalise("remaining_cost", voa, **kw) == [0.5, -0.25, 1.0]  # type: ignore[arg-type]
    # A helper closer than MIN_FLIGHT_S does not blow the score up.
    assert normalise("per_flight_second", voa, **kw) == [1.0, -1.0 / MIN_FLIGHT_S, 1.0]  # type: ignore[arg-type]


@pytest.mark.parametrize("remaining", [0.0, -3.0])
def test_remaining_cost_undefined_when_not_positive(remaining: float) -> None:
    out = normalise(
        "remaining_cost", [1.0, 2.0], path_length=1, remaining_cost=remaining, flight_s=[1, 1]
    )
    assert out == [None, None]
    assert choose([Scored("a", "relocation", 3, 1.0, s) for s in out], threshold=-1) is None


def test_unknown_strategy_is_refused() -> None:
    with pytest.raises(ValueError, match="unknown normalisation"):
        normalise("bogus", [1.0], path_length=1, remaining_cost=1, flight_s=[1])  # type: ignore[arg-type]


def test_choose_highest_above_threshold() -> None:
    c = [Scored("r1", "relocation", 5, 1.0, 0.1), Scored("r2", "relocation", 6, 3.0, 0.3)]
    assert choose(c, 0.0) == c[1]
    assert choose(c, 0.3) is None  # strictly above
    assert choose(c, 0.0, busy_robots={"r2"}) == c[0]
    assert choose(c, 0.0, helpers_free=0) is None


def test_ties_go_to_lowest_robot_then_earliest_step() -> None:
    c = [
        Scored("r2", "relocation", 3, 1.0, 0.5),
        Scored("r1", "relocation", 9, 1.0, 0.5),
        Scored("r1", "localization", 4, 1.0, 0.5),
        Scored("r1", "relocation", 4, 1.0, 0.5),
    ]
    best = choose(c, 0.0)
    assert best is not None and (best.robot_id, best.step) == ("r1", 4)
    # The kind breaks the last tie, so the answer never depends on the input order.
    assert best.kind == "localization"
    assert choose(list(reversed(c)), 0.0) == best


def test_non_finite_scores_never_win() -> None:
    c = [
        Scored("r1", "relocation", 2, 1.0, math.nan),
        Scored("r1", "relocation", 3, 1.0, math.inf),
        Scored("r2", "relocation", 3, 1.0, 0.1),
    ]
    assert choose(c, 0.0) == c[2]


@given(
    st.lists(
        st.tuples(
            st.sampled_from(["a", "b", "c"]),
            st.sampled_from(["relocation", "localization"]),
            st.integers(1, 20),
            st.sampled_from([0.0, 0.5, 1.0, -1.0]),
        ),
        max_size=30,
    )
)
def test_choose_is_order_independent_and_maximal(rows: list[tuple[str, str, int, float]]) -> None:
    cands = [Scored(r, k, s, v, v) for r, k, s, v in rows]
    best = choose(cands, -0.25)
    assert choose(list(reversed(cands)), -0.25) == best
    above = [c for c in cands if c.score is not None and c.score > -0.25]
    if best is None:
        assert not above
    else:
        assert best.score == max(c.score for c in above if c.score is not None)


def test_feasible_intercepts_respect_time_and_range() -> None:
    plan = Plan.from_waypoints([[0.0, 0.0], [40.0, 0.0]])  # m = 40, 1 m steps
    slow = HelperConfig(home=(20.0, 10.0), speed=1.0, range_m=1000.0)
    got = feasible_intercepts(
        plan, current_step=0, robot_speed=1.0, helper=slow, max_candidates=100
    )
    for i in got:
        dist = float(np.hypot(i.step - 20.0, 10.0))
        assert i.flight_s == pytest.approx(dist) and dist <= i.step
    assert got and all(0 < i.step < plan.m for i in got)
    assert got[0].step == 13  # √((20−x)² + 10²) ≤ x from x = 12.5 on
    short = HelperConfig(home=(20.0, 0.0), speed=100.0, range_m=10.0)
    steps = [i.step for i in feasible_intercepts(plan, 10, 1.0, short, 100)]
    assert steps == list(range(15, 26))  # out and back within 10 m
    thin = feasible_intercepts(plan, 0, 1.0, HelperConfig((0, 0), 100.0, 1e6), max_candidates=5)
    steps = [i.step for i in thin]
    assert steps == [1, 11, 20, 29, 39] == candidate_lattice(plan.m, 5)
    # Later beliefs keep the same candidates, less those passed (so VOA tables stay valid).
    later = feasible_intercepts(plan, 15, 1.0, HelperConfig((0, 0), 100.0, 1e6), max_candidates=5)
    assert [i.step for i in later] == [20, 29, 39]


@pytest.mark.parametrize("k", [1, 2, 3, 5, 15, 40])
def test_the_candidate_lattice_spreads_k_distinct_interior_steps(k: int) -> None:
    for m in range(2, 200):
        got = candidate_lattice(m, k)
        assert got == sorted(set(got)) and all(0 < l < m for l in got)
        assert len(got) == min(k, m - 1)
        if k > 1 and m - 1 > k:
            assert got[0] == 1 and got[-1] == m - 1
