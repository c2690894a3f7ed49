"""Children never outlive their parent (issue 14): when ``voa demo`` is SIGKILLed — no chance
to stop its fleet in order — every process it started (router, drone, coordinator with its
engine worker, robots) is gone within seconds and their ports are free.  The same when the
launcher started its child from a thread that has ended (the pipe alone ties them: the
parent-death signal would have fired at that thread's end), and a ``voa`` child whose
launcher is already gone when it starts stops at once.  Real processes on 127.0.0.1."""

from __future__ import annotations

import itertools
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from processes import ROOT, clean_env, free_port
from test_demo import alive, children_of

from coordinator.cli import lifeline

VOA = [sys.executable, "-m", "coordinator.cli.main"]
#: How soon after the launcher's death its children must be gone, in seconds: the lifeline's
#: grace for an orderly shutdown plus room for a loaded machine.
GONE_WITHIN_S = lifeline.GRACE_S + 4.0


def _listening(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.5):
            return True
    except OSError:
        return False


def _ports_of(pid: int) -> set[int]:
    """The TCP ports a fleet process was told to serve, from its command line."""
    try:
        words = Path(f"/proc/{pid}/cmdline").read_bytes().decode().split("\0")
    except OSError:
        return set()
    ports = set()
    for option, value in itertools.pairwise(words):
        if option in ("--listen", "--mavlink", "--api-port") and "tcp:" not in value:
            ports.add(int(value.rsplit(":", 1)[-1]))
    return ports


@pytest.mark.process
@pytest.mark.timeout(150)
def test_the_children_of_a_killed_demo_are_gone_within_seconds(tmp_path: Path) -> None:
    api_port = free_port()
    demo = subprocess.Popen(
        [*VOA, "demo", "--api-port", str(api_port), "--robots", "1", "--duration", "300"],
        cwd=ROOT,
        env=clean_env(),
        stdout=subprocess.PIPE,
        stderr=(tmp_path / "demo.log").open("wb"),
        text=True,
    )
    running = threading.Event()

    def read_stdout() -> None:
        assert demo.stdout is not None
        for line in demo.stdout:
            if "VOA demo running" in line:
                running.set()

    threading.Thread(target=read_stdout, daemon=True).start()
    children: set[int] = set()
    try:
        assert running.wait(90), (tmp_path / "demo.log").read_text()[-3000:]
        children = children_of(demo.pid)  # with grandchildren (the engine's worker)
        ports = {p for pid in children for p in _ports_of(pid)} | {api_port}
        # router, two drones, coordinator (+ worker), robots
        assert len(children) >= 6, children
        # Zenoh, a MAVLink port per drone (two by default), API
        assert len(ports) == 4 and all(_listening(p) for p in ports), ports
        demo.send_signal(signal.SIGKILL)
        demo.wait(5)
        killed = time.monotonic()
        while [p for p in children if alive(p)] and time.monotonic() - killed < GONE_WITHIN_S:
            time.sleep(0.05)
        gone_after = time.monotonic() - killed
        left = [p for p in children if alive(p)]
        assert not left, f"still running {gone_after:.1f} s after the demo was killed: {left}"
        assert not [p for p in ports if _listening(p)], "a port is still served"
        print(f"all {len(children)} children gone {gone_after:.2f} s after SIGKILL")
    finally:
        children |= children_of(demo.pid)
        if demo.poll() is None:
            demo.kill()
            demo.wait(10)
        for pid in children:  # whatever failed above, nothing of ours stays behind
            if alive(pid):
                os.kill(pid, signal.SIGKILL)


@pytest.mark.process
@pytest.mark.timeout(30)
def test_a_child_whose_launcher_is_already_gone_stops_at_once(tmp_path: Path) -> None:
    """The lifeline names a launcher that is not this child's parent (it died before the
    child could arm its parent-death signal) and a pipe whose write end is closed."""
    read_fd, write_fd = os.pipe()
    os.close(write_fd)
    env = clean_env(lifeline.child_environment(read_fd, launcher_pid=1, pdeathsig=True))
    port = free_port()
    t = time.monotonic()
    child = subprocess.run(
        [*VOA, "drone-sim", "--mavlink", f"tcpin:127.0.0.1:{port}"],
        cwd=ROOT,
        env=env,
        pass_fds=(read_fd,),
        capture_output=True,
        text=True,
        timeout=20,
    )
    os.close(read_fd)
    assert child.returncode in (0, -signal.SIGTERM), child.stderr
    assert "the launcher (pid 1) is gone: stopping" in child.stderr
    assert time.monotonic() - t < 10


#: A launcher that starts one ``voa drone-sim`` from a worker thread which then ends, prints
#: the child's pid and waits to be killed.
_THREAD_LAUNCHER = """
import sys, threading, time
from coordinator.cli.launcher import Launcher
launcher = Launcher(echo=None)
starter = threading.Thread(
    target=launcher.start, args=("drone", "drone-sim", "--mavlink", sys.argv[1])
)
starter.start()
starter.join()
print(launcher.children["drone"].proc.pid, flush=True)
time.sleep(300)
"""


@pytest.mark.process
@pytest.mark.timeout(60)
def test_a_child_started_from_an_ended_thread_lives_on_and_stops_with_the_launcher() -> None:
    port = free_port()
    parent = subprocess.Popen(
        [sys.executable, "-c", _THREAD_LAUNCHER, f"tcpin:127.0.0.1:{port}"],
        cwd=ROOT,
        env=clean_env(),
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert parent.stdout is not None
        child = int(parent.stdout.readline())
        deadline = time.monotonic() + 20
        while not _listening(port):
            assert alive(child) and time.monotonic() < deadline, "drone-sim did not come up"
            time.sleep(0.05)
        time.sleep(1.0)  # the starting thread ended long ago: no parent-death signal came
        assert alive(child)
        parent.send_signal(signal.SIGKILL)
        parent.wait(5)
        killed = time.monotonic()
        while alive(child) and time.monotonic() - killed < GONE_WITHIN_S:
            time.sleep(0.05)
        assert not alive(child), f"drone-sim still runs {GONE_WITHIN_S} s after its launcher"
        assert not _listening(port)
        print(f"drone-sim gone {time.monotonic() - killed:.2f} s after its launcher's SIGKILL")
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait(10)
