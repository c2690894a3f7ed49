"""VOA on a Dask cluster (real ``distributed`` processes on 127.0.0.1): the same tables as
in-process, the map on the workers once per map version and not in any task, a worker killed
mid-chunk costing a rescheduling and no decision, a scheduler that does not answer refused
at start-up within a bounded time, and a coordinator deciding for robots through ``dask
scheduler`` and ``dask worker`` processes — and living on when the scheduler dies."""

from __future__ import annotations

import os
import queue
import signal
import sys
import time
from collections.abc import Iterator
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from processes import (
    Fleet,
    belief_bytes,
    coordinator_args,
    fake_robot,
    free_port,
    metrics,
    online,
    plan_bytes,
    program,
    stop,
    voa,
    wait_for,
)
from table_jobs import CMAP, SETTINGS, job, score

from coordinator.cli.launcher import wait_for_port
from coordinator.decide.scoring import TableJob, TableResult, compute_table
from coordinator.service.voa_dask import DaskPool, DaskUnavailable, EngineInputs
from robots.model.costmap import CostMap


@pytest.fixture(scope="module")
def cluster() -> Iterator[Any]:
    from distributed import LocalCluster

    with LocalCluster(
        n_workers=2,
        processes=True,
        threads_per_worker=1,
        host="127.0.0.1",
        dashboard_address=None,
    ) as local:
        yield local


@pytest.fixture
def pool(cluster: Any) -> Iterator[DaskPool]:
    dask_pool = DaskPool(SETTINGS, CMAP, cluster.scheduler_address)
    yield dask_pool
    dask_pool.close()


def check_equal(results: list[TableResult], jobs: list[TableJob], cmap: CostMap) -> None:
    """One result per job, each the table compute_table gives in this process."""
    assert sorted(r.robot_id for r in results) == sorted(j.robot_id for j in jobs)
    by_id = {j.robot_id: j for j in jobs}
    for r in results:
        want = compute_table(SETTINGS, cmap, by_id[r.robot_id])
        assert r.error is None and not r.worker_died, r.error
        assert r.table is not None and want.table is not None
        assert set(r.table.voa) == {"relocation", "localization"}
        for kind, values in r.table.voa.items():
            np.testing.assert_allclose(values, want.table.voa[kind], rtol=1e-13, atol=1e-15)


@pytest.mark.timeout(60)
def test_the_cluster_scores_exactly_what_the_service_would_in_process(pool: DaskPool) -> None:
    jobs = [job(i, step=1 + i % 4) for i in range(20)]
    check_equal(score(pool, jobs), jobs, CMAP)
    assert pool.workers == 2 and len(pool.pids()) == 2


@pytest.mark.timeout(60)
def test_the_map_goes_to_every_worker_once_per_version_and_never_with_a_job(
    pool: DaskPool, cluster: Any
) -> None:
    client = pool._client
    sent: list[tuple[Any, ...]] = []
    submit = client.submit

    def recording(*args: Any, **kwargs: Any) -> Any:
        sent.append(args)
        return submit(*args, **kwargs)

    client.submit = recording
    jobs = [job(i) for i in range(12)]
    for _ in range(3):
        check_equal(score(pool, jobs), jobs, CMAP)
    assert pool.scatters == 1 and len(sent) == 3  # 12 jobs: a chunk of MAX_CHUNK each time
    (inputs,) = {args[1] for args in sent}  # every task names the one scattered future
    assert inputs.key == pool._inputs[1].key  # type: ignore[index]
    for args in sent:  # neither the map nor the settings travel with a task
        assert not any(isinstance(a, CostMap | EngineInputs) for a in args[2])
        assert all(isinstance(j, TableJob) for j in args[2])
    assert len(client.who_has([inputs])[inputs.key]) == 2  # broadcast: on both workers

    other = CostMap(np.random.default_rng(4).random((20, 20)))
    assert other.version != CMAP.version
    pool.cmap = other  # a new map version: scattered again, once
    for _ in range(2):
        check_equal(score(pool, jobs), jobs, other)
    assert pool.scatters == 2


