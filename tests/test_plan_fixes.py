"""``sensing.plan_fixes`` finds a plan's fixed steps without the (steps × landmarks) array of
every distance, and finds exactly the steps that array gives: ``|p_k − l|² ≤ range²`` as numpy
computes it, step 0 never, range 0 nothing — on random plans and landmarks, on landmarks
placed exactly at the range and a rounding error either side of it, and on rotated and
far-from-origin coordinates.  100 000 landmarks and 2000 steps take milliseconds and
megabytes (the brute-force array would be 3.2 GB)."""

from __future__ import annotations

import time
import tracemalloc

import numpy as np
import pytest

from robots.model.motion import Plan
from robots.model.sensing import Fixes, Landmarks, Sensing, plan_fixes

COV = [0.01, 0.0, 0.01]


def brute_force(plan: Plan, landmarks: Landmarks, sensing: Sensing) -> Fixes | None:
    """The definition, as plan_fixes computed it before: every distance at once."""
    if len(landmarks.points) == 0 or sensing.range == 0:
        return None
    d2 = ((plan.points[:, None, :] - landmarks.points[None, :, :]) ** 2).sum(axis=2)
    steps = d2.min(axis=1) <= sensing.range**2
    steps[0] = False
    return Fixes(steps, sensing.cov) if steps.any() else None


def same(a: Fixes | None, b: Fixes | None) -> bool:
    if a is None or b is None:
        return a is b
    return bool(np.array_equal(a.steps, b.steps) and np.array_equal(a.cov, b.cov))


def random_plan(rng: np.random.Generator, size: float, offset: float = 0.0) -> Plan:
    waypoints = offset + rng.random((int(rng.integers(2, 6)), 2)) * size
    # 10 to 2000 steps or so: the brute force stays quick.
    return Plan.from_waypoints(waypoints, step_length=size / float(rng.uniform(5.0, 400.0)))


@pytest.mark.parametrize("seed", range(40))
def test_the_same_steps_as_every_distance_on_random_inputs(seed: int) -> None:
    rng = np.random.default_rng(seed)
    size = float(rng.choice([5.0, 50.0, 500.0]))
    offset = float(rng.choice([0.0, -1e3, 1e5]))
    plan = random_plan(rng, size, offset)
    n = int(rng.choice([1, 3, 50, 2000]))
    points = offset + rng.random((n, 2)) * size * 1.2 - 0.1 * size
    landmarks = Landmarks(points)
    for range_ in (0.0, 1e-9, 0.1, 1.0, float(rng.uniform(0.1, size)), 10 * size):
        sensing = Sensing.of(range_, COV)
        assert same(plan_fixes(plan, landmarks, sensing), brute_force(plan, landmarks, sensing))


@pytest.mark.parametrize("seed", range(10))
def test_landmarks_at_the_range_and_an_ulp_either_side_are_decided_as_by_the_definition(
    seed: int,
) -> None:
    rng = np.random.default_rng(100 + seed)
    offset = float(rng.choice([0.0, 1e4]))
    plan = random_plan(rng, 40.0, offset)
    range_ = float(rng.uniform(0.2, 3.0))
    k = rng.integers(0, plan.m + 1, size=30)
    angle = rng.uniform(0, 2 * np.pi, size=30)
    on = plan.points[k] + range_ * np.stack([np.cos(angle), np.sin(angle)], axis=1)
    # Axis-aligned ones too, where the squared distance can be range² exactly.
    on = np.concatenate(
        [on, plan.points[k[:10]] + [range_, 0.0], plan.points[k[10:20]] - [0.0, range_]]
    )
    sensing = Sensing.of(range_, COV)
    for marks in (on, np.nextafter(on, np.inf), np.nextafter(on, -np.inf)):
        for picked in (marks, marks[:1], marks[::7]):
            lm = Landmarks(picked)
            assert same(plan_fixes(plan, lm, sensing), brute_force(plan, lm, sensing))
    # On a planned point: fixed (unless it is the start's), and never with range 0.
    on_points = Landmarks(plan.points[[0, plan.m]])
    got = plan_fixes(plan, on_points, Sensing.of(plan.step_length / 4, COV))
    assert got is not None and got.indices == [plan.m]
    assert plan_fixes(plan, on_points, Sensing.of(0.0, COV)) is None


def test_only_the_start_in_range_and_nothing_near_give_none() -> None:
    plan = Plan.from_waypoints([[0.0, 0.0], [10.0, 0.0]], step_length=1.0)
    sensing = Sensing.of(0.5, COV)
    assert plan_fixes(plan, Landmarks([[-0.2, 0.0]]), sensing) is None  # the start only
    assert plan_fixes(plan, Landmarks([[5.0, 30.0]]), sensing) is None  # nothing near
    assert plan_fixes(plan, Landmarks(np.zeros((0, 2))), sensing) is None
    assert plan_fixes(plan, None, sensing) is None
    assert plan_fixes(plan, Landmarks([[5.0, 0.0]]), None) is None
    got = plan_fixes(plan, Landmarks([[5.0, 0.5]]), sensing)  # exactly at the range
    assert got is not None and got.indices == [5]
    np.testing.assert_array_equal(got.cov, sensing.cov)


def test_a_hundred_thousand_landmarks_and_two_thousand_steps_are_quick_and_small() -> None:
    rng = np.random.default_rng(7)
    landmarks = Landmarks(rng.random((100_000, 2)) * 1000.0)
    # A 2000 m loop across the map at 1 m steps: m = 2000.
    corners = np.array([[100.0, 100.0], [600.0, 100.0], [600.0, 600.0], [100.0, 600.0]])
    plan = Plan.from_waypoints(np.concatenate([corners, corners[:1]]), step_length=1.0)
    assert plan.m == 2000
    sensing = Sensing.of(2.0, COV)
    plan_fixes(plan, landmarks, sensing)  # scipy imported, caches warm
    tracemalloc.start()
    t0 = time.perf_counter()
    try:
        got = plan_fixes(plan, landmarks, sensing)
        elapsed = time.perf_counter() - t0
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert got is not None
    # ~0.3 s here on a loaded 2-core machine; the array of every distance is 3.2 GB.
    assert elapsed < 2.0, elapsed
    assert peak < 64 * 2**20, peak
    # Those steps are the definition's at every step, found here by another route: the
    # landmarks sorted by x, and at each step the exact test over those with |Δx| ≤ range
    # (a pair farther apart along x is farther apart than the range; 1 % of margin).
    order = np.argsort(landmarks.points[:, 0])
    marks, xs = landmarks.points[order], landmarks.points[order, 0]
    reach = 1.01 * sensing.range
    lo = np.searchsorted(xs, plan.points[:, 0] - reach, side="left")
    hi = np.searchsorted(xs, plan.points[:, 0] + reach, side="right")
    expected = np.zeros(plan.m + 1, dtype=bool)
    for k in range(1, plan.m + 1):
        d2 = ((plan.points[k] - marks[lo[k] : hi[k]]) ** 2).sum(axis=1)
        expected[k] = bool((d2 <= sensing.range**2).any())
    np.testing.assert_array_equal(got.steps, expected)
    assert 0 < expected.sum() < plan.m
