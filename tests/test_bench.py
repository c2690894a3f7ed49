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
    # Progress goes to stderr, so stdout stays one JSON object.
    assert "timing relocation" in done.stderr


def test_bench_refuses_zero_repeats() -> None:
    done = run_bench("--repeats", "0")
    assert done.returncode == 2
    assert "--repeats must be at least 1" in done.stderr
