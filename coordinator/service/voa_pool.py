"""VOA in worker processes, so the engine never holds the service's GIL.

With a thousand robots the engine is most of the coordinator's CPU.  Run in the service's
own process it starves everything that shares the interpreter lock with it — the Zenoh
callbacks that ingest beliefs and the REST handlers — so every figure of the load benchmark
went up together.  Here jobs (:class:`coordinator.decide.scoring.TableJob`, small and picklable) go
to ``workers`` spawned processes in chunks, and results come back as each chunk finishes.
``workers=0`` scores in the calling thread (tests of the pure logic, tiny deployments).

Each worker loads the settings and the map once, at start-up.  A worker that dies (killed,
out of memory) breaks the pool: the jobs it held come back as ``worker_died`` results, and
the next submission rebuilds the pool.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Protocol

from coordinator.decide.scoring import TableJob, TableResult, compute_table
from coordinator.settings import CoordinatorSettings
from coordinator.voa.blas import one_thread_per_child
from robots.model.costmap import CostMap

log = logging.getLogger("voa.coordinator")

#: Most jobs per chunk: small enough that the first results come back early, large enough
#: that the per-chunk round trip (~0.2 ms) stays well under the chunk's engine time.
MAX_CHUNK = 16

#: How often a worker checks that the service that started it is still there.
PARENT_POLL_S = 0.5
#: malloc in an engine process: arrays up to this size come from the heap, which keeps up
#: to ``TRIM_THRESHOLD`` free before giving memory back (glibc's own dynamic limits, fixed).
MMAP_THRESHOLD = 32 << 20
TRIM_THRESHOLD = 64 << 20

_settings: CoordinatorSettings | None = None
_cmap: CostMap | None = None


def engine_malloc() -> None:
    """glibc malloc settings under which the engine runs at full speed, whatever the
    environment says.  ``MALLOC_TRIM_THRESHOLD_`` (which distributed sets for the workers it
    starts, and so for processes started after it) also pins the mmap threshold at 128 kB,
    and then every array the engine makes is mapped and faulted in anew: a floor-plan table
    took 265 ms under it against 115 ms without, and 103 ms with these thresholds."""
    from robots.wire.arenas import M_MMAP_THRESHOLD, M_TRIM_THRESHOLD, mallopt

    mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD)
    mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD)


def _init(settings: CoordinatorSettings, cmap: CostMap, parent: int) -> None:
    import signal
    import threading

    engine_malloc()
    # Ctrl-C reaches the whole process group; the service, not its workers, shuts down.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    global _settings, _cmap
    _settings, _cmap = settings, cmap
    threading.Thread(target=_exit_with, args=(parent,), name="parent-watch", daemon=True).start()


def _exit_with(parent: int) -> None:
    """End this worker when the service is gone.  A worker holds both ends of its task
    pipe, so a SIGKILLed service never shows it an end of file: it would wait forever."""
    while os.getppid() == parent:
        time.sleep(PARENT_POLL_S)
    os._exit(0)


def _warm() -> int:
    """Import the engine (numpy, scipy) before the first real job needs it."""
    import coordinator.voa.engine  # noqa: F401

    return os.getpid()


def _table_chunk(jobs: Sequence[TableJob]) -> list[TableResult]:
    assert _settings is not None and _cmap is not None, "worker not initialised"
    return [compute_table(_settings, _cmap, job) for job in jobs]


class Pool(Protocol):
    """What the pipeline needs of a pool: this module's processes or a Dask cluster's
    workers (``coordinator/service/voa_dask.py``)."""

    #: Engine processes (or threads) the pipeline keeps busy: two chunks out per worker.
    @property
    def workers(self) -> int: ...

    restarts: int
    #: Background chunks (tables filled in ahead) out per worker at once: one where they
    #: queue in order with the urgent ones; more where the pool runs urgent chunks first
    #: (``background``), so a worker need not idle through a background chunk's round trip.
    fills_per_worker: int

    def submit(
        self,
        jobs: Sequence[TableJob],
        done: Callable[[list[TableResult]], None],
        background: bool = False,
    ) -> None: ...

    def pids(self) -> list[int]: ...

    def close(self) -> None: ...


def make_pool(settings: CoordinatorSettings, cmap: CostMap) -> Pool:
    """The service's pool: a Dask cluster's workers with ``dask_scheduler``, else
    ``workers`` processes of its own (the embedded default)."""
    if settings.dask_scheduler:
        from coordinator.service.voa_dask import DaskPool

        return DaskPool(settings, cmap, settings.dask_scheduler)
    return VoaPool(settings, cmap, settings.workers)


class VoaPool:
    """``submit(chunk, done)`` tabulates a chunk of jobs; ``done`` gets one
    :class:`TableResult` per job."""

    def __init__(self, settings: CoordinatorSettings, cmap: CostMap, workers: int) -> None:
        if workers < 0:
            raise ValueError(f"workers must be >= 0, got {workers}")
        self.settings, self.cmap, self.workers = settings, cmap, workers
        self.restarts = 0
        #: The executor's queue is first in, first out: a second background chunk per
        #: worker would hold up the urgent chunk submitted after it.
        self.fills_per_worker = 1
        self._broken = False
        self._pool: ProcessPoolExecutor | None = None
        if workers:
            self._pool = self._start()

    def _start(self) -> ProcessPoolExecutor:
        pool = ProcessPoolExecutor(
            max_workers=self.workers,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_init,
            initargs=(self.settings, self.cmap, os.getpid()),
        )
        with one_thread_per_child():  # the first submission spawns every worker
            for _ in range(self.workers):
                pool.submit(_warm)
        return pool

    def submit(
        self,
        jobs: Sequence[TableJob],
        done: Callable[[list[TableResult]], None],
        background: bool = False,
    ) -> None:
        """Tabulate ``jobs`` (one chunk) without waiting; ``done`` receives their results, from
        the pool's own thread (or at once, in-process).  A broken pool is rebuilt at the next
        submission: the jobs it held come back as ``worker_died``.  ``background`` changes
        nothing here (chunks run in the order they came)."""
        if self._pool is None:
            done([compute_table(self.settings, self.cmap, job) for job in jobs])
            return
        if self._broken:
            self._broken = False
            self._restart()
        chunk = list(jobs)
        try:
            future = self._pool.submit(_table_chunk, chunk)
        except BrokenProcessPool:
            self._broken = True
            done(failed(chunk, "VOA worker process died"))
            return

        def finished(f: Future[list[TableResult]]) -> None:
            try:
                results = f.result()
            except BrokenProcessPool:
                self._broken = True  # rebuilt by the next submit, not from the pool's thread
                results = failed(chunk, "VOA worker process died")
            except Exception as exc:  # e.g. a result that could not be pickled: not retried
                results = failed(chunk, f"VOA worker failed: {exc}", died=False)
            done(results)

        future.add_done_callback(finished)

    def _restart(self) -> None:
        self.restarts += 1
        log.error("VOA worker pool broken: starting a new one (restart %d)", self.restarts)
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
        self._pool = self._start()

    def pids(self) -> list[int]:
        """The worker processes' ids (empty when scoring in-process)."""
        if self._pool is None:
            return []
        return [p.pid for p in getattr(self._pool, "_processes", {}).values() if p.pid]

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None


def failed(jobs: Sequence[TableJob], reason: str, died: bool = True) -> list[TableResult]:
    """``jobs`` come back without tables: with ``died`` their worker was lost (the pipeline
    scores their robots again), else the engine's answer could not be had (not retried)."""
    return [
        TableResult(j.robot_id, j.plan_id, None, j.fill_of, j.piece, (), reason, worker_died=died)
        for j in jobs
    ]
