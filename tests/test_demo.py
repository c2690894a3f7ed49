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


@pytest.mark.usefixtures("no_voa_environment")
@pytest.mark.parametrize("with_map", [False, True], ids=["bundled-map", "floor-plan"])
def test_demo_gives_landmarks_and_fix_cov_to_its_children(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, with_map: bool
) -> None:
    """``--landmarks`` reaches the robots' and the coordinator's command lines (as an absolute
    path), ``--fix-cov`` the coordinator's, and each child's own parser takes them: checked
    on the argument lists the demo starts its children with, no process started."""
    import argparse

    from coordinator.cli.demo import (
        _fleet_map,
        add_arguments,
        check_landmark_options,
        coordinator_args,
        demo_kinds,
        robot_args,
    )
    from coordinator.cli.main import build_parser
    from coordinator.settings import CoordinatorSettings
    from robots.sim.process import settings_from
    from robots.wire.config import load

    (tmp_path / "lm.yaml").write_text(
        "landmarks: [{x: 12.0, y: 30.5}, {x: 40.0, y: 41.0}]\n"
        "sensing: {range: 2.0, cov: [0.01, 0.0, 0.01]}\n",
        encoding="utf-8",
    )
    monkeypatch.chdir(tmp_path)  # a path relative to where the demo was started
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    words = ["--landmarks", "lm.yaml", "--fix-cov", "0.02,-0.005,0.03"]
    words += ["--kinds", "relocation,approx_localization", "--robots", "2"]
    if with_map:
        words += ["--map", "floorplan:3:8x8"]
    args = parser.parse_args(words)
    kinds = demo_kinds(args)
    check_landmark_options(args, kinds)
    fleet = _fleet_map(args, tmp_path)
    endpoint, db = "tcp/127.0.0.1:7447", str(tmp_path / "voa.db")
    coord = coordinator_args(args, fleet, kinds, endpoint, "tcp:127.0.0.1:5760", db)
    robots = robot_args(args, fleet, endpoint)
    absolute = str(tmp_path / "lm.yaml")
    assert coord[coord.index("--landmarks") + 1] == absolute
    assert coord[coord.index("--fix-cov") + 1] == "0.02,-0.005,0.03"
    assert robots[robots.index("--landmarks") + 1] == absolute and "--fix-cov" not in robots
    settings = load(
        CoordinatorSettings, build_parser(["coordinator"]).parse_args(["coordinator", *coord])
    )
    assert settings.landmarks == absolute and settings.fix_cov == (0.02, -0.005, 0.03)
    assert settings.kinds == ["relocation", "approx_localization"] and settings.map == fleet.spec
    robot = settings_from(build_parser(["robot"]).parse_args(["robot", *robots]))
    assert robot.landmarks == absolute
    # Without them, the children's command lines are as they were.
    plain = parser.parse_args(words[words.index("--kinds") :])
    check_landmark_options(plain, demo_kinds(plain))
    assert "--landmarks" not in coordinator_args(plain, fleet, kinds, endpoint, "m", db)
    assert "--fix-cov" not in coordinator_args(plain, fleet, kinds, endpoint, "m", db)
    assert "--landmarks" not in robot_args(plain, fleet, endpoint)


@pytest.mark.parametrize(
    ("words", "message"),
    [
        (["--landmarks", "missing.yaml"], "missing.yaml"),
        (["--landmarks", "bad.yaml"], "landmarks.0.y"),
        (["--fix-cov", "0.1,0.2"], "three numbers"),
        (["--fix-cov", "0.01,0.5,0.01"], "positive semi-definite"),
    ],
)
def test_demo_refuses_a_bad_landmarks_file_or_fix_cov_before_starting_anything(
    tmp_path: Path, words: list[str], message: str
) -> None:
    (tmp_path / "bad.yaml").write_text("landmarks: [{x: 1.0}]\n", encoding="utf-8")
    done = subprocess.run(
        [sys.executable, "-m", "coordinator.cli.main", "demo", *words],
        cwd=tmp_path,
        env=clean_env(),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 2, done.stderr
    assert message in done.stderr and "voa: error:" in done.stderr, done.stderr
    assert "VOA demo running" not in done.stdout
