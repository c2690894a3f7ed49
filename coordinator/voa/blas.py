"""One BLAS thread in each worker process that the coordinator spawns.

numpy's OpenBLAS starts a thread per core in every process and lets idle ones spin for a
while after each call.  A worker process is already one of several busy processes on the
machine (the service, the router, other workers), so those threads only steal cores: on the
2-core machine one VOA worker used 1.5 cores for the work of one, and the service it serves
waited for CPU.  Spawned children read the limits from the environment when they import
numpy, so the limits are set while the children start (a value the user set wins).
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager

VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


@contextmanager
def one_thread_per_child() -> Iterator[None]:
    """Processes spawned inside this block get one BLAS thread each (unless the user chose
    otherwise); this process's environment is as it was afterwards."""
    added = [v for v in VARIABLES if v not in os.environ]
    for v in added:
        os.environ[v] = "1"
    try:
        yield
    finally:
        for v in added:
            os.environ.pop(v, None)
