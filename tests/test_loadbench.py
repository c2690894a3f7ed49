"""``voa load-bench`` at tiny scale (real router and coordinator processes, loopback): the
small default setting and a tiny real setting (floor plan, both kinds); its belief schedule,
its targets and refusals; and the coordinator's belief → VOA bookkeeping it reads."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from coordinator.bench.load_bench import (
    cut_polyline,
    parse_kinds,
    plans_needed,
    robot_schedule,
    start_steps,
    targets,
)
from coordinator.bench.sse_client import Reader, count_frames
from coordinator.service.metrics import LatencyWindow
from robots.model.motion import MotionNoise, Plan, belief_covariances

ROOT = Path(__file__).resolve().parents[1]


#: The small default setting, briefly.
SMALL = ("--robots", "20", "--duration", "3", "--rest-rps", "50")


def load_bench(*argv: str, timeout: float) -> dict[str, Any]:
    """``voa load-bench <argv> --json``, which must succeed: its figures."""
    done = subprocess.run(
        [sys.executable, "-m", "coordinator.cli.main", "load-bench", *argv, "--json"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    return dict(json.loads(done.stdout))


def test_load_bench_small_scale_loses_nothing_and_reports_every_field() -> None:
    t0 = time.monotonic()
    doc = load_bench(*SMALL, "--probes", "2", timeout=60)
    assert time.monotonic() - t0 < 40
    for name in (
        "robots rate sent accounted lost latency_p50_ms latency_p99_ms rest_robots_p99_ms "
        "rest_decisions_p99_ms rest_health_p99_ms baseline_bus_p99_ms ratios machine targets"
    ).split():
        assert name in doc, name
    assert doc["robots"] == 20 and doc["sent"] == 60
    assert doc["lost"] == 0 and doc["accounted"] == 60 and doc["rejected"] == {}
    # Every belief is either timed to its VOA or superseded by the next one of its robot.
    assert doc["timed"] + doc["superseded"] == 60 and doc["untimed"] == 0
    assert 0 < doc["latency_p50_ms"] <= doc["latency_p99_ms"] < 5000
    assert doc["e2e_probe_n"] > 0
    assert all(math.isfinite(v) for v in doc["ratios"].values())
    assert doc["targets"]["no_lost_beliefs"]
    assert doc["sse_clients"] == 0 and "sse_lag_p99_ms" not in doc


@pytest.mark.timeout(120)
def test_load_bench_on_a_dask_local_cluster_loses_nothing_and_counts_its_workers() -> None:
    """``--dask-workers 2``: the coordinator computes on a LocalCluster the bench started
    (VOA_DASK_SCHEDULER), whose worker processes' CPU is counted as the VOA workers'."""
    doc = load_bench(*SMALL, "--dask-workers", "2", timeout=100)
    assert doc["dask_workers"] == 2 and "LocalCluster of 2 workers" in doc["setting"]
    assert doc["lost"] == 0 and doc["untimed"] == 0 and doc["voa_compute_errors"] == 0
    assert doc["voa_computations"] > 0 and doc["cpu_cores"]["voa_workers"] > 0
    assert doc["targets"]["no_lost_beliefs"]


@pytest.mark.timeout(60)
def test_the_overhead_bench_times_both_pools_on_the_same_chunks(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """``--dask-overhead``'s measurement on its small chunk, a few repeats: both pools give
    engine times and round trips, each round trip above its engine time."""
    from coordinator.bench import dask_bench

    monkeypatch.setattr(dask_bench, "REPEATS", dict.fromkeys(dask_bench.REPEATS, 3))
    small = [c for c in dask_bench.cases() if c.name == "small"]
    figures = dask_bench.measure(1, small)["small"]
    assert set(figures) == {"local", "dask"}
    for timing in figures.values():
        assert 0 < timing.engine_s < timing.round_trip_s < 5 and timing.overhead_s > 0


def test_load_bench_real_setting_tiny_both_kinds_tables_and_targets() -> None:
    """A floor plan at 0.05 m, free-space paths, both kinds, 15 candidates: every belief
    reaches a decision (most from the robots' VOA tables, since the beliefs follow the
    model's prediction), robots start new plans, and the targets are reported by name."""
    argv = [
        "load-bench",
        *("--map", "floorplan:1:6x6", "--path-length", "2", "--step-length", "0.25"),
        *("--kinds", "relocation,localization", "--delta-sigma", "0.05", "--candidates", "15"),
        *("--robots", "3", "--duration", "5", "--rest-rps", "50", "--probes", "2", "--json"),
        *("--sse-clients", "2"),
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
    assert doc["map_cells"] == [120, 120] and doc["resolution_m"] == 0.05
    assert doc["path_steps"] == 8 and doc["kinds"] == ["relocation", "localization"]
    assert doc["noise_q"] == [[0.05, 0.0], [0.0, 0.05]]
    assert set(doc["targets"]) == {
        "no_lost_beliefs",
        "table_p99_le_250ms",
        "recompute_p99_le_1s",
        "rest_robots_p99_le_20ms",
        "rest_decisions_p99_le_20ms",
    }
    assert doc["sent"] == 15 and doc["lost"] == 0 and doc["rejected"] == {}
    assert doc["unaccounted"] == 0 and doc["untimed"] == 0
    assert doc["targets"]["no_lost_beliefs"]
    # Robot 2 starts at step 5 of 8 and drives on into its second plan.
    assert doc["plans_started"] > doc["robots"]
    assert doc["table_hits"] > 0 and 0 < doc["table_hit_rate"] <= 1
    assert doc["table_computations"].get("first") == 3
    n_table, n_recompute = doc["decision_table_n"], doc["decision_recompute_n"]
    assert n_table + n_recompute + doc["superseded"] == 15
    assert abs(doc["decision_table_share"] - n_table / (n_table + n_recompute)) < 1e-12
    assert 0 < doc["decision_table_p50_ms"] <= doc["decision_table_p99_ms"] < 5000
    assert 0 < doc["decision_recompute_p50_ms"] <= doc["decision_recompute_p99_ms"] < 60000
    assert set(doc["cpu_cores"]) >= {"coordinator", "voa_workers", "router", "sse_clients"}
    assert doc["cpu_cores"]["voa_workers"] > 0
    # Two /events readers got the same whole stream: no gap, drop or resync; beliefs seen.
    per = doc["sse_events_per_client"]
    assert doc["sse_clients"] == 2 and len(per) == 2 and per[0] == per[1] > 0
    assert doc["sse_gaps"] == doc["sse_drops"] == doc["sse_resyncs"] == doc["sse_errors"] == 0
    assert doc["sse_clients_dropped"] == 0 and doc["sse_events_published"]["robot"] > 0
    assert doc["sse_lag_n"] > 0 and 0 < doc["sse_lag_p50_ms"] <= doc["sse_lag_p99_ms"] < 5000


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--kinds", "relocation,drone"], "--kinds"),
        (["--path-length", "5"], "need --map"),
        (["--map", "floorplan:1:6x6", "--path-length", "0.5"], "at least 4 steps"),
        (["--map", "nowhere.npy"], "not found"),
        (["--delta-sigma", "-1"], "ΔΣ"),
        (["--q", "1,2"], "--q needs 3 numbers"),
        (["--sse-clients", "-1"], "--sse-clients"),
    ],
)
def test_load_bench_refuses_bad_settings_in_one_line(extra: list[str], message: str) -> None:
    done = subprocess.run(
        [sys.executable, "-m", "coordinator.cli.main", "load-bench", "--robots", "2", *extra],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 2, done.stderr
    assert message in done.stderr and len(done.stderr.strip().splitlines()) == 1, done.stderr


def test_schedule_follows_the_model_and_starts_new_plans() -> None:
    """Beliefs at consecutive steps with the predicted covariance (Σ_0 = 0), centred on
    the plan; after step m the next plan's step 0, announced by its plan message."""
    noise = MotionNoise.path_frame(0.04, 0.01)
    a = Plan.from_waypoints([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]], 0.25)
    b = Plan.from_waypoints([[1.0, 1.0], [0.0, 1.0]], 0.25)
    out = robot_schedule("r7", [a, b], noise, first=6, beliefs=5, rate=2.0)
    docs = [json.loads(belief) for _, belief in out]
    assert [(d["plan_id"], d["step"]) for d in docs] == [
        ("lb-r7-0", 6),
        ("lb-r7-0", 7),
        ("lb-r7-0", 8),
        ("lb-r7-1", 0),
        ("lb-r7-1", 1),
    ]
    assert [d["seq"] for d in docs] == [0, 1, 2, 3, 4] and docs[4]["stamp"] == 2.0
    assert [new is not None for new, _ in out] == [False, False, False, True, False]
    plan = json.loads(out[3][0])  # type: ignore[arg-type]
    assert plan["plan_id"] == "lb-r7-1" and plan["speed"] == 0.5
    assert plan["noise"] == {"frame": "path", "q": [[0.04, 0.0], [0.0, 0.01]]}
    # Σ_k = Σ_{j≤k} Q_j with Q_j turned to each step's heading (x for 4 steps, then y).
    assert docs[1]["cov"] == belief_covariances(a, noise)[7].tolist()
    assert np.allclose(docs[1]["cov"], [[0.04 * 4 + 0.01 * 3, 0], [0, 0.01 * 4 + 0.04 * 3]])
    assert docs[3]["cov"] == [[0.0, 0.0], [0.0, 0.0]]
    assert docs[2]["mean"] == [1.0, 1.0] and docs[4]["mean"] == [0.75, 1.0]


