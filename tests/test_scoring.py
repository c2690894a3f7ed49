"""The per-robot shortcut the decision uses (``best_candidate`` over pre-ranked scores) picks
exactly what ``choose`` picks over every candidate of every robot."""

from __future__ import annotations

import random

from coordinator.normalise import Scored, choose
from coordinator.scoring import KindScores, RobotScores, best_candidate


def scores(rid: str, step: int, rng: random.Random) -> RobotScores:
    kinds = {}
    for kind in ("relocation", "localization"):
        steps = sorted(rng.sample(range(1, 30), rng.randint(0, 6)))
        voa = [rng.choice([0.0, 0.5, 1.0, rng.random()]) for _ in steps]
        score = [rng.choice([v, v / 2, None, float("nan")]) for v in voa]
        kinds[kind] = KindScores(1.0, 10.0, steps, [1.0] * len(steps), voa, score)
    return RobotScores(rid, "p", {"step": step, "seq": 1}, 0.0, kinds)


def every_candidate(sc: RobotScores, current: int) -> list[Scored]:
    return [
        Scored(sc.robot_id, kind, st, v, s)
        for kind, ks in sc.kinds.items()
        for st, v, s in zip(ks.steps, ks.voa, ks.score, strict=True)
        if st > current
    ]


def test_best_candidate_then_choose_equals_choose_over_everything() -> None:
    rng = random.Random(7)
    for _ in range(500):
        fleet = [scores(f"r{i}", rng.randint(0, 10), rng) for i in range(rng.randint(1, 6))]
        threshold = rng.choice([0.0, 0.2, -1.0])
        # The robot may have moved on since its scores were computed (current ≠ scored step).
        current = {sc.robot_id: sc.belief["step"] + rng.choice([0, 0, 1, 5]) for sc in fleet}
        busy = {sc.robot_id for sc in fleet if rng.random() < 0.2}
        everything = [c for sc in fleet for c in every_candidate(sc, current[sc.robot_id])]
        want = choose(everything, threshold, busy)
        best = [best_candidate(sc, current[sc.robot_id], threshold) for sc in fleet]
        got = choose([b for b in best if b is not None], threshold, busy)
        assert got == want
