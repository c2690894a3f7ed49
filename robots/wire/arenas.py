"""glibc malloc settings for long-running processes: fewer arenas in a Zenoh process, and
freed memory kept for reuse in a numpy-heavy one.

glibc gives each thread that allocates under contention an arena of its own, up to eight
per core, and an arena's freed pages stay mapped between its live blocks.  The router's
Rust runtime moves work between its threads, so every burst of declarations (a robot
process of 50 robots starting) left more pages held in more arenas: its resident memory
rose by steps at each restart and kept rising.  Measured here (25 restarts of a 50-robot
process against one router): +2.8 MB and still rising with glibc's default; +1.65 MB,
flat from the 16th restart on, with two arenas.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os

#: ``mallopt``'s parameter numbers (glibc's ``M_ARENA_MAX``, ``M_TRIM_THRESHOLD``,
#: ``M_MMAP_THRESHOLD``).
M_ARENA_MAX = -8
M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
#: Arenas a router keeps (the environment's ``MALLOC_ARENA_MAX`` wins when set).
ROUTER_ARENAS = 2


def limit_arenas(n: int = ROUTER_ARENAS) -> bool:
    """Limit this process to ``n`` malloc arenas; call it before the threads start.  True
    when applied; False when the user set ``MALLOC_ARENA_MAX`` (theirs is in force) or the C
    library is not glibc (nothing to do)."""
    if n < 1:
        raise ValueError("at least one malloc arena")
    if "MALLOC_ARENA_MAX" in os.environ:
        return False
    return mallopt(M_ARENA_MAX, n)


def mallopt(param: int, value: int) -> bool:
    """glibc's ``mallopt(param, value)``; False when it refused or the C library is not
    glibc (nothing to do)."""
    name = ctypes.util.find_library("c")
    if name is None:
        return False
    call = getattr(ctypes.CDLL(name), "mallopt", None)
    if call is None:
        return False
    call.argtypes, call.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    return bool(call(param, value))
