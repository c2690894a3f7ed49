"""The Dask pool's cost beside the local process pool's: ``voa load-bench --dask-workers N``
runs the fleet load against a ``distributed.LocalCluster`` of N worker processes
(:func:`local_cluster`), and ``--dask-overhead`` times chunks through both pools
(:func:`overhead`).

The overhead run starts both pools with the same N workers (the local pool: ``VoaPool``,
spawned processes; Dask: a LocalCluster on 127.0.0.1, one thread per worker, its scheduler in
this process) and sends each the same chunks one at a time, each after the last came back,
the two pools taking turns (so that a shared machine's load weighs on both alike):

- ``small``: one job of ``voa load-bench``'s default setting (16×16 random map, a straight
  plan of 10 steps, relocation, 5 candidates) — an engine time of about a millisecond, so its
  round trip is nearly all overhead;
- ``small×16``: sixteen of them in one chunk (``MAX_CHUNK``, what the pipeline sends on a
  small map);
- ``floorplan``: one robot's first table on the floor-plan setting (``example:floorplan_7``,
  400×400 at 0.05 m, a 20 m free-space path at 0.25 m steps, ΔΣ 0.05, both kinds, 15
  candidates) — what the pipeline sends one at a time there.

Per chunk: the round trip (submit → ``done``), the engine's own seconds (the results'
``seconds``), and the overhead = round trip − engine time, as medians; then the same chunks
sent two per worker at once, as the pipeline sends them, and the worker time each takes up
beyond its engine time (``busy oh``: what limits throughput, where the round trip limits
latency).  The ratio of Dask's overhead to the local pool's is the figure against the same
run's baseline.  From the ``small`` overheads: the engine time per chunk above which Dask's
overhead is below 10 %, 5 % and 1 % of it.  On paper, from the ``floorplan`` worker time: a
robot on that setting needs one new table per plan (m + 1 = 81 beliefs, 81 s at 1 Hz) when
its beliefs follow the model, so N busy workers serve about N · 81 s / that time robots
(fills, departing beliefs and the fleet's start-up, when every robot needs a table at once,
come on top).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import platform
import queue
import statistics
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from coordinator.decide.scoring import TableJob
    from coordinator.service.voa_pool import Pool
    from coordinator.settings import CoordinatorSettings
    from robots.model.costmap import CostMap

#: Chunks timed per case after the warm-up ones (engine caches filled, workers imported).
REPEATS = {"small": 60, "small×16": 30, "floorplan": 12}
WARM = 3
#: Shares of an engine time that Dask's overhead is compared with.
SHARES = (0.10, 0.05, 0.01)
#: Beliefs per plan on the floor-plan setting (m + 1, at 1 Hz: seconds per plan).
FLOORPLAN_BELIEFS_PER_PLAN = 81


@dataclass(frozen=True)
class Cluster:
    """A running LocalCluster: its scheduler's address and its worker processes."""

    address: str
    pids: list[int]


@contextlib.contextmanager
def local_cluster(workers: int) -> Iterator[Cluster]:
    """A ``distributed.LocalCluster`` of ``workers`` processes, one thread each, on
    127.0.0.1 without a dashboard (no port to clash), torn down on the way out."""
    from distributed import Client, LocalCluster

    with LocalCluster(
        n_workers=workers,
        processes=True,
        threads_per_worker=1,
        host="127.0.0.1",
        dashboard_address=None,
    ) as cluster:
        with Client(cluster, set_as_default=False) as client:
            pids = sorted(client.run(os.getpid).values())
        yield Cluster(cluster.scheduler_address, pids)


@dataclass(frozen=True)
class Case:
    name: str
    settings: CoordinatorSettings
    cmap: CostMap
    chunk: list[TableJob]


