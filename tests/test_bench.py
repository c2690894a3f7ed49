"""``voa bench``: the JSON contract other tools read (the figures themselves are not tested:
numbers come from running the benchmark, not from timed tests)."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

REQUIRED = [
    "relocation",
    "localization_exact",
    "localization_paper",
    "aecd_1000_runs",
    "relocation_small",
    "localization_small_paper",
    "localization_small_exact",
]

LANDMARK_FIGURES = [
    "relocation_fixes",
    "localization_exact_fixes",
    "approx_localization_iso",
    "approx_localization_corr",
    "approx_localization_iso_fixes",
    "aecd_1000_runs_fixes",
    "aecd_localization_1000_runs_fixes",
]


def run_bench(*args: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run(
        [sys.executable, "-m", "coordinator.cli.main", "bench", *args],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
        check=False,
    )


def test_bench_json_has_every_figure_beside_its_oracle() -> None:
    done = run_bench("--repeats", "1", "--json")
    assert done.returncode == 0, done.stderr
    doc = json.loads(done.stdout)
    for name in REQUIRED:
        fast, oracle, ratio = (doc[f"{name}{s}"] for s in ("_ms", "_oracle_ms", "_speedup"))
        assert all(math.isfinite(v) and v > 0 for v in (fast, oracle, ratio)), name
        assert ratio == oracle / fast
    assert "cores" in doc["machine"]
    # The fine-map figures beside their baselines from the same run.
    fine = doc["fine"]
    for name in (
        "fine_relocation",
        "fine_relocation_separable",
        "fine_relocation_oracle",
        "fine_localization_exact_cold",
        "fine_localization_exact_warm",
        "fine_localization_polar_cold",
        "fine_localization_polar_warm",
        "fine_localization_exact_dense",
    ):
        assert math.isfinite(fine[f"{name}_ms"]) and fine[f"{name}_ms"] > 0, name
    for name in ("relocation", "relocation_separable", "localization_polar_warm"):
        assert math.isfinite(fine[f"fine_{name}_cpu_ms"]) and fine[f"fine_{name}_cpu_ms"] > 0
    assert "400x400" in fine["setting"]
    # Landmark fixes and approx_localization beside the same calls without them.
    marks = doc["landmarks"]
    assert set(marks["baselines"]) == set(LANDMARK_FIGURES)
    assert 10 <= len(marks["fixed_steps"]) <= 20
    for name in LANDMARK_FIGURES:
        base = marks["baselines"][name]
        for key in (name, base):
            for s in ("_ms", "_cpu_ms"):
                assert math.isfinite(marks[key + s]) and marks[key + s] > 0, key + s
            assert marks["candidates"][key], key
        assert marks["candidates"][name] == marks["candidates"][base], name
        ratio = marks[f"{name}_ratio"]
        assert math.isfinite(ratio) and ratio > 0, name
        assert ratio == marks[f"{name}_ms"] / marks[f"{base}_ms"]
        assert math.isfinite(marks[f"{name}_cpu_ratio"]) and marks[f"{name}_cpu_ratio"] > 0
    # Progress goes to stderr, so stdout stays one JSON object.
    assert "timing relocation" in done.stderr
    assert "timing approx_localization_corr (1 candidate)" in done.stderr


def test_bench_table_prints_the_landmark_figures() -> None:
    done = run_bench("--repeats", "1")
    assert done.returncode == 0, done.stderr
    table = done.stdout.split("landmark setting:")[1]
    assert "14 fixed steps" in table
    for name in LANDMARK_FIGURES:
        row = next(line for line in table.splitlines() if line.startswith(name + " "))
        ratios = [float(v.rstrip("×")) for v in row.split()[-2:]]
        assert all(math.isfinite(v) and v > 0 for v in ratios), row


def test_bench_refuses_zero_repeats() -> None:
    done = run_bench("--repeats", "0")
    assert done.returncode == 2
    assert "--repeats must be at least 1" in done.stderr
