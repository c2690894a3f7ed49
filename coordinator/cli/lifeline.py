"""A process started by the launcher ends when the launcher does, however the launcher ends.

``voa demo`` and the tests start the fleet through :class:`~coordinator.cli.launcher.Launcher`,
which stops its children in order when it exits normally.  When the launcher is SIGKILLed (or
crashes) it cannot, and without more the children would run on, holding their ports.  So every
child is tied to it twice, and both ways end in a SIGTERM to the child itself, which runs the
child's own orderly shutdown:

- **The lifeline pipe** (any POSIX system).  The launcher makes a pipe per child and keeps its
  write end (close-on-exec, so no other child inherits it); the child gets the read end and
  reads it on a daemon thread.  Nothing is ever written: the read returns end-of-file only
  when the last write end closes, which the kernel does when the launcher's process exits
  for whatever reason, SIGKILL included.  The pipe belongs to the launcher's *process*, so it
  works whichever thread started the child.
- **PR_SET_PDEATHSIG** (Linux), set by the child at start-up with ``prctl``: the kernel sends
  SIGTERM the moment the parent dies, with no thread of the child involved (a child busy in
  a long C call still hears it).  It fires when the *thread* that forked the child exits, not
  the process: a child started from a worker thread would be stopped when that thread ends.
  The launcher therefore asks for it only when it starts the child from the main thread,
  whose exit is the process's; a child started elsewhere relies on the pipe alone.  Set in
  the child (not in a ``preexec_fn``, which is unsafe with threads and disables vfork), it
  could come too late for a parent that died meanwhile: the child then compares its parent
  pid with the launcher's and stops at once if they differ.

A child whose orderly shutdown does not end within :data:`GRACE_S` seconds of its parent's
death exits hard, after terminating the worker processes it started itself, so no port stays
held for long.

The launcher passes ``VOA_LIFELINE=<read fd> <launcher pid> [pdeathsig]`` in the child's
environment; :func:`watch_parent` (called first thing by ``voa``'s ``main``) reads it and
removes it, so the child's own children do not mistake a descriptor they never got for one.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
import time

#: The environment variable that carries the lifeline to the child.
ENV = "VOA_LIFELINE"
#: Seconds a child whose parent died is given for its orderly shutdown before it exits hard.
GRACE_S = 4.0
_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


def child_environment(read_fd: int, launcher_pid: int, pdeathsig: bool) -> dict[str, str]:
    """What the launcher adds to a child's environment (see the module's text)."""
    return {ENV: f"{read_fd} {launcher_pid}" + (" pdeathsig" if pdeathsig else "")}


def watch_parent(environ: dict[str, str] | os._Environ[str] = os.environ) -> bool:
    """Tie this process to the launcher named in ``VOA_LIFELINE``, if any; whether it did."""
    spec = environ.pop(ENV, None)
    if not spec:
        return False
    try:
        fd_text, pid_text, *flags = spec.split()
        read_fd, launcher_pid = int(fd_text), int(pid_text)
        os.fstat(read_fd)
    except (ValueError, OSError) as exc:
        _say(f"voa: warning: ignoring {ENV}={spec!r}: {exc}")
        return False
    if "pdeathsig" in flags and sys.platform.startswith("linux"):
        _set_pdeathsig(signal.SIGTERM)
    if os.getppid() != launcher_pid:  # it died before we could ask to be told
        _parent_gone(launcher_pid)
    threading.Thread(
        target=_watch, args=(read_fd, launcher_pid), name="lifeline", daemon=True
    ).start()
    return True


def _set_pdeathsig(signum: int) -> None:
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(_PR_SET_PDEATHSIG, int(signum), 0, 0, 0) != 0:
            raise OSError(ctypes.get_errno(), "prctl(PR_SET_PDEATHSIG) failed")
    except (OSError, AttributeError) as exc:  # the pipe still ties us to the launcher
        _say(f"voa: warning: no parent-death signal ({exc}); the pipe alone")


def _watch(read_fd: int, launcher_pid: int) -> None:
    """Block on the pipe until every write end is closed (the launcher exited)."""
    while True:
        try:
            if not os.read(read_fd, 1):
                break
        except OSError:
            break
    os.close(read_fd)
    _parent_gone(launcher_pid)


_stopping = threading.Event()


def _parent_gone(launcher_pid: int) -> None:
    """SIGTERM to ourselves (the orderly shutdown), then a hard exit after GRACE_S."""
    if _stopping.is_set():
        return
    _stopping.set()
    _say(f"voa: the launcher (pid {launcher_pid}) is gone: stopping")
    threading.Thread(target=_exit_after_grace, name="lifeline-grace", daemon=True).start()
    os.kill(os.getpid(), signal.SIGTERM)


def _say(line: str) -> None:
    """One line to stderr, if anyone still reads it: the launcher usually read our stderr
    through a pipe, which died with it (a write there fails with EPIPE)."""
    try:
        print(line, file=sys.stderr, flush=True)
    except (OSError, ValueError):
        pass


def _exit_after_grace() -> None:
    time.sleep(GRACE_S)
    _say(f"voa: not stopped {GRACE_S:g} s after the launcher: exiting")
    try:
        import multiprocessing

        for worker in multiprocessing.active_children():  # e.g. the VOA engine's workers
            worker.terminate()
    except Exception:  # whatever state multiprocessing is in, we leave now
        pass
    os._exit(1)