def cases() -> list[Case]:
    """The three chunks the pools are timed on (module docstring)."""
    import numpy as np

    from coordinator.bench.load_bench import cut_polyline
    from coordinator.decide.normalise import candidate_lattice
    from coordinator.decide.scoring import TableJob
    from coordinator.settings import CoordinatorSettings
    from robots.model.costmap import CostMap
    from robots.model.mapfiles import load_map
    from robots.model.mapgen import FreeSpace
    from robots.model.motion import MotionNoise, Plan

    zero = ((0.0, 0.0), (0.0, 0.0))
    small_map = CostMap(np.random.default_rng(0).random((16, 16)))
    small_plan = Plan.from_waypoints([[2.0, 2.0], [10.0, 8.0]])
    small = CoordinatorSettings.model_validate({"kinds": ["relocation"], "max_candidates": 5})

    def small_job(i: int) -> TableJob:
        steps = tuple(candidate_lattice(small_plan.m, 5))
        return TableJob(f"s{i}", "p", small_plan, MotionNoise.isotropic(0.2), 0, zero, 0, steps)

    fine_map = load_map("example:floorplan_7")
    route = FreeSpace.of(fine_map).path(np.random.default_rng([0, 0]), 20.0)
    fine_plan = Plan.from_waypoints(cut_polyline(route, 20.0, 1)[0], 0.25)
    both = {"kinds": ["relocation", "localization"], "max_candidates": 15}
    fine = CoordinatorSettings.model_validate(both)
    steps = tuple(candidate_lattice(fine_plan.m, 15))
    noise = MotionNoise.isotropic(0.05)
    fine_job = TableJob("f0", "p", fine_plan, noise, 0, zero, 0, steps)
    return [
        Case("small", small, small_map, [small_job(0)]),
        Case("small×16", small, small_map, [small_job(i) for i in range(16)]),
        Case("floorplan", fine, fine_map, [fine_job]),
    ]


@dataclass(frozen=True)
class Timing:
    """One chunk through one pool: sent alone, the medians of its round trip and engine
    time; pipelined two per worker, as the pipeline sends them, the worker time per chunk
    not spent in the engine (wall time × workers − engine time, per chunk)."""

    round_trip_s: float
    engine_s: float
    busy_overhead_s: float

    @property
    def overhead_s(self) -> float:
        return self.round_trip_s - self.engine_s


class Chunks:
    """Sends one chunk through one pool and waits for it, timing both."""

    def __init__(self, pool: Pool, chunk: list[TableJob]) -> None:
        self.pool, self.chunk = pool, chunk
        self._got: queue.SimpleQueue[tuple[float, list[Any]]] = queue.SimpleQueue()

    def _done(self, results: list[Any]) -> None:
        self._got.put((time.perf_counter(), results))

    def _receive(self) -> tuple[float, float]:
        """When the next chunk came back, and its engine seconds."""
        t, results = self._got.get(timeout=120)
        if any(r.table is None for r in results):
            raise RuntimeError(f"a chunk failed: {results[0].error}")
        return t, sum(s for r in results for s in r.seconds)

    def alone(self) -> tuple[float, float]:
        """One chunk, nothing else out: its round trip and engine seconds."""
        t0 = time.perf_counter()
        self.pool.submit(self.chunk, self._done)
        t1, engine = self._receive()
        return t1 - t0, engine

    def pipelined(self, repeats: int, workers: int) -> float:
        """``repeats`` chunks, ``2 · workers`` out at once: worker seconds per chunk beyond
        its engine time."""
        sent = received = 0
        engine = 0.0
        t0 = time.perf_counter()
        while received < repeats:
            while sent < repeats and sent - received < 2 * workers:
                self.pool.submit(self.chunk, self._done)
                sent += 1
            engine += self._receive()[1]
            received += 1
        return ((time.perf_counter() - t0) * workers - engine) / repeats


