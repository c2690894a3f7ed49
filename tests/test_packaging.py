"""The project as a user installs it, not as the source tree holds it: a wheel built from the
project's files (offline: no build isolation, no index), installed ``--no-deps`` into a fresh
virtual environment, runs ``voa demo --duration 20`` from a directory outside the repository —
its code and its bundled map (``example:paper_map_seed0``, package data) come from the
installed wheel."""

from __future__ import annotations

import os
import re
import shutil
import signal
import site
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import httpx
import pytest
from processes import ROOT, free_port

pytestmark = pytest.mark.process

#: What the wheel is built from: the files ``pip install .`` reads (as the Dockerfile copies).
SOURCES = ("pyproject.toml", "README.md", "coordinator", "robots", "drone")
PIP = (sys.executable, "-m", "pip")
#: Where the venv's interpreter finds the code, the bundled map and the console's page, and
#: its sys.path.
WHERE = (
    "import coordinator, robots.model.mapfiles as m, sys; print(coordinator.__file__); "
    "print(m.example_path('paper_map_seed0')); "
    "from importlib import resources; "
    "print(resources.files('coordinator.api').joinpath('console', 'index.html')); "
    "print(*sys.path, sep='\\n')"
)
MAPS = sorted(p.name for p in (ROOT / "robots" / "model" / "maps").iterdir())
#: The web console's files (package data, served at / and /console/...).
CONSOLE = ("index.html", "console.js", "console.css")


def build_wheel(tmp: Path) -> Path:
    """The project's wheel, built from a copy of its files: a build in place would write
    build/ and *.egg-info into the shared tree, and a stale build/lib would ship files the
    tree no longer has."""
    src = tmp / "src"
    src.mkdir()
    junk = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info")
    for name in SOURCES:
        if (ROOT / name).is_dir():
            shutil.copytree(ROOT / name, src / name, ignore=junk)
        else:
            shutil.copy2(ROOT / name, src / name)
    out = tmp / "dist"
    done = subprocess.run(
        [*PIP, "wheel", "-q", "--no-deps", "--no-build-isolation", "--no-index", "-w", out, src],
        capture_output=True,
        text=True,
        timeout=180,
    )
    # Offline the build uses this environment's setuptools: the dev extra asks for >= 70.1.
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-3000:]
    (wheel,) = out.glob("voa_fleet-*.whl")
    return wheel