@pytest.mark.timeout(60)
def test_a_worker_killed_while_it_holds_a_chunk_costs_a_rescheduling_not_a_result(
    pool: DaskPool,
) -> None:
    client = pool._client
    jobs = [job(i, step=1) for i in range(48)]  # one chunk of ~2 s on one worker
    got: queue.Queue[list[TableResult]] = queue.Queue()
    pool.submit(jobs, got.put)

    def holder() -> str | None:
        return next((w for w, keys in client.processing().items() if keys), None)

    address = wait_for(holder, 20, "a worker computing the chunk")
    pid = client.run(os.getpid, workers=[address])[address]
    os.kill(pid, signal.SIGKILL)
    results = got.get(timeout=45)
    check_equal(results, jobs, CMAP)
    assert pid not in pool.pids()


@pytest.mark.timeout(30)
def test_a_scheduler_that_does_not_answer_is_a_clear_error_at_start() -> None:
    address = f"tcp://127.0.0.1:{free_port()}"
    t0 = time.monotonic()
    with pytest.raises(DaskUnavailable, match=f"no Dask scheduler answered at {address}"):
        DaskPool(SETTINGS, CMAP, address, connect_timeout=2.0)
    assert time.monotonic() - t0 < 15


def dask(*args: str, log: Path) -> Any:
    """``dask <args>`` (the CLI of the installed ``distributed``), its output in ``log``."""
    return program([sys.executable, "-m", "dask", *args], log)


@pytest.mark.timeout(90)
def test_a_coordinator_decides_through_dask_processes_and_outlives_its_scheduler(
    tmp_path: Path,
) -> None:
    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    fleet = Fleet(tmp_path, "test/dask")
    log = tmp_path / "coordinator.log"
    scheduler_args = ("scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard")
    worker_args = ("worker", address, "--nthreads", "1", "--host", "127.0.0.1", "--no-dashboard")
    with dask(*scheduler_args, log=tmp_path / "scheduler.log") as scheduler:
        assert wait_for_port(port, 30)
        with (
            dask(*worker_args, "--no-nanny", log=tmp_path / "worker.log"),
            fleet.router(),
            fleet.coordinator(
                tmp_path / "voa.db", VOA_MAX_CANDIDATES="4", VOA_DASK_SCHEDULER=address
            ) as (coord, api),
            fleet.session() as bus,
        ):
            assert f"VOA on the Dask cluster at {address}: 1 worker threads" in log.read_text()
            fake_robot(bus, "a1", steps=3, known=online(api, "a1"))
            fake_robot(bus, "b2", steps=2, known=online(api, "b2"))
            wait_for(lambda: api.get("/decisions").json()["total"], 30, "a decision")
            stop(scheduler)
            # A new plan needs a new table: its chunk finds the scheduler gone.
            bus.session.put(fleet.keys.plan("a1"), plan_bytes("a1", plan_id="p2"))
            time.sleep(0.3)
            bus.session.put(fleet.keys.belief("a1"), belief_bytes("a1", 3, 0, plan_id="p2"))
            lost = f"Dask cluster at {address} lost"
            wait_for(lambda: lost in log.read_text(), 30, "the loss logged")
            losses = wait_for(
                lambda: metrics(api).get("voa_dask_scheduler_losses_total"), 10, "the count"
            )
            assert losses == 1
            assert coord.poll() is None and api.get("/health").json()["ok"]


