"""Second assists after a relocation (docs/model.md §13): their VOA comes from the belief the
relocation leaves — the robot on its plan at step ``l₁``, covariance zero — and that is what
the Monte Carlo realises; the service scores them from a table of that belief, the planner
plans them only together with their relocation, and a plan never sends one first."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from test_flights import BELIEF_STEP, STEP_S, Service, free, scores, view

from coordinator.decide.normalise import Scored, candidate_lattice
from coordinator.decide.planner import Candidate, Flight, PlanResult, Visit
from coordinator.decide.scoring import (
    FollowUp,
    TableJob,
    after_relocation_job,
    compute_table,
    followup_scores,
)
from coordinator.service.flights import first_visits, planner_candidates
from coordinator.service.store import Store
from coordinator.settings import CoordinatorSettings, KindName
from coordinator.voa.aecd import agreement, run_aecd
from coordinator.voa.engine import Belief
from robots.model.costmap import CostMap
from robots.model.mapgen import paper_random_map
from robots.model.motion import MotionNoise, Plan

ZERO = ((0.0, 0.0), (0.0, 0.0))


def paper_case() -> tuple[CostMap, Plan, MotionNoise]:
    """The paper's setting: map 0, the straight path (10, 10) → (70, 70), ΔΣ = 0.2."""
    plan = Plan.from_waypoints([[10.0, 10.0], [70.0, 70.0]], step_length=1.0)
    return CostMap(paper_random_map(0)), plan, MotionNoise.isotropic(0.2)


@pytest.mark.slow  # ~10 s: the Monte Carlo of both kinds at 20 000 paired runs
@pytest.mark.parametrize("kind", ["relocation", "localization"])
def test_a_second_assist_is_what_the_monte_carlo_realises_after_the_relocation(
    kind: KindName,
) -> None:
    """The paired runs start where a relocation at l₁ leaves the robot (on its plan, no
    deviation) and drive on with the plan's noise: the cost with and without the second
    assist, on the same draws, is the second assist's realised value."""
    cmap, plan, noise = paper_case()
    l1 = 30
    lattice = candidate_lattice(plan.m, 15)
    base = TableJob("r", "p", plan, noise, 0, ZERO, kinds=(kind,))
    job = after_relocation_job(base, l1, lattice)
    assert job.step == l1 and job.cov == ZERO and job.after == l1 and job.piece
    assert list(job.steps) == [l for l in lattice if l > l1]
    result = compute_table(CoordinatorSettings(kinds=[kind]), cmap, job)
    assert result.table is not None and result.after == l1
    steps = list(job.steps)
    voa = result.table.voa[kind][steps]
    mc = run_aecd(
        cmap, plan, noise, kind, steps, runs=20_000, seed=7, belief=Belief(l1, np.zeros((2, 2)))
    )
    check = agreement(voa, mc)
    assert check.all_inside, (steps, np.round(check.z, 2).tolist())
    assert check.width_share < 0.35  # narrow enough to mean something
    # A negative control: valued from the robot's own belief at l₁ instead (no relocation),
    # the second assist is worth more than the Monte Carlo after a relocation realises.
    own = TableJob("r", "p", plan, noise, l1, ((6.0, 0.0), (0.0, 6.0)), steps=tuple(steps))
    blind = compute_table(CoordinatorSettings(kinds=[kind]), cmap, own).table
    assert blind is not None
    assert not agreement(blind.voa[kind][steps], mc).all_inside


def test_second_assists_are_scored_by_the_policy_from_the_relocations_table() -> None:
    cmap, plan, noise = paper_case()
    l1 = 40
    lattice = candidate_lattice(plan.m, 15)
    job = after_relocation_job(TableJob("r", "p", plan, noise, 0, ZERO), l1, lattice)
    for strategy in ("path_length", "remaining_cost", "per_flight_second"):
        settings = CoordinatorSettings(normalisation=strategy, kinds=["relocation"])
        table = compute_table(settings, cmap, job).table
        assert table is not None
        ups = followup_scores(settings, table, plan, speed=5.0)
        assert [f.scored.step for f in ups] == list(job.steps)
        for f in ups:
            v, l = f.scored.voa, f.scored.step
            assert f.after == l1 and f.scored.kind == "relocation"
            assert v == pytest.approx(float(table.voa["relocation"][l]))
            want = {
                "path_length": v / plan.length,
                "remaining_cost": v / table.expected_cost(l1),
                "per_flight_second": v
                / max(float(np.hypot(*(plan.points[l] - plan.points[l1]))) / 5.0, 1.0),
            }[strategy]
            assert f.scored.score == pytest.approx(want, rel=1e-12)


