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
from typing import Any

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
    args = ["--robots", "2", "--seed", "1", "--duration", "40", "--compare"]  # two drones
    out, seen, code = run_demo(tmp_path, *args, timeout=80)
    assert code == 0, (tmp_path / "demo.log").read_text()[-3000:]
    assert re.search(r"robots: 2 \(online \d\), decisions: \d+ \(.*completed \d+", out), out
    assert "predicted VOA sum" in out and "realised cost reduction" in out, out
    assert "with 2 drones:" in out, out
    assert len(seen) >= 5, seen  # router, two drones, coordinator, robots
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
    coord = coordinator_args(args, fleet, kinds, endpoint, ["tcp:127.0.0.1:5760"], db)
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
    assert "--landmarks" not in coordinator_args(plain, fleet, kinds, endpoint, ["m"], db)
    assert "--fix-cov" not in coordinator_args(plain, fleet, kinds, endpoint, ["m"], db)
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


def demo_parser() -> Any:
    import argparse

    from coordinator.cli.demo import add_arguments

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    return parser


@pytest.mark.unit
@pytest.mark.usefixtures("no_voa_environment")
@pytest.mark.parametrize("count", [1, 2, 3])
def test_demo_gives_the_coordinator_one_mavlink_per_drone_in_order(
    tmp_path: Path, count: int
) -> None:
    """K drones: K drone-sims on distinct loopback ports with system ids 1..K, and the
    coordinator's command line dials each of them once, in that order (its d1, d2, …); its
    own parser takes that command line.  Two by default."""
    from coordinator.cli.demo import _fleet_map, coordinator_args, demo_drones, demo_kinds
    from coordinator.cli.main import build_parser

    assert demo_parser().parse_args([]).drones == 2
    args = demo_parser().parse_args(["--drones", str(count)])
    fleet = _fleet_map(args, tmp_path)
    drones = demo_drones(fleet.cmap, [5761 + k for k in range(count)])
    names = ["drone"] if count == 1 else [f"drone{k}" for k in range(1, count + 1)]
    assert [d.name for d in drones] == names
    assert [d.sysid for d in drones] == list(range(1, count + 1))
    db = str(tmp_path / "voa.db")
    coord = coordinator_args(
        args, fleet, demo_kinds(args), "tcp/127.0.0.1:7447", [d.link for d in drones], db
    )
    dialled = [coord[i + 1] for i, word in enumerate(coord) if word == "--mavlink"]
    assert dialled == [f"tcp:127.0.0.1:{5761 + k}" for k in range(count)]
    for drone in drones:
        sim = drone.sim_args(10.0)
        assert sim[sim.index("--mavlink") + 1] == f"tcpin:127.0.0.1:{drone.port}"
        assert sim[sim.index("--sysid") + 1] == str(drone.sysid)
    build_parser(["coordinator"]).parse_args(["coordinator", *coord])  # exits on a bad option