@pytest.mark.timeout(90)
def test_a_scheduler_lost_and_back_costs_failed_chunks_then_a_new_client_and_scatter(
    tmp_path: Path,
) -> None:
    """While the scheduler is away a chunk comes back ``worker_died`` (a second later, not at
    once); once the client has given up on it and a scheduler answers at the address again,
    the pool makes a new client, scatters the map to the new cluster and its chunks are
    scored again."""
    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    scheduler_args = ("scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard")
    worker_args = ("worker", address, "--nthreads", "1", "--host", "127.0.0.1", "--no-dashboard")

    def cluster(n: int) -> Any:
        log = tmp_path / f"cluster{n}.log"
        stack = ExitStack()
        stack.enter_context(dask(*scheduler_args, log=log))
        assert wait_for_port(port, 30)
        stack.enter_context(dask(*worker_args, "--no-nanny", log=log))
        return stack

    jobs = [job(i) for i in range(3)]
    with cluster(1) as first:
        pool = DaskPool(SETTINGS, CMAP, address, connect_timeout=2.0)
        try:
            check_equal(score(pool, jobs), jobs, CMAP)
            first.close()  # scheduler and worker gone
            t0 = time.monotonic()
            lost = score(pool, jobs)
            assert all(r.worker_died and r.table is None for r in lost)
            assert time.monotonic() - t0 >= 0.9 and pool.scheduler_losses == 1
            # The client gives up after its 2 s: from then on the pool tries new ones.
            wait_for(lambda: pool._client.status == "closed", 20, "the client to give up")
            score(pool, jobs)  # finds it closed: a new client is looked for
            with cluster(2):

                def scored() -> list[TableResult] | None:
                    results = score(pool, jobs)
                    return None if any(r.table is None for r in results) else results

                check_equal(wait_for(scored, 60, "chunks scored again"), jobs, CMAP)
                assert pool.scatters == 2 and pool.scheduler_losses == 1 and pool.restarts == 1
        finally:
            pool.close()


@pytest.mark.timeout(60)
def test_a_coordinator_without_its_scheduler_stops_with_the_reason(tmp_path: Path) -> None:
    address = f"tcp://127.0.0.1:{free_port()}"
    fleet = Fleet(tmp_path, "test/dask-down")
    log = tmp_path / "coordinator.log"
    args = coordinator_args(fleet.endpoint, fleet.fleet, free_port(), tmp_path / "voa.db")
    with fleet.router(), voa(*args, log=log, env={"VOA_DASK_SCHEDULER": address}) as proc:
        assert proc.wait(timeout=45) != 0
    assert f"no Dask scheduler answered at {address}" in log.read_text()


@pytest.mark.timeout(90)
def test_background_chunks_wait_for_the_urgent_ones(pool: DaskPool) -> None:
    """Tables filled in ahead go out two per worker (``fills_per_worker``) at a lower task
    priority: a chunk a belief waits for, submitted after them, runs as soon as a worker is
    free — not behind every background chunk, as first-in first-out would have it."""
    import threading

    assert pool.fills_per_worker == 2
    order: list[str] = []
    lock = threading.Lock()
    finished = threading.Event()

    def done(label: str) -> Any:
        def record(results: list[TableResult]) -> None:
            assert all(r.error is None for r in results), results[0].error
            with lock:
                order.append(label)
                if len(order) == 7:
                    finished.set()

        return record

    heavy = [job(i) for i in range(25)]  # about a second a chunk on one worker
    for b in range(6):  # three per worker: two running or sent, the rest queued
        pool.submit(heavy, done(f"background-{b}"), background=True)
    time.sleep(0.05)
    pool.submit([job(0)], done("urgent"))
    assert finished.wait(60), order
    # Behind at most the two a worker holds (running, and sent ahead), so ahead of the two
    # still queued when it came; first in, first out would put it last.
    assert order.index("urgent") <= 4, order


@pytest.mark.timeout(60)
def test_every_worker_gets_the_malloc_settings_the_engine_needs(pool: DaskPool) -> None:
    """distributed's nanny fixes glibc's trim and mmap thresholds low (``MALLOC_TRIM_THRESHOLD_``),
    which more than doubled a table's engine time; the pool's worker plugin raises them on
    every worker before it runs a chunk."""
    from coordinator.service.voa_dask import EngineMalloc

    plugins = pool._client.run(lambda dask_worker: sorted(dask_worker.plugins))
    assert len(plugins) == 2
    assert all(EngineMalloc.name in names for names in plugins.values()), plugins