def test_start_steps_spread_plan_ends_and_paths_are_cut_at_their_length() -> None:
    assert start_steps(4, 8) == [0, 2, 4, 6]
    assert max(start_steps(300, 80)) == 79  # never the last step
    assert plans_needed(0, 9, 8) == 1 and plans_needed(6, 5, 8) == 2
    route = np.array([[0.0, 0.0], [3.0, 0.0], [3.0, 3.0]])
    first, second = cut_polyline(route, 2.5, 2)
    assert first.tolist() == [[0.0, 0.0], [2.5, 0.0]]
    assert second.tolist() == [[2.5, 0.0], [3.0, 0.0], [3.0, 2.0]]
    assert parse_kinds("localization, relocation") == ["localization", "relocation"]


def test_targets_are_the_issues_and_a_missed_figure_fails_its_own() -> None:
    base = {
        "lost": 0,
        "rejected": {},
        "untimed": 0,
        "unaccounted": 0,
        "sent": 10,
        "decision_table_p99_ms": 100.0,
        "decision_recompute_p99_ms": 900.0,
        "rest_robots_p99_ms": 5.0,
        "rest_decisions_p99_ms": 5.0,
    }
    assert all(targets(base).values())
    assert not targets(base | {"decision_table_p99_ms": 251.0})["table_p99_le_250ms"]
    assert not targets(base | {"decision_recompute_p99_ms": 1001.0})["recompute_p99_le_1s"]
    assert not targets(base | {"unaccounted": 1})["no_lost_beliefs"]
    assert not targets(base | {"rejected": {"plan_mismatch": 1}})["no_lost_beliefs"]
    # No belief took the recompute path: met only if every belief is accounted for.
    assert targets(base | {"decision_recompute_p99_ms": math.nan})["recompute_p99_le_1s"]
    none_left = base | {"decision_recompute_p99_ms": math.nan, "lost": 3}
    assert not targets(none_left)["recompute_p99_le_1s"]


