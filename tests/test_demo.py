"""``voa demo`` end to end: it prints the API URL, the coordinator flies decisions to
``completed``, ``--compare`` prints the realised cost reduction beside the predicted VOA sum,
it exits 0 — and none of the processes it started is left afterwards.  ``--map`` runs the
fleet on a floor plan, robots on paths inside its free space."""

from __future__ import annotations

import itertools
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from processes import ROOT, clean_env, free_port


def children_of(pid: int) -> set[int]:
    """Every live descendant of ``pid`` (from /proc; the launcher's children are sessions of
    their own, but stay its children)."""
    parents: dict[int, int] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        parents[int(entry.name)] = int(fields[1])
    found: set[int] = set()
    frontier = {pid}
    while frontier:
        frontier = {p for p, parent in parents.items() if parent in frontier} - found
        found |= frontier
    return found


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.timeout(90)
def test_demo_runs_compares_and_leaves_no_process(tmp_path: Path) -> None:
    args = ["--robots", "2", "--seed", "1", "--duration", "40", "--compare"]
    out, seen, code = run_demo(tmp_path, *args, timeout=80)
    assert code == 0, (tmp_path / "demo.log").read_text()[-3000:]
    assert re.search(r"robots: 2 \(online \d\), decisions: \d+ \(.*completed \d+", out), out
    assert "predicted VOA sum" in out and "realised cost reduction" in out, out
    assert len(seen) >= 4, seen  # router, drone, coordinator, robots
    left = [p for p in seen if alive(p)]
    assert not left, f"processes left behind: {left}"


def run_demo(tmp_path: Path, *args: str, timeout: float) -> tuple[str, set[int], int]:
    """Run ``voa demo`` with ``args`` on a free port; its stdout, every process it started
    and its exit status."""
    port = free_port()
    env = clean_env()
    proc = subprocess.Popen(
        [sys.executable, "-m", "coordinator.cli.main", "demo", "--api-port", str(port), *args],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=(tmp_path / "demo.log").open("wb"),
        text=True,
    )
    seen: set[int] = set()
    try:
        deadline = time.monotonic() + timeout
        while proc.poll() is None and time.monotonic() < deadline:
            seen |= children_of(proc.pid)
            time.sleep(0.2)
        out, _ = proc.communicate(timeout=max(1.0, deadline - time.monotonic()))
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert f"API http://127.0.0.1:{port}" in out, (tmp_path / "demo.log").read_text()[-3000:]
    # What a user needs for the console and for curl: its URL and the operator token.
    assert f"\nconsole: http://127.0.0.1:{port}/\n" in out, out
    assert re.search(r"^operator token: [A-Za-z0-9_-]{43}$", out, re.MULTILINE), out
    return out, seen, proc.returncode


@pytest.mark.timeout(120)
def test_demo_on_a_floor_plan_brings_robots_online_and_decides(tmp_path: Path) -> None:
    """A small floor plan (8 m x 8 m at 0.05 m), 0.5 m steps. The paths are 30 m (through
    the doorways and back) because the helper needs ~12 m of lead (10 s of take-off overhead
    at 1 m/s of robot speed) before a step is feasible.  Both kinds, the default with --map."""
    out, seen, code = run_demo(
        tmp_path,
        *("--map", "floorplan:3:8x8", "--robots", "2", "--seed", "2", "--duration", "30"),
        *("--path-length", "30", "--step-length", "0.5", "--time-scale", "0.5"),
        timeout=100,
    )
    assert code == 0, (tmp_path / "demo.log").read_text()[-3000:]
    assert "running on floorplan:3:8x8 (relocation,localization)" in out, out
    assert re.search(r"robots: 2 \(online 2\), decisions: [1-9]\d* ", out), out
    log = (tmp_path / "demo.log").read_text()
    assert "map floorplan:3:8x8" in log  # the coordinator loaded the same map
    assert len(seen) >= 4, seen
    assert not [p for p in seen if alive(p)], "processes left behind"


def test_demo_map_scenario_paths_in_free_space_and_both_kinds_by_default(tmp_path: Path) -> None:
    """What ``voa demo --map`` gives the robots: the scenario file the robot process reads,
    on the coordinator's map spec, every path inside free space; both kinds by default."""
    import argparse

    from coordinator.cli.demo import _fleet_map, add_arguments, demo_kinds
    from robots.model.mapfiles import load_map
    from robots.sim.scenario import build_robots, load_cost_map, load_scenario

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(["--map", "floorplan:3:8x8", "--robots", "3", "--seed", "5"])
    assert demo_kinds(args) == "relocation,localization"
    assert demo_kinds(parser.parse_args([])) == "relocation"
    fleet = _fleet_map(args, tmp_path)
    assert fleet.spec == "floorplan:3:8x8" and fleet.robot_args[0] == "--scenario"
    scenario, base = load_scenario(fleet.robot_args[1])
    assert scenario == fleet.scenario and scenario.map == fleet.spec
    cmap = load_map(fleet.spec)
    assert load_cost_map(scenario.map, base).version == cmap.version
    assert len(scenario.robots) == 3
    for spec in scenario.robots:
        assert spec.step_length == 0.25 and spec.noise.delta_sigma == pytest.approx(0.05)
        w = np.array(spec.waypoints)
        assert np.hypot(*np.diff(w, axis=0).T).sum() == pytest.approx(20.0)
        dense = np.concatenate(
            [a + np.linspace(0, 1, 400)[:, None] * (b - a) for a, b in itertools.pairwise(w)]
        )
        assert (cmap.lookup(dense) == 0.0).all()
    robots = build_robots(scenario, cmap, 5)
    assert [r.plan.m for r in robots] == [80, 80, 80]
    # Deterministic per seed, and the robots' paths differ from one another.
    (tmp_path / "again").mkdir()
    again = _fleet_map(args, tmp_path / "again")
    assert again.scenario == fleet.scenario
    assert len({tuple(map(tuple, r.waypoints)) for r in scenario.robots}) == 3
