"""``voa reproduce --quick`` end to end: report structure, numbers that an independent
recomputation confirms, resume after interruption, and bad arguments."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from coordinator.evaluation.reproduce import KINDS, QUICK, _seed, map_case
from coordinator.evaluation.statistics import cordiality
from coordinator.voa.aecd import run_aecd
from coordinator.voa.engine import compute_voa
from robots.model.motion import MotionNoise, paper_candidates

VOA = [str(Path(sys.executable).parent / "voa")]


def reproduce(out: Path, *extra: str, timeout: float = 240) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*VOA, "reproduce", "--quick", "--out", str(out), *extra],
        capture_output=True,
        text=True,
        timeout=timeout,
    )


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("quick")
    done = reproduce(out, "--workers", "2")
    assert done.returncode == 0, done.stderr[-2000:]
    return out


def test_report_structure(quick_run: Path) -> None:
    report = json.loads((quick_run / "report.json").read_text())
    assert report["maps"] == QUICK.maps
    for key in ("runs", "wall_seconds", "paper", "agreement", "gap_tables", "mismatch"):
        assert key in report
    for kind in KINDS:
        assert set(report["cordiality"][kind]) == {str(d) for d in QUICK.delta_sigmas}
        for row in report["cordiality"][kind].values():
            assert set(row) == {"top1", "top2", "top3", "top1_within_20pct"}
            assert all(0.0 <= v <= 1.0 for v in row.values())
            assert row["top1"] <= row["top2"] <= row["top3"]
        for row in report["gap_tables"][kind].values():
            assert 0 <= row["voa1_voa2_pct"] <= row["voa1_voa3_pct"] <= 100
        assert 0.0 <= report["agreement"][kind] <= 1.0
    assert report["paper"]["cordiality"]["relocation"]["top1"] == 0.60
    for name in ("voa_aecd_relocation", "voa_aecd_localization", "cordiality", "example1"):
        assert (quick_run / f"{name}.png").stat().st_size > 10_000
    assert "Cordiality" in (quick_run / "report.md").read_text()


def test_report_has_the_studies_beyond_the_paper(quick_run: Path) -> None:
    beyond = json.loads((quick_run / "report.json").read_text())["beyond"]
    fig1 = beyond["figure1"]
    for row in fig1["settings"].values():
        scores = {rid: r["score"] for rid, r in row["robots"].items()}
        assert row["decision"] == max(sorted(scores), key=lambda rid: scores[rid])
    assert fig1["settings"]["without_sensing"]["decision"] == "r1"
    assert fig1["settings"]["with_sensing"]["decision"] == "r2"
    gap = beyond["sensing_gap"]
    assert 0.0 <= gap["inside_truth"] <= gap["inside_plan"] <= 1.0
    kinds = beyond["three_kinds"]
    assert {"relocation", "localization"} <= set(kinds["mean_voa"])
    assert sum(kinds["best_kind_share"].values()) == pytest.approx(1.0)
    text = (quick_run / "report.md").read_text()
    assert "Figure 1" in text and "three kinds" in text.lower()
    for name in ("figure1", "three_kinds"):
        assert (quick_run / f"{name}.png").stat().st_size > 10_000


def test_numbers_match_an_independent_recomputation(quick_run: Path) -> None:
    saved = json.loads((quick_run / "maps" / "map_001.json").read_text())
    cmap, plan = map_case(QUICK, 1)
    steps = paper_candidates(plan.m)
    assert saved["steps"] == steps
    noise = MotionNoise.isotropic(0.2)
    for kind in KINDS:
        voa = compute_voa(cmap, plan, noise, kind, steps).voa
        np.testing.assert_allclose(saved["voa"][kind]["0.2"], voa, rtol=1e-9, atol=1e-12)
    runs = QUICK.runs_relocation
    aecd = run_aecd(cmap, plan, noise, "relocation", steps, runs=runs, seed=_seed([0, 1, 0]))
    np.testing.assert_allclose(saved["aecd"]["relocation"]["mean"], aecd.aecd, rtol=1e-12)
    # The report's cordiality is the statistic of the saved per-map numbers.
    maps = [json.loads(p.read_text()) for p in sorted((quick_run / "maps").glob("map_*.json"))]
    report = json.loads((quick_run / "report.json").read_text())
    v = np.array([m["voa"]["relocation"]["0.2"] for m in maps])
    a = np.array([m["aecd"]["relocation"]["mean"] for m in maps])
    assert report["cordiality"]["relocation"]["0.2"]["top1"] == cordiality(v, a)["top1"].value


def test_interrupted_run_resumes_without_redoing_maps(tmp_path: Path) -> None:
    proc = subprocess.Popen(
        [*VOA, "reproduce", "--quick", "--out", str(tmp_path), "--workers", "1"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    maps = tmp_path / "maps"
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline and len(list(maps.glob("map_*.json"))) < 2:
        time.sleep(0.2)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err[-1000:]
    assert "rerun the same command to resume" in err
    finished = {p.name: p.stat().st_mtime_ns for p in maps.glob("map_*.json")}
    assert 2 <= len(finished) < QUICK.maps
    done = reproduce(tmp_path, "--workers", "2", "--no-figures")
    assert done.returncode == 0, done.stderr[-2000:]
    assert f"resuming: {len(finished)} of {QUICK.maps} maps already done" in done.stderr
    for name, mtime in finished.items():
        assert (maps / name).stat().st_mtime_ns == mtime
    assert len(list(maps.glob("map_*.json"))) == QUICK.maps


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--maps", "0"], "--maps must be at least 1"),
        (["--runs", "1"], "--runs must be at least 2"),
        (["--workers", "0"], "--workers must be at least 1"),
        (["--maps", "x"], "invalid int value"),
        (["--landmarks", "/nonexistent/lm.yaml"], "/nonexistent/lm.yaml"),
    ],
)
def test_bad_arguments(tmp_path: Path, args: list[str], message: str) -> None:
    done = reproduce(tmp_path / "out", *args, timeout=60)
    assert done.returncode == 2
    assert message in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1


def test_other_settings_in_the_same_directory_are_refused(tmp_path: Path) -> None:
    (tmp_path / "config.json").write_text(json.dumps({"digest": "other", "settings": {}}))
    done = reproduce(tmp_path, "--maps", "2", timeout=60)
    assert done.returncode == 2
    assert "use another --out" in done.stderr