def measure(workers: int, chunks: list[Case]) -> dict[str, dict[str, Timing]]:
    """Every case through the local pool and a LocalCluster, both of ``workers`` workers,
    the chunks sent alone taking turns between the two pools (after ``WARM`` untimed
    rounds), so that the load of a shared machine weighs on both alike."""
    from coordinator.service.voa_dask import DaskPool
    from coordinator.service.voa_pool import VoaPool

    out: dict[str, dict[str, Timing]] = {}
    with local_cluster(workers) as cluster:
        for case in chunks:
            repeats = REPEATS[case.name]
            pools: dict[str, Pool] = {}
            try:
                pools["local"] = VoaPool(case.settings, case.cmap, workers)
                pools["dask"] = DaskPool(case.settings, case.cmap, cluster.address)
                senders = {name: Chunks(pool, case.chunk) for name, pool in pools.items()}
                alone: dict[str, list[tuple[float, float]]] = {name: [] for name in pools}
                for i in range(WARM + repeats):
                    for name, sender in senders.items():
                        timed = sender.alone()
                        if i >= WARM:
                            alone[name].append(timed)
                out[case.name] = {
                    name: Timing(
                        statistics.median(t for t, _ in alone[name]),
                        statistics.median(e for _, e in alone[name]),
                        sender.pipelined(repeats, workers),
                    )
                    for name, sender in senders.items()
                }
            finally:
                for pool in pools.values():
                    pool.close()
    return out


def overhead(args: argparse.Namespace) -> int:
    """``voa load-bench --dask-overhead``: the table of the module docstring."""
    workers = max(1, args.dask_workers or args.workers)
    chunks = cases()
    before = os.getloadavg()
    figures = measure(workers, chunks)
    after = os.getloadavg()
    print(
        f"VOA pool overhead per chunk, {workers} worker(s): local process pool (baseline) vs "
        f"Dask LocalCluster on 127.0.0.1, medians of chunks sent alone, the pools taking turns"
    )
    print(
        f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}; "
        f"load average before {', '.join(f'{v:.2f}' for v in before)}, after "
        + ", ".join(f"{v:.2f}" for v in after)
    )
    head = ("local:", "engine", "rt", "oh", "busy oh", "dask:", "engine", "rt", "oh", "busy oh")
    print(f"{'chunk':<10}{'jobs':>5}" + "".join(f"{h:>8}" for h in head) + f"{'ratio oh':>10}")
    for case in chunks:
        local, dask = figures[case.name]["local"], figures[case.name]["dask"]
        ratio = dask.overhead_s / local.overhead_s if local.overhead_s > 0 else float("nan")
        cells = [
            "" if isinstance(v, str) else f"{1000 * v:.2f}"
            for t in (local, dask)
            for v in ("", t.engine_s, t.round_trip_s, t.overhead_s, t.busy_overhead_s)
        ]
        print(
            f"{case.name:<10}{len(case.chunk):>5}"
            + "".join(f"{c:>8}" for c in cells)
            + f"{ratio:>9.1f}×"
        )
    print(
        "(ms per chunk; rt: submit → done, alone; oh: rt − engine time; busy oh: worker time per "
        "chunk sent two per worker at once − engine time; ratio oh: Dask's oh / the local pool's)"
    )
    small = figures["small"]["dask"]
    for how, cost in (("alone", small.overhead_s), ("pipelined", small.busy_overhead_s)):
        shares = ", ".join(f"< {100 * x:g} % above {1000 * cost / x:.0f} ms" for x in SHARES)
        print(f"Dask's overhead per chunk {how} ({1000 * cost:.2f} ms) of its engine time: ")
        print(f"  {shares}")
    fine = figures["floorplan"]["dask"]
    busy = fine.engine_s + fine.busy_overhead_s  # the pipeline keeps two chunks per worker out
    per_worker = FLOORPLAN_BELIEFS_PER_PLAN / busy
    print(
        f"on paper, floor-plan setting (one new table per {FLOORPLAN_BELIEFS_PER_PLAN} s plan, "
        f"{1000 * busy:.0f} ms of a worker each on Dask): ~{per_worker:.0f} robots per busy "
        "worker, " + ", ".join(f"{n} workers ~{n * per_worker:.0f}" for n in (1, 2, 4, 8))
    )
    return 0
