"""The router's malloc arena limit (robots/wire/arenas.py), each case in a fresh interpreter
(the limit is process-wide and must come before threads exist)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from robots.wire.arenas import limit_arenas

CALL = "from robots.wire.arenas import limit_arenas; print(limit_arenas())"


def run(env: dict[str, str]) -> str:
    base = {k: v for k, v in os.environ.items() if k != "MALLOC_ARENA_MAX"}
    done = subprocess.run(
        [sys.executable, "-c", CALL], env=base | env, capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 0, done.stderr
    return done.stdout.strip()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_the_limit_applies_unless_the_user_chose_one() -> None:
    assert run({}) == "True"  # this machine's C library is glibc
    assert run({"MALLOC_ARENA_MAX": "4"}) == "False"  # the user's wins


def test_at_least_one_arena() -> None:
    with pytest.raises(ValueError):
        limit_arenas(0)
