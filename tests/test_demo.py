"""``voa demo`` end to end: it prints the API URL, the coordinator flies decisions to
``completed``, ``--compare`` prints the realised cost reduction beside the predicted VOA sum,
it exits 0 — and none of the processes it started is left afterwards."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest
from test_coordinator_process import ROOT, free_port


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
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("VOA_")}
    args = ["--api-port", str(port), "--robots", "2", "--seed", "1", "--duration", "40"]
    proc = subprocess.Popen(
        [sys.executable, "-m", "coordinator.cli", "demo", *args, "--compare"],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=(tmp_path / "demo.log").open("wb"),
        text=True,
    )
    seen: set[int] = set()
    try:
        deadline = time.monotonic() + 80
        while proc.poll() is None and time.monotonic() < deadline:
            seen |= children_of(proc.pid)
            time.sleep(0.2)
        out, _ = proc.communicate(timeout=max(1.0, deadline - time.monotonic()))
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert proc.returncode == 0, (tmp_path / "demo.log").read_text()[-3000:]
    assert f"API http://127.0.0.1:{port}" in out
    assert re.search(r"robots: 2, decisions: \d+ \(.*completed \d+", out), out
    assert "predicted VOA sum" in out and "realised cost reduction" in out, out
    assert len(seen) >= 4, seen  # router, drone, coordinator, robots
    left = [p for p in seen if alive(p)]
    assert not left, f"processes left behind: {left}"
