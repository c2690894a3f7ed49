"""``voa load-bench --landmarks``: its robots report the landmark fixes the file gives them
(docs/model.md §11) — the post-fix covariance, ``fixed`` at a fixed step — so their beliefs
still follow the coordinator's prediction and are scored from its VOA tables; a tiny run with
the third kind loses nothing and computes no table for a fix."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from coordinator.bench.load_bench import parse_kinds, predicted_beliefs, robot_schedule
from coordinator.decide.scoring import TableJob, as_cov, compute_table
from coordinator.settings import CoordinatorSettings
from robots.model.costmap import CostMap
from robots.model.motion import MotionNoise, Plan, belief_covariances, step_covariances
from robots.model.sensing import Landmarks, Sensing, plan_fixes, predict

ROOT = Path(__file__).resolve().parents[1]
A, B = np.array([2.0, 2.0]), np.array([10.0, 8.0])  # the bench's robot 0, 10 one-metre steps
PLANS = [Plan.from_waypoints([A, B]), Plan.from_waypoints([B, A])]
NOISE = MotionNoise.isotropic(0.2)
#: By p_5 of robot 0's plans (there and back): its step 5 is fixed on both.
LANDMARKS = Landmarks(np.array([[6.1, 5.0]]), Sensing.of(0.5, [0.01, 0.0, 0.01]))


def test_the_third_kind_is_a_bench_kind() -> None:
    assert parse_kinds("relocation,approx_localization") == ["relocation", "approx_localization"]


def test_the_bench_robots_report_their_fixes_and_follow_the_coordinators_prediction() -> None:
    fixes = plan_fixes(PLANS[0], LANDMARKS, LANDMARKS.sensing)
    assert fixes is not None and fixes.indices == [5]
    covs, fixed = predicted_beliefs(PLANS[0], NOISE, LANDMARKS)
    q = step_covariances(PLANS[0], NOISE)
    np.testing.assert_array_equal(covs, predict(q, fixes, 0, np.zeros((2, 2)))[1])
    assert fixed.tolist() == [k == 5 for k in range(11)]
    # Without landmarks: §3's covariances, bit for bit, and no fix.
    plain, none = predicted_beliefs(PLANS[0], NOISE)
    np.testing.assert_array_equal(plain, belief_covariances(PLANS[0], NOISE))
    assert not none.any()
    # The schedule: 22 beliefs over the two plans, each with its step's post-fix covariance.
    beliefs = [json.loads(b) for _, b in robot_schedule("r0", PLANS, NOISE, 0, 22, 1.0, LANDMARKS)]
    assert [b["step"] for b in beliefs] == [*range(11), *range(11)]
    assert [b.get("fixed", False) for b in beliefs] == [k == 5 for k in range(11)] * 2
    s = CoordinatorSettings(kinds=["relocation"])
    for j, plan in enumerate(PLANS):
        first = beliefs[11 * j]
        table = compute_table(
            s,
            CostMap(np.random.default_rng(0).random((16, 16))),
            TableJob("r0", first["plan_id"], plan, NOISE, 0, as_cov(first["cov"]), 0, (3,),
                     fixes=plan_fixes(plan, LANDMARKS, LANDMARKS.sensing)),
        ).table  # fmt: skip
        assert table is not None
        for b in beliefs[11 * j : 11 * (j + 1)]:
            assert table.follows(b["plan_id"], b["step"], as_cov(b["cov"]), s.table_rtol), b


@pytest.mark.process  # a real router and coordinator
def test_a_tiny_load_bench_with_landmarks_scores_fixed_beliefs_from_tables(tmp_path: Path) -> None:
    landmarks = tmp_path / "landmarks.json"
    landmarks.write_text(
        json.dumps({"landmarks": [{"x": 8.8, "y": 5.6}], "sensing": {"range": 0.5,
                    "cov": [0.01, 0.0, 0.01]}})
    )  # fmt: skip
    argv = [
        "load-bench",
        *("--robots", "4", "--duration", "4", "--rest-rps", "20", "--rest-seconds", "1"),
        *("--kinds", "relocation,approx_localization", "--fix-cov", "0.05,0,0.05"),
        *("--landmarks", str(landmarks), "--probes", "1", "--json"),
    ]
    done = subprocess.run(
        [sys.executable, "-m", "coordinator.cli.main", *argv],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=90,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    doc = json.loads(done.stdout)
    assert doc["kinds"] == ["relocation", "approx_localization"]
    assert doc["landmarks"] == str(landmarks.resolve())
    assert doc["sent"] == 16 and doc["lost"] == 0 and doc["rejected"] == {}
    assert doc["unaccounted"] == 0 and doc["untimed"] == 0
    # Robot 2 (from (4, 2), starting at step 5) passes its fixed step 6, by the landmark; its
    # fixed belief follows its table like any other: no table is computed because a belief
    # departed from its prediction.
    assert doc["table_hits"] > 0
    assert doc["table_computations"] == {"first": 4}, doc["table_computations"]


@pytest.mark.process  # a real ``voa load-bench`` (refusing at once)
def test_a_landmarks_file_without_sensing_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "lm.yaml"
    path.write_text("landmarks: [{x: 1.0, y: 2.0}]\n")
    done = subprocess.run(
        [sys.executable, "-m", "coordinator.cli.main", "load-bench", "--landmarks", str(path)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 2 and "no sensing model" in done.stderr, done.stderr
