"""The per-robot shortcut the decision uses (``best_candidate`` over pre-ranked scores) picks
exactly what ``choose`` picks over every candidate of every robot; one robot's job is scored
with its own noise model."""

from __future__ import annotations

import random

import numpy as np

from coordinator.decide.normalise import Scored, choose
from coordinator.decide.scoring import (
    RobotScores,
    TableJob,
    best_candidate,
    compute_table,
    intercepts_of,
    score_table,
)
from coordinator.settings import CoordinatorSettings
from coordinator.voa.engine import Belief, compute_voa
from robots.model.costmap import CostMap
from robots.model.motion import MotionNoise, Plan
from robots.wire.protocol import BeliefMsg, CandidateScore, Kind, KindScores


def belief(step: int, seq: int = 1) -> BeliefMsg:
    return BeliefMsg(
        robot_id="r1", plan_id="p", seq=seq, stamp=0.0, step=step, mean=(0, 0), cov=((0, 0), (0, 0))
    )


def scores(rid: str, step: int, rng: random.Random) -> RobotScores:
    kinds: dict[Kind, KindScores] = {}
    for kind in ("relocation", "localization"):
        steps = sorted(rng.sample(range(1, 30), rng.randint(0, 6)))
        voa = [rng.choice([0.0, 0.5, 1.0, rng.random()]) for _ in steps]
        score = [rng.choice([v, v / 2, None, float("nan")]) for v in voa]
        candidates = tuple(
            CandidateScore(step=st, flight_s=1.0, voa=v, score=sc)
            for st, v, sc in zip(steps, voa, score, strict=True)
        )
        kinds[kind] = KindScores(expected_cost=1.0, path_length=10.0, candidates=candidates)
    return RobotScores(rid, "p", belief(step), 0.0, kinds)


def every_candidate(sc: RobotScores, current: int) -> list[Scored]:
    return [
        Scored(sc.robot_id, kind, c.step, c.voa, c.score)
        for kind, ks in sc.kinds.items()
        for c in ks.candidates
        if c.step > current
    ]


def test_best_candidate_then_choose_equals_choose_over_everything() -> None:
    rng = random.Random(7)
    for _ in range(500):
        fleet = [scores(f"r{i}", rng.randint(0, 10), rng) for i in range(rng.randint(1, 6))]
        threshold = rng.choice([0.0, 0.2, -1.0])
        # The robot may have moved on since its scores were computed (current ≠ scored step).
        current = {sc.robot_id: sc.belief.step + rng.choice([0, 0, 1, 5]) for sc in fleet}
        busy = {sc.robot_id for sc in fleet if rng.random() < 0.2}
        everything = [c for sc in fleet for c in every_candidate(sc, current[sc.robot_id])]
        want = choose(everything, threshold, busy)
        best = [best_candidate(sc, current[sc.robot_id], threshold) for sc in fleet]
        got = choose([b for b in best if b is not None], threshold, busy)
        assert got == want


def test_a_robot_with_correlated_noise_is_scored_with_its_own_noise() -> None:
    # Path-frame noise on a diagonal plan and a correlated belief: every Gaussian of both
    # kinds is correlated.  The job must carry the noise model as the robot declared it.
    cmap = CostMap(np.random.default_rng(3).random((16, 16)))
    plan = Plan.from_waypoints([[2.0, 2.0], [14.0, 14.0]])
    noise = MotionNoise.path_frame(0.3, 0.1)
    cov = ((0.5, 0.1), (0.1, 0.3))
    settings = CoordinatorSettings(
        helper_home=(8.0, 8.0), max_candidates=4, localization_method="paper"
    )
    picks = intercepts_of(settings, plan, 3, 1.0)
    job = TableJob("r1", "p1", plan, noise, 3, cov, 3, tuple(i.step for i in picks))
    result = compute_table(settings, cmap, job)
    assert result.error is None and result.table is not None
    kinds = score_table(settings, result.table, plan, 3, picks)
    start = Belief(3, np.array(cov))
    for kind in ("relocation", "localization"):
        steps = [c.step for c in kinds[kind].candidates]
        voa = [c.voa for c in kinds[kind].candidates]
        # The plan's lattice of 4 candidates, less step 1 (passed).
        assert len(steps) == 3 and all(s > 3 for s in steps)
        want = compute_voa(cmap, plan, noise, kind, steps, belief=start, method="paper").voa
        # The table holds every step ahead, computed in one call: the same values.
        np.testing.assert_allclose(voa, want, rtol=1e-12, atol=1e-14)
        # Scored with isotropic noise instead, the values differ: the noise model matters.
        other = compute_voa(
            cmap, plan, MotionNoise.isotropic(0.2), kind, steps, belief=start, method="paper"
        ).voa
        assert not np.allclose(voa, other)