@pytest.mark.unit
@pytest.mark.usefixtures("no_voa_environment")
@pytest.mark.parametrize("spec", [None, "floorplan:3:8x8"], ids=["bundled-map", "floor-plan"])
def test_demo_drones_have_distinct_homes_inside_the_map_in_the_coordinators_frame(
    tmp_path: Path, spec: str | None
) -> None:
    """Each drone's ``--home``, as drone-sim parses it: drone 1 at map point (0, 0), the
    coordinator's map origin (drone-sim's own default home), the others elsewhere, all inside
    the map's grid; back through the coordinator's map frame (MapFrame around its
    default origin) each is its map point within 1e-6 m — and within a centimetre from the
    1e-7° of HOME_POSITION, what the coordinator will read."""
    from coordinator.cli.demo import _fleet_map, demo_drones, home_points, map_origin
    from coordinator.cli.main import build_parser
    from coordinator.settings import CoordinatorSettings
    from drone.client.mapframe import MapFrame
    from drone.frames import Geodetic, geodetic_to_ned
    from drone.vehicle.sim import DEFAULT_HOME, Settings
    from robots.wire.config import load

    args = demo_parser().parse_args(["--map", spec] if spec else [])
    cmap = _fleet_map(args, tmp_path).cmap
    count = 9  # the spread points, and four of the Halton points after them
    drones = demo_drones(cmap, list(range(5761, 5761 + count)))
    points = home_points(cmap, count)
    assert len(set(points)) == count and points[0] == (0.0, 0.0)
    assert map_origin() == Geodetic(*CoordinatorSettings.model_fields["map_origin"].default)
    assert map_origin() == Geodetic(*DEFAULT_HOME)
    (x0, x1), (y0, y1) = cmap.x_edges()[[0, -1]], cmap.y_edges()[[0, -1]]
    frame = MapFrame(map_origin())
    for drone, (x, y) in zip(drones, points, strict=True):
        sim = build_parser(["drone-sim"]).parse_args(["drone-sim", *drone.sim_args(10.0)])
        home = Geodetic(*load(Settings, sim).home)
        assert home == drone.home
        assert x0 <= x < x1 and y0 <= y < y1, (x, y)
        back = frame.from_local_ned(*geodetic_to_ned(home, frame.origin))
        assert np.allclose(back, (x, y, 0.0), rtol=0, atol=1e-6), (back, x, y)
        e7 = frame.from_global(round(home.lat_deg * 1e7), round(home.lon_deg * 1e7), home.alt_m)
        assert np.allclose(e7, (x, y, 0.0), rtol=0, atol=0.01), (e7, x, y)
    assert drones[0].home == map_origin()
    # Spread: drone 2 near the corner opposite drone 1, across most of the map.
    assert np.hypot(*np.subtract(points[1], points[0])) > 0.8 * np.hypot(x1 - x0, y1 - y0)


@pytest.mark.unit
@pytest.mark.parametrize("count", ["0", "-1", "255"])
def test_demo_refuses_a_drone_count_out_of_range_before_starting_anything(
    count: str, capsys: pytest.CaptureFixture[str]
) -> None:
    from coordinator.cli.demo import run

    assert run(demo_parser().parse_args(["--drones", count])) == 2
    out, err = capsys.readouterr()
    assert "voa: error: --drones must be between 1 and 254" in err and count in err, err
    assert "VOA demo running" not in out


@pytest.mark.unit
def test_demo_summary_counts_decisions_per_drone_when_they_say_which() -> None:
    """Per drone (d2 before d10), from each summary's ``drone_id``; a summary without the
    field or with null (no drone) is left out, and with none saying, there is no such line."""
    from coordinator.cli.demo import decisions_per_drone

    decisions: list[dict[str, Any]] = [
        {"status": "completed", "drone_id": "d1"},
        {"status": "failed", "drone_id": "d1"},
        {"status": "completed", "drone_id": "d10"},
        {"status": "completed", "drone_id": "d2"},
        {"status": "proposed", "drone_id": None},
        {"status": "proposed"},
    ]
    assert decisions_per_drone(decisions) == (
        "per drone: d1 2 decisions (1 completed), d2 1 decision (1 completed), "
        "d10 1 decision (1 completed)"
    )
    assert decisions_per_drone(decisions[-2:]) == ""
    assert decisions_per_drone([]) == ""


@pytest.mark.unit
@pytest.mark.parametrize("with_list", [False, True], ids=["drone-only", "drones-page"])
def test_demo_waits_for_any_drone_linked_from_the_drones_page_or_the_first_drone(
    with_list: bool,
) -> None:
    """``GET /drones`` where the coordinator has it (any item linked, any job open), else
    ``GET /drone``; an in-process API (httpx's mock transport), no socket."""
    import httpx

    from coordinator.cli.demo import _drone_linked, _drones

    items = [{"id": "d1", "link": False, "job": None}, {"id": "d2", "link": True, "job": "x"}]

    def answer(request: httpx.Request) -> httpx.Response:
        if request.url.path == "/drones" and with_list:
            return httpx.Response(200, json={"items": items, "total": 2})
        if request.url.path == "/drone":
            return httpx.Response(200, json={"link": False, "job": None})
        return httpx.Response(404, json={"detail": "Not Found"})

    with httpx.Client(transport=httpx.MockTransport(answer)) as rest:
        api = "http://coordinator"
        assert _drone_linked(rest, api) is with_list
        assert _drones(rest, api) == (items if with_list else [{"link": False, "job": None}])
