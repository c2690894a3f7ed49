"""Start, watch and stop the fleet's processes (``voa demo`` and the multi-process tests).

Each child is a ``voa`` sub-command run with this interpreter; its stderr lines are echoed
with the child's name in front, so one terminal shows the whole fleet.  Stopping is SIGTERM,
a bounded wait, then SIGKILL: nothing outlives the launcher.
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


class Launcher:
    """A group of ``voa`` child processes; a context manager that always stops them."""

    def __init__(self, echo: IO[str] | None = sys.stderr, env: dict[str, str] | None = None):
        self._echo = echo
        self._env = {**os.environ, **(env or {})}
        self.children: dict[str, Child] = {}

    def start(self, name: str, *args: str) -> Child:
        proc = subprocess.Popen(
            [*VOA, *args],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            stdin=subprocess.DEVNULL,
            text=True,
            env=self._env,
            # Own process group: a Ctrl-C in the terminal reaches the launcher only, which
            # then stops the children in order.
            start_new_session=True,
        )
        child = Child(name, list(args), proc, threading.Thread(daemon=True))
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
