"""``voa compute`` and ``voa aecd`` with ``--landmarks`` (docs/model.md §11) and ``--kind
approx_localization --fix-cov`` (§12): the same JSON as the other kinds, the engine's values;
one-line refusals with exit 2 for a missing or bad fix covariance, a bad landmarks file and
the paper method — and ``voa coordinator`` refusing the same at start-up."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from coordinator.voa.engine import compute_voa
from robots.model.mapfiles import load_map
from robots.model.motion import MotionNoise, Plan
from robots.model.sensing import load_landmarks, plan_fixes

pytestmark = pytest.mark.process  # real ``voa`` processes

ROOT = Path(__file__).resolve().parents[1]
MAP = ["--map", "floorplan:1:8x8", "--origin", "-4", "-4"]
PATH = ["--path", "-2.0,0.55;2.0,0.55", "--step-length", "0.25", "--delta-sigma", "0.003"]
LANDMARKS = """\
landmarks: [{x: 0.0, y: 0.6}, {x: 1.5, y: 0.5}]
sensing: {range: 0.3, cov: [0.0004, 0.0, 0.0004]}
"""
FIX_COV = "0.001,0,0.001"


def voa(*args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "coordinator.cli.main", *args],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=timeout,
        env={k: v for k, v in os.environ.items() if not k.startswith("VOA_")},
    )


@pytest.fixture
def landmarks(tmp_path: Path) -> Path:
    path = tmp_path / "landmarks.yaml"
    path.write_text(LANDMARKS)
    return path


def test_compute_gives_the_engines_approx_localization_with_fixes(landmarks: Path) -> None:
    done = voa(
        "compute", *MAP, *PATH, "--kind", "approx_localization", "--fix-cov", FIX_COV,
        "--landmarks", str(landmarks), "--json",
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    doc = json.loads(done.stdout)
    plain = voa("compute", *MAP, *PATH, "--kind", "relocation", "--json")
    assert plain.returncode == 0, plain.stderr
    # The contract of the other kinds: the same keys, per candidate step, tau and voa.
    reference = json.loads(plain.stdout)
    assert doc.keys() == reference.keys()
    assert doc["candidates"][0].keys() == reference["candidates"][0].keys()
    assert (doc["kind"], doc["method"], doc["m"]) == ("approx_localization", "exact", 16)
    cmap = load_map("floorplan:1:8x8", origin=(-4.0, -4.0))
    plan = Plan.from_waypoints([[-2.0, 0.55], [2.0, 0.55]], 0.25)
    lm = load_landmarks(landmarks, cmap)
    fixes = plan_fixes(plan, lm, lm.sensing)
    # Within 0.3 m of (0, 0.6) and of (1.5, 0.5): the steps by x = 0 and x = 1.5 (0.25 m apart).
    assert fixes is not None and fixes.indices == [7, 8, 9, 13, 14, 15]
    want = compute_voa(
        cmap,
        plan,
        MotionNoise.isotropic(0.003),
        "approx_localization",
        fixes=fixes,
        fix_cov=[[0.001, 0.0], [0.0, 0.001]],
    )
    assert [c["step"] for c in doc["candidates"]] == want.steps
    np.testing.assert_allclose([c["voa"] for c in doc["candidates"]], want.voa, rtol=1e-12)
    assert doc["expected_cost"] == pytest.approx(want.expected_cost, rel=1e-12)
    # The landmarks change the answer of every kind (here: relocation's expected cost).
    fixed = voa("compute", *MAP, *PATH, "--kind", "relocation", "--landmarks", str(landmarks),
                "--json")  # fmt: skip
    assert fixed.returncode == 0, fixed.stderr
    assert json.loads(fixed.stdout)["expected_cost"] < reference["expected_cost"]


def test_aecd_takes_landmarks_and_approx_localization_and_agrees(landmarks: Path) -> None:
    words = [*MAP, *PATH, "--kind", "approx_localization", "--fix-cov", FIX_COV,
             "--landmarks", str(landmarks), "--json"]  # fmt: skip
    done = voa("aecd", *words, "--runs", "2000", "--seed", "3")
    assert done.returncode == 0, done.stderr
    doc = json.loads(done.stdout)
    assert (doc["kind"], doc["runs"], doc["seed"]) == ("approx_localization", 2000, 3)
    assert set(doc["candidates"][0]) == {"step", "tau", "aecd", "stderr", "ci99"}
    exact = json.loads(voa("compute", *words).stdout)
    assert [c["step"] for c in doc["candidates"]] == [c["step"] for c in exact["candidates"]]
    # The engine's VOA within the Monte Carlo's 99 % interval (at most one candidate out),
    # widened by what 2000 runs cannot see: an effect of a rare corrective step (costs of
    # order 1) that no run drew gives an interval of width zero.
    margin = 2.0 / 2000
    outside = [
        (a["step"], e["voa"], a["ci99"])
        for a, e in zip(doc["candidates"], exact["candidates"], strict=True)
        if not a["ci99"][0] - margin <= e["voa"] <= a["ci99"][1] + margin
    ]
    assert len(outside) <= 1, outside


@pytest.mark.parametrize(
    ("words", "says"),
    [
        (["--kind", "approx_localization"], "needs the helper's fix covariance --fix-cov"),
        (["--kind", "approx_localization", "--fix-cov", "0.1,0"], "--fix-cov needs 3 numbers"),
        (["--kind", "approx_localization", "--fix-cov", "-0.1,0,0.1"], "--fix-cov"),
        (["--kind", "approx_localization", "--fix-cov", "0.1,0.4,0.1"], "--fix-cov"),
        (["--kind", "approx_localization", "--fix-cov", "x,0,1"], "comma-separated numbers"),
        (["--kind", "approx_localization", "--fix-cov", FIX_COV, "--method", "paper"],
         "no paper recipe"),
        (["--kind", "relocation", "--fix-cov", FIX_COV], "--fix-cov is for"),
        (["--kind", "relocation", "--landmarks", "/nonexistent/lm.yaml"], "/nonexistent/lm.yaml"),
        (["--kind", "relocation", "--landmarks", "{bad}"], "landmarks"),
        (["--kind", "relocation", "--landmarks", "{nosensing}"], "no sensing model"),
    ],
)  # fmt: skip
def test_refusals_are_one_line_with_exit_2(tmp_path: Path, words: list[str], says: str) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("landmarks: [{x: 1.0}]\n")
    nosensing = tmp_path / "nosensing.yaml"
    nosensing.write_text("landmarks: [{x: 0.0, y: 0.6}]\n")
    words = [w.format(bad=bad, nosensing=nosensing) for w in words]
    for command in ("compute", "aecd"):
        extra = ["--runs", "10"] if command == "aecd" else []
        done = voa(command, *MAP, *PATH, *words, *extra)
        assert done.returncode == 2, (command, words, done.stdout, done.stderr)
        lines = done.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("voa: error: "), done.stderr
        assert says in lines[0], lines[0]


@pytest.mark.parametrize(
    ("words", "says"),
    [
        (["--kinds", "approx_localization", "--localization-method", "paper"], "no paper recipe"),
        (["--landmarks", "{bad}"], "bad.yaml"),
        (["--landmarks", "/nonexistent/lm.yaml"], "/nonexistent/lm.yaml"),
        (["--fix-cov", "0.1,0.5,0.1"], "--fix-cov"),
    ],
)
def test_the_coordinator_refuses_them_at_start_up(
    tmp_path: Path, words: list[str], says: str
) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("landmarks: 3\n")
    words = [w.format(bad=bad) for w in words]
    done = voa("coordinator", "--db", str(tmp_path / "voa.db"), *words, timeout=60)
    assert done.returncode == 2, (words, done.stderr)
    assert says in done.stderr and "voa: error: " in done.stderr, done.stderr