def test_the_planner_gets_one_second_assist_per_step_after_the_relocation() -> None:
    v = view("r1", BELIEF_STEP)
    assert v.belief is not None
    s = scores("r1", v.belief, {"relocation": [(10, 0.3)]})
    ups = (
        FollowUp(Scored("r1", "relocation", 30, 5.0, 0.5), 10),
        FollowUp(Scored("r1", "localization", 30, 7.0, 0.7), 10),
        FollowUp(Scored("r1", "localization", 40, 1.0, 0.0), 10),  # at the threshold
        FollowUp(Scored("r1", "localization", 1, 1.0, 0.9), 1),  # its relocation is behind
    )
    s = type(s)(s.robot_id, s.plan_id, s.belief, s.computed_at, s.kinds, followups=ups)
    out = planner_candidates([(s, v)], 0.0)
    seconds = [c for c in out if c.after is not None]
    assert [(c.kind, c.step, c.after) for c in seconds] == [("localization", 30, 10)]
    assert seconds[0].time_s == pytest.approx((30 - BELIEF_STEP) * STEP_S)
    assert [(c.kind, c.step, c.after) for c in out if c.after is None] == [("relocation", 10, None)]


def test_a_plan_never_sends_a_second_assist_first() -> None:
    c = Candidate("r", "localization", 20, 0.9, 0.9, (0.0, 0.0), 10.0, after=10)
    first = Candidate("q", "relocation", 5, 0.5, 0.5, (0.0, 0.0), 5.0)
    flights = (
        Flight("d1", (Visit(c, 0.0, 10.0),), 0.0, 20.0, 20.0, 0.9),
        Flight("d2", (Visit(first, 0.0, 5.0),), 0.0, 10.0, 10.0, 0.5),
    )
    result = PlanResult(flights, 1.4, "milp", True, 0.5, flights, 2, 4, 0.001)
    got = first_visits(result, {"d1": True, "d2": True})
    assert [(f.drone_id, s.robot_id) for f, s in got] == [("d2", "q")]


def test_a_flight_plans_the_relocation_then_its_second_assist(tmp_path: Path) -> None:
    """One drone: r1's relocation at step 10 is worth little alone, its second assist at step
    30 (from the zero belief) a lot; the decision sends the relocation, its record's flight
    holds both, the second marked ``after``."""
    with Store(tmp_path / "voa.db") as store:
        svc = Service(store, [free("d1", (0.0, 0.0))])
        svc.score({"r1": {"relocation": [(10, 0.3)]}, "r2": {"relocation": [(12, 0.5)]}})
        r1 = svc.shared.scores["r1"]
        ups = (FollowUp(Scored("r1", "localization", 30, 9.0, 0.9), 10),)
        svc.shared.scores["r1"] = type(r1)(
            r1.robot_id, r1.plan_id, r1.belief, r1.computed_at, r1.kinds, followups=ups
        )
        [d] = svc.decisions.plan_flights(10.0)
        assert (d.robot_id, d.kind, d.step) == ("r1", "relocation", 10)
        flight = d.record.flight
        assert flight is not None
        seq = [(v.robot_id, v.kind, v.step, v.after) for v in flight.sequence]
        assert ("r1", "localization", 30, 10) in seq
        assert seq[0] == ("r1", "relocation", 10, None)
        doc: dict[str, Any] = json.loads(d.record.model_dump_json())
        assert doc["flight"]["sequence"][0].get("after") is None  # left out for a first
        assert any(v.get("after") == 10 for v in doc["flight"]["sequence"])