def test_summary_quantiles_are_nearest_rank() -> None:
    s = LatencyWindow()
    assert all(math.isnan(v) for v in s.quantiles((0.5,)))
    for v in range(1, 101):
        s.observe(v / 1000)
    assert s.quantiles((0.5, 0.99, 1.0)) == [0.05, 0.099, 0.1]
    assert s.total == 100 and abs(s.sum - 5.05) < 1e-9


def test_event_readers_count_whole_chunks_and_see_gaps() -> None:
    def frame(n: int, event: str, data: str, boot: str = "ab") -> bytes:
        return f"id: {boot}-{n}\nevent: {event}\ndata: {data}\n\n".encode()

    def belief(robot: str, seq: int) -> str:
        doc = {"robot_id": robot, "change": "belief", "belief": {"seq": seq}}
        return json.dumps(doc, separators=(",", ":"))  # compact, as the service sends it

    r, lags = Reader(), []
    hello = b'event: hello\ndata: {"boot":"ab"}\n\n'
    sched = [100.0, 20, 0.05]  # t0, robots, interval: r3's seq 2 is sent at 102.15
    count_frames(
        r, hello + frame(1, "robot", belief("r3", 2)) + frame(2, "voa", "{}"), 102.5, sched, lags
    )
    assert r.hello.is_set() and r.gaps == 0 and r.last_id == "ab-2"
    assert lags == [pytest.approx(0.35)]
    # r12 is not sampled; 3 → 5 skips event 4 (one gap), 5 → 6 across chunks follows on.
    count_frames(
        r, frame(3, "robot", belief("r12", 2)) + frame(5, "resync", "{}"), 103.0, sched, lags
    )
    count_frames(r, frame(6, "decision", "{}"), 103.0, sched, lags)
    assert r.gaps == 1 and r.resyncs == 1 and len(lags) == 1
    count_frames(r, frame(9, "voa", "{}"), 103.0, sched, lags)  # a gap between chunks
    assert r.gaps == 2
    count_frames(r, frame(1, "robot", "{}", boot="cd"), 103.0, sched, lags)  # another boot
    assert r.gaps == 2 and r.last_id == "cd-1"
    figures = r.figures()
    assert figures["events"] == 7 and figures["by_event"]["robot"] == 3
