"""The load benchmark's HTTP client, in a process of its own.

A load generator that shares an interpreter with the belief publisher measures itself: at
200 requests per second httpx's pool alone kept a core busy, requests left late, and the
"latency" was the client's own queue.  Here one spawned process runs an asyncio loop with
aiohttp and takes commands over a pipe:

- ``load(path, rps, seconds)``: open-loop requests (each leaves on schedule whatever the
  answers do, and its latency counts from the scheduled time);
- ``probe(rid, seq, t_sent)``: poll ``/robots/{rid}/voa`` until it shows belief ``seq``
  (skipped, and counted, while a probe of that robot is still out);
  ``t_sent`` is the publisher's ``time.perf_counter()`` (CLOCK_MONOTONIC, the same clock
  in every process on Linux).
"""

from __future__ import annotations

import asyncio
import multiprocessing
import threading
import time
from multiprocessing.connection import Connection
from typing import Any

#: Poll period of a probe for its first ``PROBE_FAST_S``, then ``PROBE_SLOW_POLL_S``, and how
#: long it waits for its belief to show.  A robot has one probe out at a time: a robot with
#: no VOA yet (the fleet's start-up) would otherwise have five out, each polling at 200 Hz —
#: thousands of requests a second from the benchmark itself, on the service it measures.
PROBE_POLL_S = 0.005
PROBE_FAST_S = 0.25
PROBE_SLOW_POLL_S = 0.05
PROBE_TIMEOUT_S = 5.0


class RestLoad:
    """``with RestLoad(url, token) as rest:`` starts the client process, which sends ``token``
    as its bearer token on every request; all methods are thread-safe."""

    def __init__(self, url: str, token: str | None = None) -> None:
        self.url = url
        self.token = token
        self._conn: Connection | None = None
        self._proc: Any = None
        self._lock = threading.Lock()

    def __enter__(self) -> RestLoad:
        ctx = multiprocessing.get_context("spawn")
        here, there = ctx.Pipe()
        self._proc = ctx.Process(target=_serve, args=(there, self.url, self.token), daemon=True)
        self._proc.start()
        there.close()
        self._conn = here
        if self._call(("ping",)) != "pong":
            raise RuntimeError("the REST load process did not start")
        return self

    def __exit__(self, *exc: object) -> None:
        try:
            self._send(("stop",))
        except OSError:
            pass
        self._proc.join(10)
        if self._proc.is_alive():
            self._proc.kill()

    @property
    def pid(self) -> int:
        return int(self._proc.pid)

    def _send(self, msg: tuple[Any, ...]) -> None:
        assert self._conn is not None
        with self._lock:
            self._conn.send(msg)

    def _call(self, msg: tuple[Any, ...]) -> Any:
        assert self._conn is not None
        self._send(msg)
        return self._conn.recv()

    def load(self, path: str, rps: float, seconds: float) -> tuple[list[float], int]:
        """Latencies (s, from each request's scheduled time) and the number of failures."""
        lat, bad = self._call(("load", path, rps, seconds))
        return list(lat), int(bad)

    def probe(self, rid: str, seq: int, t_sent: float) -> None:
        self._send(("probe", rid, seq, t_sent))

    def probes(self, timeout: float) -> tuple[list[float], int, int]:
        """Wait for the probes in flight; their latencies (s), how many timed out, and how
        many were skipped (their robot's previous probe still out)."""
        lat, missed, skipped = self._call(("probes", timeout))
        return list(lat), int(missed), int(skipped)


def _serve(conn: Connection, url: str, token: str | None) -> None:
    asyncio.run(_main(conn, url, token))


async def _main(conn: Connection, url: str, token: str | None) -> None:
    import aiohttp

    loop = asyncio.get_running_loop()
    inbox: asyncio.Queue[tuple[Any, ...]] = asyncio.Queue()
    loop.add_reader(conn.fileno(), lambda: inbox.put_nowait(conn.recv()))
    probe_lat: list[float] = []
    missed = [0]
    skipped = [0]
    probes: set[asyncio.Task[None]] = set()
    probing: set[str] = set()  # robots with a probe out
    loads: set[asyncio.Task[None]] = set()
    connector = aiohttp.TCPConnector(limit=64)
    timeout = aiohttp.ClientTimeout(total=10)
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    async with aiohttp.ClientSession(
        url, connector=connector, timeout=timeout, headers=headers
    ) as http:

        async def one(path: str, t_sched: float, out: list[float], bad: list[int]) -> None:
            try:
                async with http.get(path) as r:
                    await r.read()
                    if r.status != 200:
                        bad.append(r.status)
                        return
            except (TimeoutError, aiohttp.ClientError):
                bad.append(0)
                return
            out.append(time.perf_counter() - t_sched)

        async def load(path: str, rps: float, seconds: float) -> tuple[list[float], int]:
            out: list[float] = []
            bad: list[int] = []
            tasks = []
            t0 = time.perf_counter()
            for j in range(max(1, int(rps * seconds))):
                t_sched = t0 + j / rps
                delay = t_sched - time.perf_counter()
                if delay > 0:
                    await asyncio.sleep(delay)
                tasks.append(asyncio.create_task(one(path, t_sched, out, bad)))
            await asyncio.gather(*tasks)
            return out, len(bad)

        async def watch(rid: str, seq: int, t_sent: float) -> None:
            try:
                while (age := time.perf_counter() - t_sent) < PROBE_TIMEOUT_S:
                    try:
                        async with http.get(f"/robots/{rid}/voa") as r:
                            belief = (await r.json()).get("belief") or {}
                        if int(belief.get("seq", -1)) >= seq:
                            probe_lat.append(time.perf_counter() - t_sent)
                            return
                    except (TimeoutError, aiohttp.ClientError, ValueError):
                        pass
                    await asyncio.sleep(PROBE_POLL_S if age < PROBE_FAST_S else PROBE_SLOW_POLL_S)
                missed[0] += 1
            finally:
                probing.discard(rid)

        while True:
            msg = await inbox.get()
            if msg[0] == "stop":
                break
            if msg[0] == "ping":
                conn.send("pong")
            elif msg[0] == "probe":
                if msg[1] in probing:
                    skipped[0] += 1
                    continue
                probing.add(msg[1])
                task = asyncio.create_task(watch(*msg[1:]))
                probes.add(task)
                task.add_done_callback(probes.discard)
            elif msg[0] == "load":
                # Commands keep arriving (probes) while a load runs: run it as a task.
                async def reply_load(args: tuple[Any, ...]) -> None:
                    conn.send(await load(*args))

                task = asyncio.create_task(reply_load(msg[1:]))
                loads.add(task)
                task.add_done_callback(loads.discard)
            elif msg[0] == "probes":
                if probes:
                    await asyncio.wait(set(probes), timeout=msg[1])
                conn.send((probe_lat, missed[0] + len(probes), skipped[0]))
    loop.remove_reader(conn.fileno())
