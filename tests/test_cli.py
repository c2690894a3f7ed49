"""The ``voa`` command line: values that start with a minus sign, ``--candidates paper`` on
plans of any length, and one-line refusals with exit status 2."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from coordinator.cli.main import COMMANDS, build_parser
from robots.model.motion import Plan, paper_candidates, resolve_candidates

ROOT = Path(__file__).resolve().parents[1]


def voa(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "coordinator.cli.main", *args],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
    )


MAP = ["--map", "floorplan:1:8x8", "--origin", "-4", "-4"]


@pytest.mark.process  # two real ``voa compute`` runs
def test_compute_takes_a_path_with_a_leading_negative_coordinate() -> None:
    done = voa(
        "compute", *MAP, "--path", "-2.0,0.55;2.0,0.55", "--step-length", "0.25",
        "--delta-sigma", "0.003", "--kind", "relocation", "--json",
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    doc = json.loads(done.stdout)
    assert doc["m"] == 16  # 4 m at 0.25 m per step
    steps = [c["step"] for c in doc["candidates"]]
    assert steps == paper_candidates(16) and all(0 < s < 16 for s in steps)
    # The same path written with "=" gives the same answer (what worked before).
    same = voa(
        "compute", *MAP, "--path=-2.0,0.55;2.0,0.55", "--step-length", "0.25",
        "--delta-sigma", "0.003", "--kind", "relocation", "--json",
    )  # fmt: skip
    assert json.loads(same.stdout) == doc


@pytest.mark.parametrize("command", ["compute", "aecd"])
def test_every_negative_value_parses_in_every_command_that_takes_a_path(command: str) -> None:
    words = [command, *MAP, "--path", "-.5,-1e-1;-3,-2", "--q", "-0.1,0,0.2", "--kind"]
    words += ["relocation", "--outside-cost", "-1.5"]
    if command == "aecd":
        words += ["--runs", "10", "--seed", "-3"]
    args = build_parser(words).parse_args(words)
    assert args.path == "-.5,-1e-1;-3,-2" and args.q == "-0.1,0,0.2"
    assert args.origin == [-4.0, -4.0] and args.outside_cost == -1.5


@pytest.mark.process  # nine real ``voa compute`` runs, about a second each
def test_refusals_stay_one_line_with_exit_2() -> None:
    cases = [
        ["compute", *MAP, "--path", "-2.0,0.55", "--delta-sigma", "0.1", "--kind", "relocation"],
        ["compute", *MAP, "--path", "-2,x;1,1", "--delta-sigma", "0.1", "--kind", "relocation"],
        ["compute", *MAP, "--path", "-2,0;1,1", "--delta-sigma", "0.1", "--kind", "flying"],
        ["compute", *MAP, "--path", "-2,0;1,1", "--kind", "relocation"],
        ["compute", *MAP, "--path", "-2,0;1,1", "--delta-sigma", "0.1", "--kind", "relocation",
         "--candidates", "0,3"],
        ["compute", *MAP, "--path", "-2,0;1,1", "--delta-sigma", "0.1", "--kind", "relocation",
         "--candidates", "-3"],
        ["compute", *MAP, "--path", "-2,0;-2,0", "--delta-sigma", "0.1", "--kind", "relocation"],
        ["compute", "--map", "floorplan:1:2x2", "--path", "-2,0;1,1", "--delta-sigma", "0.1",
         "--kind", "relocation"],
        ["compute", *MAP, "--path", "-2,0;1,1", "--delta-sigma", "-0.1", "--kind", "relocation"],
    ]  # fmt: skip
    for words in cases:
        done = voa(*words)
        assert done.returncode == 2, (words, done.stdout, done.stderr)
        assert done.stderr.startswith("voa: error:") and done.stderr.count("\n") == 1, (
            words,
            done.stderr,
        )


def test_paper_candidates_for_every_plan_length() -> None:
    for m in range(2, 201):
        steps = paper_candidates(m)
        assert steps == sorted(set(steps)), m  # distinct, increasing
        assert all(0 < s < m for s in steps), (m, steps)
        assert 1 <= len(steps) <= 15, m
        if m >= 18:
            assert len(steps) == 15, m
        stride = round(m / 22)
        papers = [(i + 3) * stride for i in range(15)]
        if stride >= 1 and papers[-1] < m:
            assert steps == papers, m  # the paper's own steps wherever they are valid
        else:
            assert m <= 17 or m in (33, 34), m
            # Spread like the paper's: from about 3/22 to about 17/22 of the plan.
            assert abs(steps[0] - 3 * m / 22) <= 1 and abs(steps[-1] - 17 * m / 22) <= 1, m
        plan = Plan.from_waypoints([(0.0, 0.0), (float(m), 0.0)], 1.0)
        assert resolve_candidates(plan, "paper") == steps
    assert paper_candidates(85) == [12, 16, 20, 24, 28, 32, 36, 40, 44, 48, 52, 56, 60, 64, 68]
    assert paper_candidates(2) == [1]
    assert paper_candidates(1) == []


@pytest.mark.parametrize("name", [c.name for c in COMMANDS])
def test_every_registered_command_loads_and_prints_its_help(
    name: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as stop:
        build_parser([name, "--help"]).parse_args([name, "--help"])
    assert stop.value.code == 0
    assert f"usage: voa {name}" in capsys.readouterr().out
