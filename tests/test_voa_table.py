"""A robot's VOA table: while its beliefs follow the model's prediction, scoring a later belief
from the table gives what computing from scratch gives — the same VOA, the same scores, the same
decision — and any departure (covariance, plan, an earlier step) is seen."""

from __future__ import annotations

import numpy as np
import pytest

from coordinator.decide.normalise import choose
from coordinator.decide.scoring import (
    RobotScores,
    TableJob,
    VoaTable,
    best_candidate,
    compute_table,
    fill_job,
    intercepts_of,
    score_table,
)
from coordinator.settings import CoordinatorSettings
from drone.feasibility import DroneState
from robots.model.costmap import CostMap
from robots.model.motion import MotionNoise, Plan, belief_covariances
from robots.wire.protocol import BeliefMsg, KindScores

CMAP = CostMap(np.random.default_rng(11).random((24, 24)), resolution=0.5)
NOISE = MotionNoise.isotropic(0.02)
PLANS = {
    "r1": Plan.from_waypoints([[1.0, 1.0], [10.0, 2.0], [10.0, 10.0]], step_length=1.0),
    "r2": Plan.from_waypoints([[2.0, 10.0], [11.0, 6.0]], step_length=0.75),
}


def all_ahead(rid: str, step: int) -> tuple[int, ...]:
    return tuple(range(step + 1, PLANS[rid].m))


def settings(**kw: object) -> CoordinatorSettings:
    base: dict[str, object] = {
        "helper_home": (6.0, 6.0),
        "helper_speed": 2.0,
        "max_candidates": 6,
        "normalisation": "remaining_cost",
    }
    return CoordinatorSettings(**(base | kw))  # type: ignore[arg-type]


def cov_at(plan: Plan, step: int, start_cov: np.ndarray, start: int = 0) -> np.ndarray:
    """What a robot that follows the model believes at ``step``: Σ_start plus its Q_k."""
    return belief_covariances(plan, NOISE, start, start_cov)[step]


def table(
    rid: str, step: int, cov: np.ndarray, s: CoordinatorSettings, steps: tuple[int, ...] = ()
) -> VoaTable:
    """A table from the belief ``(step, cov)`` at ``steps`` (default: every step ahead)."""
    c = ((cov[0, 0], cov[0, 1]), (cov[1, 0], cov[1, 1]))
    job = TableJob(rid, "p-" + rid, PLANS[rid], NOISE, step, c, step, steps or all_ahead(rid, step))
    result = compute_table(s, CMAP, job)
    assert result.error is None and result.table is not None
    return result.table


def as_tuple(cov: np.ndarray) -> tuple[tuple[float, float], tuple[float, float]]:
    return ((float(cov[0, 0]), float(cov[0, 1])), (float(cov[1, 0]), float(cov[1, 1])))


def columns(ks: KindScores) -> tuple[list[int], list[float], list[float], list[float | None]]:
    """One kind's candidates as columns: steps, flight times, VOA, scores."""
    c = ks.candidates
    return [x.step for x in c], [x.flight_s for x in c], [x.voa for x in c], [x.score for x in c]


@pytest.mark.parametrize("method", ["exact", "paper"])
@pytest.mark.parametrize("drone", [False, True])
def test_a_decision_from_reused_tables_equals_one_from_scratch(method: str, drone: bool) -> None:
    s = settings(localization_method=method)
    # A correlated belief with the paper recipe; an isotropic one keeps exact's fast rule.
    start_cov = np.array([[0.05, 0.01], [0.01, 0.03]]) if method == "paper" else 0.04 * np.eye(2)
    helper = DroneState((5.0, 7.0), (6.0, 6.0), 2.0, 900.0, reserve_s=30.0)
    tables = {rid: table(rid, 2, start_cov, s) for rid in PLANS}
    for later in (3, 5, 8):
        reused, fresh = [], []
        for rid, plan in PLANS.items():
            cov = cov_at(plan, later, start_cov, 2)
            assert tables[rid].follows("p-" + rid, later, as_tuple(cov), s.table_rtol)
            picks = intercepts_of(s, plan, later, 1.0, helper if drone else None)
            assert not tables[rid].missing(i.step for i in picks)
            old = score_table(s, tables[rid], plan, later, picks)
            fresh_table = table(rid, later, cov, s, tuple(i.step for i in picks))
            new = score_table(s, fresh_table, plan, later, picks)
            for kind in s.kinds:
                (a_steps, a_flight, a_voa, a_score) = columns(old[kind])
                (b_steps, b_flight, b_voa, b_score) = columns(new[kind])
                assert a_steps == b_steps and a_steps and a_flight == b_flight
                scale = max(np.abs(b_voa).max(), np.abs(CMAP.values).max())
                np.testing.assert_allclose(a_voa, b_voa, rtol=0, atol=1e-9 * scale)
                np.testing.assert_allclose(
                    old[kind].expected_cost, new[kind].expected_cost, rtol=1e-12
                )
                np.testing.assert_allclose(a_score, b_score, rtol=1e-8, atol=1e-12)  # type: ignore[arg-type]
            belief = BeliefMsg(
                robot_id=rid,
                plan_id="p-" + rid,
                seq=later,
                stamp=float(later),
                step=later,
                mean=tuple(plan.points[later]),
                cov=as_tuple(cov),
            )
            reused.append(RobotScores(rid, "p-" + rid, belief, 0.0, old))
            fresh.append(RobotScores(rid, "p-" + rid, belief, 0.0, new))
        pick = [best_candidate(r, later, s.threshold) for r in reused]
        want = [best_candidate(r, later, s.threshold) for r in fresh]
        got = choose([p for p in pick if p], s.threshold)
        expect = choose([w for w in want if w], s.threshold)
        assert got is not None and expect is not None
        assert (got.robot_id, got.kind, got.step) == (expect.robot_id, expect.kind, expect.step)
        assert got.score == pytest.approx(expect.score, rel=1e-8)


