"""``voa chaos``: its fault plan, each invariant catching what it is for, and a short real run
of the whole fleet under faults that ends with every invariant held; ``voa soak``'s growth
figure."""

from __future__ import annotations

import argparse
import itertools
import subprocess
import sys
from pathlib import Path

import pytest

from coordinator.chaos.faults import TARGETS, fault_plan
from coordinator.chaos.invariants import (
    BusLog,
    Progress,
    Stale,
    StoredDecision,
    duplicated_decisions,
    lost_decisions,
    plan_events,
    presence_events,
    two_jobs,
)
from coordinator.chaos.soak import growth_per_hour, missions_finished, report

ROOT = Path(__file__).resolve().parents[1]


def decision(did: str, status: str, *history: str, seq: int = 1, step: int = 5) -> StoredDecision:
    return StoredDecision(did, "r1", "p1", "relocation", step, seq, status, history or (status,))


def test_fault_plan_is_seeded_spaced_and_inside_the_run() -> None:
    plan = fault_plan(7, 300, 10, 15)
    assert plan == fault_plan(7, 300, 10, 15) and plan != fault_plan(8, 300, 10, 15)
    assert len(plan) >= 15 and {f.target for f in plan} == set(TARGETS)
    assert {f.action for f in plan} == {"kill", "stop"}
    assert plan[0].at >= 15 + 6
    for a, b in itertools.pairwise(plan):
        assert b.at >= a.at + a.down_s  # one at a time
    assert plan[-1].at + plan[-1].down_s <= 300 - 10  # the last recovery is watched
    with pytest.raises(ValueError):
        fault_plan(0, 100, 0, 0)


def test_lost_decisions_compares_the_bus_with_the_store() -> None:
    bus = BusLog()
    for did, status in [("a", "proposed"), ("a", "dispatched"), ("b", "proposed")]:
        bus.saw(did, status)
    stored = {"a": decision("a", "dispatched", "proposed", "dispatched")}
    assert lost_decisions(bus, stored) == ["decision b was published but is not in the store"]
    stored["b"] = decision("b", "proposed")
    assert lost_decisions(bus, stored) == []
    bus.saw("b", "cancelled")
    assert "['cancelled']" in lost_decisions(bus, stored)[0]


def test_duplicates_two_jobs_and_presence() -> None:
    one, two = decision("a", "completed"), decision("b", "completed")
    assert duplicated_decisions([one, decision("c", "completed", seq=2)]) == []
    assert len(duplicated_decisions([one, two])) == 1
    assert two_jobs([decision("a", "en_route"), decision("b", "proposed")]) == []
    assert len(two_jobs([decision("a", "en_route"), decision("b", "dispatched")])) == 1
    assert presence_events({"r1": ["online", "offline", "online"]}) == []
    assert presence_events({"r1": ["online", "online"]}) == ["robot r1: two online events in a row"]


def test_plan_events_missing_and_repeated() -> None:
    assert plan_events({"r1": {"p1"}}, {"r1": ["p1", "p0"]}) == []
    assert plan_events({"r1": {"p2"}}, {"r1": ["p1"]}) == ["robot r1: plan p2 not recorded"]
    assert plan_events({}, {"r1": ["p1", "p1"]}) == ["robot r1: plan p1 recorded 2 times"]


def test_stale_flight_counts_only_while_watched() -> None:
    stale, flying = Stale(limit_s=5.0), [decision("a", "en_route")]
    assert stale.check(0.0, flying, None, watched=True) == []
    assert stale.check(4.0, flying, None, watched=True) == []
    assert stale.check(6.0, flying, None, watched=False) == []  # the clock starts again
    assert stale.check(10.0, flying, None, watched=True) == []
    assert stale.check(16.0, flying, None, watched=True) != []
    assert stale.check(17.0, flying, "a", watched=True) == []


def test_progress_wants_a_new_decision_while_help_is_possible() -> None:
    p = Progress(limit_s=30.0)
    assert p.check(0.0, True, 3, True) == []
    assert p.check(20.0, True, 3, True) == []
    assert p.check(25.0, True, 4, True) == []  # a new decision: the wait starts again
    assert p.check(50.0, True, 4, True) == []
    assert p.check(56.0, True, 4, True) != []
    q = Progress(limit_s=30.0)
    assert q.check(0.0, False, 0, True) == [] and q.check(100.0, False, 0, True) == []


def test_soak_growth_and_missions() -> None:
    assert growth_per_hour([0, 1800, 3600], [100.0, 100.0, 100.0]) == 0.0
    assert growth_per_hour([0, 3600], [100.0, 110.0]) == pytest.approx(100 * 10 / 105)
    done = {"online": True, "progress": 1.0}
    assert missions_finished([done, done], 2)
    assert not missions_finished([done], 2)
    assert not missions_finished([done, {"online": True, "progress": 0.5}], 2)


def test_soak_report_bounds_each_process_and_not_the_robots_restarts(
    capsys: pytest.CaptureFixture[str],
) -> None:
    def samples(coordinator_per_h: float) -> list[tuple[float, dict[str, float]]]:
        out = []
        for i in range(60):
            t = 60.0 * i
            robots = 2000.0 if i % 10 == 5 else 70000.0 + t / 36  # a restart every 10 min
            row = {
                "router": 60000.0,
                "drone": 60000.0,
                "coordinator": 180000.0 * (1 + coordinator_per_h * t / 3600),
                "robots": robots,
                "store": 1e6 + 100 * i,
                "decisions": float(i),
            }
            out.append((t, row))
        return out

    args = argparse.Namespace(warmup=600.0, max_growth=5.0)
    assert report(samples(0.02), args, died=False) == 0
    out = capsys.readouterr().out
    robots = next(line for line in out.splitlines() if line.strip().startswith("robots"))
    assert "+0.14 %/h" in robots  # 100 KiB an hour on ~70 MiB, the restart dips left out
    assert "100 bytes per decision" in out and "within bounds" in out
    assert report(samples(0.08), args, died=False) == 1  # the coordinator grows 8 %/h
    assert "FAILED" in capsys.readouterr().out
    assert report(samples(0.0), args, died=True) == 1


@pytest.mark.process
@pytest.mark.slow
def test_short_chaos_run_keeps_every_invariant(tmp_path: Path) -> None:
    """The whole fleet for 100 s under a fault about every 12 s (every kind of process,
    SIGKILL and SIGSTOP): every invariant holds and every fault is reported."""
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "coordinator.cli.main",
            "chaos",
            "--duration",
            "100",
            "--seed",
            "3",
            "--fault-every",
            "12",
            "--out",
            str(tmp_path),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=240,
    )
    text = out.stdout
    assert out.returncode == 0, text + out.stderr
    faults = [line for line in text.splitlines() if "] fault: " in line]
    assert len(faults) == len(fault_plan(3, 100, 12, 15)) >= 4
    assert "every invariant held" in text and "VIOLATION" not in text
    assert "coordinator healthy" in text
    assert (tmp_path / "coordinator.log").exists() and (tmp_path / "voa.db").exists()


def test_chaos_refuses_bad_options() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "coordinator.cli.main", "chaos", "--duration", "0"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2 and "voa: error" in out.stderr
