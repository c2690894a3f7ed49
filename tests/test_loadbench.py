"""``voa load-bench`` at tiny scale (real router and coordinator processes, loopback), and the
coordinator's belief → VOA bookkeeping it reads."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from pathlib import Path

from coordinator.service import Summary

ROOT = Path(__file__).resolve().parents[1]


def test_load_bench_small_scale_loses_nothing_and_reports_every_field() -> None:
    t0 = time.monotonic()
    argv = ["load-bench", "--robots", "20", "--duration", "3", "--rest-rps", "50"]
    done = subprocess.run(
        [sys.executable, "-m", "coordinator.cli", *argv, "--probes", "2", "--json"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert time.monotonic() - t0 < 40
    doc = json.loads(done.stdout)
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


def test_summary_quantiles_are_nearest_rank() -> None:
    s = Summary()
    assert all(math.isnan(v) for v in s.quantiles((0.5,)))
    for v in range(1, 101):
        s.observe(v / 1000)
    assert s.quantiles((0.5, 0.99, 1.0)) == [0.05, 0.099, 0.1]
    assert s.total == 100 and abs(s.sum - 5.05) < 1e-9
