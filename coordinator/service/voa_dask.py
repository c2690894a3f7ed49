"""VOA on a Dask cluster: the pool of :mod:`coordinator.service.voa_pool` over a
``distributed`` scheduler and its workers (``VOA_DASK_SCHEDULER=tcp://host:8786``).

The jobs are the same pure :class:`~coordinator.decide.scoring.TableJob` chunks.  The map and
the settings are what every job needs and what is large (a 400×400 map is 1.3 MB, a job a
few kB), so they go to every worker once per map version — scattered with ``broadcast`` and
kept as a future — and each task names that future rather than carrying them (the
scheduler's Active Memory Manager, which would drop the copies, is stopped).  A worker
keeps the scattered map object between tasks, and with it the engine's per-map caches.

What is lost costs a retry, not a decision:

- a worker that dies while it holds a chunk: the scheduler gives the chunk to another
  (up to ``distributed.scheduler.allowed-failures`` deaths, 3 by default); a chunk whose task
  raised is run again ``RETRIES`` times.  Only then do its jobs come back ``worker_died``,
  and the pipeline scores their robots again;
- the scheduler: the client cancels every future (their jobs come back ``worker_died``
  ``RETRY_AFTER_S`` later, so robots are not resubmitted in a tight loop while it is away)
  and reconnects for ``connect_timeout`` s; after that a new client is tried in the
  background every ``RETRY_AFTER_S``.  Each loss is logged and counted
  (``scheduler_losses``), and the map is scattered again once the cluster is back.

A scheduler that does not answer at start-up, or that has no worker within
``START_WORKERS_S``, is a :class:`DaskUnavailable` error.  ``done`` callbacks run on
distributed's callback thread, not its event loop, as the process pool's run on its own.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from distributed import WorkerPlugin

from coordinator.decide.scoring import TableJob, TableResult, compute_table
from coordinator.service.voa_pool import engine_malloc, failed
from coordinator.settings import CoordinatorSettings
from robots.model.costmap import CostMap

log = logging.getLogger("voa.coordinator")

#: How long the client tries to reach the scheduler, at start-up and after losing it.
CONNECT_TIMEOUT_S = 10.0
#: How long start-up waits for the first worker: the map is scattered to the workers there.
START_WORKERS_S = 60.0
#: Runs of a chunk whose task raised, after the first (worker deaths are the scheduler's).
RETRIES = 2
#: While the scheduler is away: chunks come back failed this late, new clients this often.
RETRY_AFTER_S = 1.0
#: Background chunks out per worker: the scheduler and the workers run urgent chunks first
#: (task priority), so a second one keeps a worker busy through the first's round trip —
#: 8–14 ms a chunk here, which one at a time would leave idle.
FILLS_PER_WORKER = 2
#: Dask task priority of a background chunk (urgent chunks have the default, 0).
BACKGROUND_PRIORITY = -1


class DaskUnavailable(ConnectionError):
    """No Dask scheduler answered at the address, or it has no worker."""


@dataclass(frozen=True)
class EngineInputs:
    """What every task needs besides its jobs: scattered once per map version."""

    settings: CoordinatorSettings
    cmap: CostMap


class EngineMalloc(WorkerPlugin):
    """A worker plugin: the engine processes' malloc settings (``engine_malloc``) on every
    worker — distributed's nanny starts them with ``MALLOC_TRIM_THRESHOLD_=65536``, under
    which a floor-plan table took 265 ms against 115 ms."""

    name = "voa-engine-malloc"

    def setup(self, worker: Any) -> None:
        engine_malloc()


def table_chunk(inputs: EngineInputs, jobs: Sequence[TableJob]) -> list[TableResult]:
    """One chunk, on a Dask worker (``inputs``: the scattered map and settings)."""
    return [compute_table(inputs.settings, inputs.cmap, job) for job in jobs]


class DaskPool:
    """``submit(chunk, done)`` tabulates a chunk on the cluster; ``done`` gets one
    :class:`TableResult` per job.  Raises :class:`DaskUnavailable` when ``address`` does not
    answer within ``connect_timeout`` s."""

    def __init__(
        self,
        settings: CoordinatorSettings,
        cmap: CostMap,
        address: str,
        connect_timeout: float = CONNECT_TIMEOUT_S,
        start_workers_s: float = START_WORKERS_S,
    ) -> None:
        self.settings, self.cmap, self.address = settings, cmap, address
        self.connect_timeout = connect_timeout
        #: New clients made after the old one gave up on a lost scheduler.
        self.restarts = 0
        self.scheduler_losses = 0
        #: Broadcasts of the map and settings (one per map version and connection).
        self.scatters = 0
        self.fills_per_worker = FILLS_PER_WORKER
        self._lock = threading.Lock()
        self._down = False
        self._closed = False
        self._reconnecting = False
        self._inputs: tuple[str, Any] | None = None  # (map version, its future)
        self._client = self._connect()
        try:
            self._client.wait_for_workers(1, timeout=start_workers_s)
        except TimeoutError:
            self._client.close()
            raise DaskUnavailable(
                f"the Dask scheduler at {address} has no worker after {start_workers_s:g} s"
            ) from None
        self._inputs_future()
        log.info("VOA on the Dask cluster at %s: %d worker threads", address, self.workers)

    def _connect(self) -> Any:
        from distributed import Client

        try:
            client = Client(self.address, timeout=self.connect_timeout, set_as_default=False)
        except (OSError, TimeoutError) as exc:
            raise DaskUnavailable(
                f"no Dask scheduler answered at {self.address} within "
                f"{self.connect_timeout:g} s: {exc}"
            ) from None
        # The scheduler's Active Memory Manager drops every copy but one of a key no waiting
        # task needs: the map's copies on the other workers, and with them the engine's
        # per-map caches, so each worker would fetch it again and start cold.  The VOA
        # cluster is the coordinator's own: the manager is stopped (the map stays broadcast).
        client.amm.stop()
        # Every worker, and each one that joins later, before it runs a chunk.
        client.register_plugin(EngineMalloc())
        return client

    @property
    def workers(self) -> int:
        """Worker threads in the cluster now (workers that join later count from the
        client's next refresh).  ``Client.scheduler_info()`` is a round trip to the scheduler;
        the copy the client refreshes itself (every 2 s) is enough to pace the pipeline."""
        info = getattr(self._client, "_scheduler_identity", None) or {}
        return int(info.get("total_threads", 0))

    def _inputs_future(self) -> Any:
        """The scattered map and settings, scattered again for a new map version or a
        cluster that lost them (a new client, or every worker that held them gone)."""
        version = self.cmap.version
        if self._inputs is not None and self._inputs[0] == version:
            if self._inputs[1].status == "finished":
                return self._inputs[1]
        future = self._client.scatter(
            EngineInputs(self.settings, self.cmap),
            broadcast=True,
            hash=False,
            timeout=self.connect_timeout,
        )
        self._inputs = (version, future)
        self.scatters += 1
        return future

    def submit(
        self,
        jobs: Sequence[TableJob],
        done: Callable[[list[TableResult]], None],
        background: bool = False,
    ) -> None:
        """Tabulate ``jobs`` (one chunk) without waiting; ``done`` receives their results
        from distributed's callback thread (or a timer's, while the scheduler is away).
        A ``background`` chunk runs after every urgent one the cluster holds."""
        chunk = list(jobs)
        client = self._client
        if client.status != "running" or not self.workers:
            self._lost(f"client {client.status}, {self.workers} worker threads")
            self._fail_later(chunk, done, "Dask scheduler unreachable")
            return
        try:
            inputs = self._inputs_future()
            future = client.submit(
                table_chunk,
                inputs,
                chunk,
                retries=RETRIES,
                pure=False,
                priority=BACKGROUND_PRIORITY if background else 0,
            )
        except Exception as exc:  # it went away between the check and the call
            self._lost(str(exc))
            self._fail_later(chunk, done, f"Dask scheduler unreachable: {exc}")
            return
        if self._down:
            self._down = False
            log.warning("Dask cluster at %s usable again", self.address)

        def finished(f: Any) -> None:
            results = self._results(f, chunk)
            if results is None:  # cancelled: the scheduler was lost
                self._fail_later(chunk, done, "Dask scheduler connection lost")
            else:
                done(results)

        future.add_done_callback(finished)

    def _results(self, future: Any, chunk: list[TableJob]) -> list[TableResult] | None:
        """A finished task's results, or its jobs failed; None when it was cancelled."""
        from distributed import KilledWorker

        if future.status == "cancelled":
            self._lost("its futures were cancelled")
            return None
        try:
            return list(future.result())
        except KilledWorker as exc:  # the scheduler's allowed failures used up
            return failed(chunk, f"VOA worker died: {exc}")
        except Exception as exc:  # raised on every retry, or its result did not arrive
            return failed(chunk, f"VOA worker failed: {exc}", died=False)

    def _lost(self, why: str) -> None:
        """Count a lost cluster (its scheduler gone, or every worker) once per outage, and
        look for a new scheduler when the client has given up on the old one."""
        with self._lock:
            if not self._down:
                self._down = True
                self.scheduler_losses += 1
                log.error(
                    "Dask cluster at %s lost (%s): VOA jobs fail until it is back (loss %d)",
                    self.address,
                    why,
                    self.scheduler_losses,
                )
            start = self._client.status == "closed" and not self._reconnecting
            start = start and not self._closed
            if start:
                self._reconnecting = True
        if start:
            threading.Thread(target=self._reconnect, name="voa-dask-reconnect", daemon=True).start()

    def _reconnect(self) -> None:
        """A new client once the scheduler answers again (this thread only)."""
        while not self._closed:
            try:
                client = self._connect()
            except DaskUnavailable:
                time.sleep(RETRY_AFTER_S)
                continue
            with self._lock:
                if self._closed:
                    client.close()
                    return
                self._client, self._inputs = client, None
                self.restarts += 1
                self._reconnecting = False
            log.warning(
                "Dask scheduler at %s: new client (restart %d)", self.address, self.restarts
            )
            return

    def _fail_later(
        self, chunk: list[TableJob], done: Callable[[list[TableResult]], None], reason: str
    ) -> None:
        timer = threading.Timer(RETRY_AFTER_S, done, args=(failed(chunk, reason),))
        timer.daemon = True
        timer.start()

    def pids(self) -> list[int]:
        """The Dask workers' process ids (on their own hosts: only meaningful on this one)."""
        import os

        return sorted(self._client.run(os.getpid).values())

    def close(self) -> None:
        with self._lock:
            self._closed = True
        self._client.close()
