"""VOA in worker processes: the same scores as in-process, refusals reported per job, and a
worker that dies costs its jobs (reported, retried by the service), not the pool."""

from __future__ import annotations

import os
import queue
import signal
import time

import numpy as np
import pytest
from table_jobs import CMAP, SETTINGS, job, score

from coordinator.decide.scoring import TableResult, compute_table
from coordinator.service.voa_pool import VoaPool


def test_workers_score_exactly_what_the_service_would_in_process() -> None:
    jobs = [job(i, step=1 + i % 4) for i in range(40)]
    inline = {r.robot_id: r for r in score(VoaPool(SETTINGS, CMAP, workers=0), jobs)}
    pool = VoaPool(SETTINGS, CMAP, workers=2)
    try:
        pooled = score(pool, jobs)
    finally:
        pool.close()
    assert sorted(r.robot_id for r in pooled) == sorted(inline)  # one result per job
    for r in pooled:
        want = inline[r.robot_id]
        assert r.error is None and r.table is not None and want.table is not None
        assert set(r.table.voa) == {"relocation", "localization"}
        for kind, voa in r.table.voa.items():
            assert np.isfinite(voa).sum() == r.table.predicted.shape[0] - 2 - r.table.step
            # The same engine on the same inputs (to rounding: its batching may differ).
            np.testing.assert_allclose(voa, want.table.voa[kind], rtol=1e-13, atol=1e-15)
        assert len(r.seconds) == 2 and all(s > 0 for s in r.seconds)


def test_a_refused_input_is_an_error_result_and_the_rest_go_on() -> None:
    bad = job(1, cov=-1.0)  # the wire schema refuses this; the engine must too
    pool = VoaPool(SETTINGS, CMAP, workers=1)
    try:
        results = {r.robot_id: r for r in score(pool, [job(0), bad, job(2)])}
    finally:
        pool.close()
    assert results["r1"].table is None and results["r1"].error and not results["r1"].worker_died
    assert results["r0"].table is not None and results["r2"].table is not None
    assert "positive semi-definite" in str(results["r1"].error)
    assert compute_table(SETTINGS, CMAP, bad).error == results["r1"].error


@pytest.mark.timeout(60)
def test_workers_end_when_the_service_is_killed(tmp_path: object) -> None:
    """A SIGKILLed service leaves no worker behind (they watch their parent)."""
    import subprocess
    import sys
    import textwrap

    script = textwrap.dedent(
        """
        import numpy as np
        from robots.model.costmap import CostMap
        from coordinator.settings import CoordinatorSettings
        from coordinator.service.voa_pool import MAX_CHUNK, VoaPool
        pool = VoaPool(CoordinatorSettings(), CostMap(np.zeros((4, 4))), workers=2)
        import time
        time.sleep(2.0)  # let both warm up
        print(*pool.pids(), flush=True)
        time.sleep(60)
        """
    )
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        pids = [int(p) for p in proc.stdout.readline().split()]
        assert len(pids) == 2 and all(_alive(p) for p in pids)
    finally:
        proc.kill()
        proc.wait(10)
    deadline = time.monotonic() + 5
    while any(_alive(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not any(_alive(p) for p in pids)


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


@pytest.mark.timeout(60)
def test_submitted_chunks_come_back_through_the_callback_even_when_a_worker_dies() -> None:
    got: queue.Queue[list[TableResult]] = queue.Queue()
    pool = VoaPool(SETTINGS, CMAP, workers=1)
    try:
        pool.submit([job(0), job(1)], got.put)
        first = got.get(timeout=30)
        assert sorted(r.robot_id for r in first) == ["r0", "r1"] and all(r.table for r in first)
        (pid,) = pool.pids()
        os.kill(pid, signal.SIGKILL)
        time.sleep(0.5)
        lost = score(pool, [job(i) for i in range(2, 7)])
        assert sorted(r.robot_id for r in lost) == [f"r{i}" for i in range(2, 7)]
        assert all(r.worker_died and r.table is None for r in lost)
        again = score(pool, [job(i) for i in range(5)])  # rebuilt by the first submission
        assert len(again) == 5 and all(r.table for r in again) and pool.restarts == 1
        assert pool.pids() and pool.pids() != [pid]
    finally:
        pool.close()


def test_in_process_submit_answers_at_once() -> None:
    got: list[TableResult] = []
    VoaPool(SETTINGS, CMAP, workers=0).submit([job(0)], got.extend)
    assert len(got) == 1 and got[0].table


@pytest.mark.timeout(60)
def test_workers_get_one_blas_thread_and_the_service_keeps_its_environment(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Idle OpenBLAS threads spin: a worker with one per core stole the service's CPU."""
    monkeypatch.delenv("OPENBLAS_NUM_THREADS", raising=False)
    monkeypatch.setenv("MKL_NUM_THREADS", "3")  # a choice of the user's: kept
    pool = VoaPool(SETTINGS, CMAP, workers=1)
    try:
        got: queue.Queue[list[TableResult]] = queue.Queue()
        pool.submit([job(0)], got.put)
        assert got.get(timeout=30)[0].table is not None
        (pid,) = pool.pids()
        with open(f"/proc/{pid}/environ", "rb") as f:
            env = dict(v.split(b"=", 1) for v in f.read().split(b"\0") if b"=" in v)
    finally:
        pool.close()
    assert env[b"OPENBLAS_NUM_THREADS"] == b"1" and env[b"MKL_NUM_THREADS"] == b"3"
    assert "OPENBLAS_NUM_THREADS" not in os.environ