def test_the_table_sees_every_departure_from_the_prediction() -> None:
    s = settings()
    start = np.array([[0.04, 0.0], [0.0, 0.04]])
    t = table("r1", 3, start, s)
    plan = PLANS["r1"]
    ok = as_tuple(cov_at(plan, 9, start, 3))
    assert t.follows("p-r1", 9, ok, s.table_rtol)
    assert t.follows("p-r1", 3, as_tuple(start), s.table_rtol)
    # Rounding of a robot's own running sum is within the tolerance...
    nudged = as_tuple(cov_at(plan, 9, start, 3) * (1 + 1e-13))
    assert t.follows("p-r1", 9, nudged, s.table_rtol)
    # ...a covariance reset by an assist, a drift, another plan or an earlier step is not.
    assert not t.follows("p-r1", 9, ((0.0, 0.0), (0.0, 0.0)), s.table_rtol)
    assert not t.follows("p-r1", 9, as_tuple(cov_at(plan, 9, start, 3) * (1 + 1e-6)), 1e-9)
    assert not t.follows("p-other", 9, ok, s.table_rtol)
    assert not t.follows("p-r1", 2, as_tuple(start), s.table_rtol)
    assert not t.follows("p-r1", plan.m + 1, ok, s.table_rtol)
    assert t.expected_cost(9) == pytest.approx(float(t.unassisted[10:].sum()))
    described = t.describe()
    assert (described.id, described.step, described.seq, described.cov) == (t.id, 3, 3, t.cov)


def test_a_table_covers_every_step_ahead_and_the_last_step_has_none() -> None:
    s = settings()
    plan = PLANS["r2"]
    t = table("r2", 4, np.zeros((2, 2)), s)
    for kind in s.kinds:
        finite = np.flatnonzero(np.isfinite(t.voa[kind]))
        assert finite.tolist() == list(range(5, plan.m))
    end = table("r2", plan.m - 1, cov_at(plan, plan.m - 1, np.zeros((2, 2))), s)
    assert all(np.isnan(v).all() for v in end.voa.values())
    assert end.expected_cost(plan.m - 1) > 0
    picks = intercepts_of(s, plan, plan.m - 1, 1.0)
    assert picks == [] and not end.ahead_missing()
    assert all(ks.candidates == () for ks in score_table(s, end, plan, plan.m - 1, picks).values())
    # At the goal there is nothing left: no candidate, no remaining cost, and no engine error.
    at_goal = compute_table(
        s, CMAP, TableJob("r2", "p-r2", plan, NOISE, plan.m, ((0.1, 0), (0, 0.1)))
    )
    assert at_goal.error is None and at_goal.table is not None
    assert at_goal.table.expected_cost(plan.m) == 0.0


def test_a_table_filled_in_pieces_equals_one_computed_whole() -> None:
    s = settings(localization_method="paper")
    plan, cov = PLANS["r1"], ((0.03, 0.0), (0.0, 0.03))
    whole = table("r1", 2, np.asarray(cov), s)
    first = compute_table(s, CMAP, TableJob("r1", "p-r1", plan, NOISE, 2, cov, 2, (5, 9)))
    assert first.table is not None and first.fill_of is None
    part = first.table
    assert part.missing([5, 9, 10]) == [10] and 5 not in part.ahead_missing()
    while part.ahead_missing():
        piece = compute_table(s, CMAP, fill_job(part, plan, NOISE, part.ahead_missing()[:7], True))
        assert piece.table is not None and piece.fill_of == part.id and piece.piece
        part = part.merged(piece.table)
    assert part.id == first.table.id and part.computed_at == first.table.computed_at
    for kind in s.kinds:
        np.testing.assert_allclose(part.voa[kind], whole.voa[kind], rtol=1e-12, atol=1e-14)
