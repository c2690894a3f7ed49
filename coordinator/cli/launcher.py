"""Start, watch and stop the fleet's processes (``voa demo`` and the multi-process tests).

Each child is a ``voa`` sub-command run with this interpreter; its stderr lines are echoed
with the child's name in front, so one terminal shows the whole fleet.  Stopping is SIGTERM,
a bounded wait, then SIGKILL: nothing outlives the launcher.  Nor when the launcher itself is
killed: each child holds a lifeline to it (a pipe, and on Linux a parent-death signal when it
is started from the main thread) and stops itself when the launcher is gone
(:mod:`coordinator.cli.lifeline`).
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from types import TracebackType
from typing import IO

from coordinator.cli import lifeline

VOA = [sys.executable, "-m", "coordinator.cli.main"]


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free a moment ago (the OS picks it)."""
    with socket.socket() as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def wait_for_port(port: int, timeout: float, host: str = "127.0.0.1") -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            with socket.create_connection((host, port), timeout=0.2):
                return True
        except OSError:
            time.sleep(0.05)
    return False


@dataclass
class Child:
    name: str
    args: list[str]
    proc: subprocess.Popen[str]
    echo: threading.Thread
    lines: list[str] = field(default_factory=list)
    #: The write end of the child's lifeline pipe, kept open while the child should live.
    lifeline_fd: int | None = None


class Launcher:
    """A group of ``voa`` child processes; a context manager that always stops them."""

    def __init__(self, echo: IO[str] | None = sys.stderr, env: dict[str, str] | None = None):
        self._echo = echo
        self._env = {**os.environ, **(env or {})}
        self.children: dict[str, Child] = {}

    def start(self, name: str, *args: str) -> Child:
        env, write_fd = self._env, None
        pass_fds: tuple[int, ...] = ()
        if os.name == "posix":
            # Both ends are close-on-exec (PEP 446): only this child gets the read end, and
            # no child ever holds another's write end, which would keep its pipe open.
            read_fd, write_fd = os.pipe()
            pass_fds = (read_fd,)
            # The parent-death signal follows the forking thread: ask for it only from the
            # main thread, whose end is the process's (see coordinator/cli/lifeline.py).
            main = threading.current_thread() is threading.main_thread()
            env = {**env, **lifeline.child_environment(read_fd, os.getpid(), pdeathsig=main)}
        try:
            proc = subprocess.Popen(
                [*VOA, *args],
                stdout=subprocess.DEVNULL,
                stderr=subprocess.PIPE,
                stdin=subprocess.DEVNULL,
                text=True,
                env=env,
                pass_fds=pass_fds,
                # Own process group: a Ctrl-C in the terminal reaches the launcher only, which
                # then stops the children in order.
                start_new_session=True,
            )
        except BaseException:
            if write_fd is not None:
                os.close(write_fd)
            raise
        finally:
            for fd in pass_fds:
                os.close(fd)  # the child has its copy
        child = Child(name, list(args), proc, threading.Thread(daemon=True), lifeline_fd=write_fd)
        child.echo = threading.Thread(target=self._pump, args=(child,), daemon=True)
        child.echo.start()
        self.children[name] = child
        return child

    def _pump(self, child: Child) -> None:
        assert child.proc.stderr is not None
        for line in child.proc.stderr:
            child.lines.append(line.rstrip("\n"))
            if self._echo is not None:
                print(f"[{child.name}] {line.rstrip()}", file=self._echo, flush=True)

    def alive(self, name: str) -> bool:
        return self.children[name].proc.poll() is None

    def stop(self, name: str, timeout: float = 5.0) -> int | None:
        child = self.children[name]
        if child.proc.poll() is None:
            child.proc.send_signal(signal.SIGTERM)
            try:
                child.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                child.proc.kill()
                child.proc.wait(timeout)
        child.echo.join(1.0)
        if child.lifeline_fd is not None:
            os.close(child.lifeline_fd)
            child.lifeline_fd = None
        return child.proc.returncode

    def stop_all(self, timeout: float = 5.0) -> dict[str, int | None]:
        """Stop the children in reverse start order (clients before their router)."""
        return {name: self.stop(name, timeout) for name in reversed(list(self.children))}

    def __enter__(self) -> Launcher:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop_all()


def wait_until(check: Callable[[], bool], timeout: float, interval: float = 0.1) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if check():
            return True
        time.sleep(interval)
    return False