def make_venv(tmp: Path, wheel: Path) -> Path:
    """A fresh venv with ``wheel`` installed ``--no-deps``; it sees this environment's
    packages (numpy, zenoh, …) through a .pth file, so nothing is downloaded.  (A venv made
    ``--system-site-packages`` from a venv's interpreter would see the base interpreter's
    packages, not this venv's.)  A .pth line only adds a folder to ``sys.path``; it does not
    run that folder's own .pth files, so the editable install of the source tree stays out."""
    venv = tmp / "venv"
    subprocess.run(
        [sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120
    )
    python = venv / "bin" / "python"
    done = subprocess.run(
        [*PIP, "--python", str(python), "install", "-q", "--no-deps", "--no-index", str(wheel)],
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-3000:]
    # Written after the install, so pip does not meet the editable voa-fleet of this venv.
    (purelib(python) / "_parent_environment.pth").write_text(
        "".join(f"{p}\n" for p in site.getsitepackages()), encoding="utf-8"
    )
    return venv


def purelib(python: Path) -> Path:
    done = subprocess.run(
        [str(python), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"],
        capture_output=True,
        text=True,
        check=True,
        timeout=60,
    )
    return Path(done.stdout.strip())


def clean_env() -> dict[str, str]:
    """This environment less what would point the new venv elsewhere or configure the
    fleet (VOA_*)."""
    drop = ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")
    return {k: v for k, v in os.environ.items() if k not in drop and not k.startswith("VOA_")}


def processes_under(folder: Path) -> list[int]:
    """Live processes whose command line names ``folder`` (the venv's interpreter)."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes().decode(errors="replace")
            state = (entry / "stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if str(folder) in cmdline and state != "Z":
            found.append(int(entry.name))
    return found


def served_console(api: str, proc: subprocess.Popen[str], timeout: float) -> dict[str, bytes]:
    """The console's files as a running demo serves them (``/`` is the page), once its API
    answers; {} if it never does within ``timeout`` s or the demo ends first."""
    deadline = time.monotonic() + timeout
    while proc.poll() is None and time.monotonic() < deadline:
        try:
            page = httpx.get(f"{api}/", timeout=2)
        except httpx.HTTPError:
            time.sleep(0.2)
            continue
        if page.status_code == 200:
            files = {f: httpx.get(f"{api}/console/{f}", timeout=5).content for f in CONSOLE[1:]}
            return {"index.html": page.content} | files
        time.sleep(0.2)
    return {}


@pytest.mark.timeout(300)
def test_installed_wheel_runs_the_demo_from_any_directory(tmp_path: Path) -> None:
    wheel = build_wheel(tmp_path)
    names = zipfile.ZipFile(wheel).namelist()
    assert {f"robots/model/maps/{m}" for m in MAPS} <= set(names), names
    assert {f"coordinator/api/console/{f}" for f in CONSOLE} <= set(names), names
    tops = {n.split("/", 1)[0] for n in names}
    assert {t for t in tops if not t.endswith(".dist-info")} == {"coordinator", "robots", "drone"}

    venv = make_venv(tmp_path, wheel)
    site_dir = purelib(venv / "bin" / "python")
    run_dir = tmp_path / "elsewhere"
    run_dir.mkdir()
    env = clean_env()
    where = subprocess.run(
        [str(venv / "bin" / "python"), "-c", WHERE],
        cwd=run_dir,
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert where.returncode == 0, where.stderr
    code_file, map_file, page_file, *path = where.stdout.splitlines()
    assert Path(code_file).is_relative_to(site_dir), code_file
    assert Path(map_file).is_relative_to(site_dir), map_file
    assert Path(page_file).is_relative_to(site_dir), page_file
    # Nor could it have come from the source tree: no folder of it is on the path.
    assert not [p for p in path if p and Path(p).resolve() in (ROOT, ROOT / "tests")], path

    port = free_port()
    log = tmp_path / "demo.log"
    with log.open("wb") as err:
        proc = subprocess.Popen(
            [str(venv / "bin" / "voa"), "demo", "--duration", "20", "--api-port", str(port)],
            cwd=run_dir,
            env=env,
            stdout=subprocess.PIPE,
            stderr=err,
            text=True,
        )
        try:
            served = served_console(f"http://127.0.0.1:{port}", proc, timeout=60)
            out, _ = proc.communicate(timeout=120)
        finally:
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)  # the demo stops its children on Ctrl-C
                try:
                    proc.communicate(timeout=20)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait(10)
            deadline = time.monotonic() + 10
            while processes_under(venv) and time.monotonic() < deadline:
                time.sleep(0.2)
            left = processes_under(venv)
            for pid in left:
                os.kill(pid, signal.SIGKILL)
    text = log.read_text(errors="replace")
    assert proc.returncode == 0, text[-3000:]
    # The installed coordinator served the console's files as the wheel holds them.
    with zipfile.ZipFile(wheel) as zf:
        shipped = {f: zf.read(f"coordinator/api/console/{f}") for f in CONSOLE}
    assert served == shipped, text[-3000:]
    running = "VOA demo running on example:paper_map_seed0 (relocation) with 2 drones"
    assert f"{running}: API http://127.0.0.1:{port}" in out, out
    assert re.search(r"robots: 3 \(online \d\), decisions: [1-9]\d* ", out), out + text[-3000:]
    assert "map example:paper_map_seed0" in text  # the coordinator loaded the bundled map
    assert not left, f"processes left behind: {left}"
