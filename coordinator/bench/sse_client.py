"""The load benchmark's ``/events`` readers (``--sse-clients N``), in a process of their own.

Like the REST client (``rest_client.py``) they run in a spawned process with an asyncio loop
and aiohttp, so that reading N streams does not load the belief publisher's interpreter.
Each client reads ``GET /events`` with the benchmark's bearer token and counts what it
gets: events by name, bytes, ids that do not follow the one before (gaps), ``resync``
events, and streams the server ended (drops: it reconnects at once with ``Last-Event-ID``).

Lag: the benchmark sends robot ``r{i}``'s belief ``seq`` at ``t0 + (seq·N + i)·interval``
(its schedule, given by :meth:`SseClients.schedule`); a ``robot`` event of change ``belief``
carrying that seq is received ``lag`` seconds after it.  That is the staleness of what a
console shows: bus, ingest, the per-robot bound (``VOA_EVENTS_ROBOT_HZ``: a belief may be
held until its robot's interval has passed), the coalesced wake-up and the socket.
Every reader measures it on the beliefs of robots ``r0`` … ``r9`` only, and counts the rest
with regular-expression scans of whole chunks: parsing every frame of fifty streams in Python
took a third of a core of the two being measured.
They run at nice 10: they stand for consoles elsewhere, and take what CPU the fleet leaves.
"""

from __future__ import annotations

import asyncio
import multiprocessing
import os
import re
import time
from collections import Counter
from multiprocessing.connection import Connection
from typing import Any

import numpy as np
import orjson

#: The readers' process runs at this nice value (its CPU is the leftover of the machine's).
READERS_NICE = 10

# Each a literal newline first (a block is scanned with one in front): re then finds the
# literal by a fast scan, where a ``^`` under re.M tried every position (~10× slower).
_EVENT = re.compile(rb"\nevent: (\w+)")
_ID = re.compile(rb"\nid: ([0-9a-f]+)-([0-9]+)")
#: The robots whose belief events give the lag: r0 … r9 (every reader measures them, so the
#: figure covers the fifty clients' wake-up order without parsing every event's JSON).
#: It reads the compact JSON the service writes, ``robot_id`` first (docs/events.md).
_SAMPLED_BELIEF = re.compile(rb'\nevent: robot\ndata: (\{"robot_id":"r[0-9]",[^\n]*)')


class SseClients:
    """``with SseClients(url, token, n) as sse:`` starts the process and waits until each of
    the ``n`` clients has its ``hello``."""

    def __init__(self, url: str, token: str | None, n: int, ready_timeout: float = 60.0) -> None:
        self.url, self.token, self.n = url, token, n
        self.ready_timeout = ready_timeout
        self._conn: Connection | None = None
        self._proc: Any = None

    def __enter__(self) -> SseClients:
        ctx = multiprocessing.get_context("spawn")
        here, there = ctx.Pipe()
        self._proc = ctx.Process(
            target=_serve, args=(there, self.url, self.token, self.n), daemon=True
        )
        self._proc.start()
        there.close()
        self._conn = here
        if not here.poll(self.ready_timeout) or here.recv() != "ready":
            self.__exit__()
            raise RuntimeError(f"the {self.n} event stream clients did not connect")
        return self

    def __exit__(self, *exc: object) -> None:
        try:
            assert self._conn is not None
            self._conn.send(("stop",))
        except (OSError, AssertionError):
            pass
        self._proc.join(10)
        if self._proc.is_alive():
            self._proc.kill()

    @property
    def pid(self) -> int:
        return int(self._proc.pid)

    def schedule(self, t0: float, robots: int, interval: float) -> None:
        """Belief ``seq`` of robot ``r{i}`` is sent at ``t0 + (seq·robots + i)·interval``
        (``time.perf_counter()``: CLOCK_MONOTONIC, the same in every process on Linux)."""
        assert self._conn is not None
        self._conn.send(("schedule", t0, robots, interval))

    def results(self) -> dict[str, Any]:
        """Stop reading; per client its counts, and the lags (s) of every belief event."""
        assert self._conn is not None
        self._conn.send(("results",))
        return dict(self._conn.recv())


def _serve(conn: Connection, url: str, token: str | None, n: int) -> None:
    # The readers stand for consoles on other machines: on the machine being measured they
    # take the CPU the fleet leaves, rather than preempt the coordinator at every wake-up.
    os.nice(READERS_NICE)
    asyncio.run(_main(conn, url, token, n))


class Reader:
    """What one client has received."""

    def __init__(self) -> None:
        self.events: Counter[bytes] = Counter()
        self.bytes = 0
        self.gaps = 0
        self.drops = 0
        self.errors = 0
        self.last_id: str | None = None
        self.hello = asyncio.Event()

    @property
    def resyncs(self) -> int:
        return self.events[b"resync"]

    def figures(self) -> dict[str, Any]:
        return {
            "events": sum(n for e, n in self.events.items() if e != b"hello"),
            "by_event": {e.decode(): n for e, n in self.events.items()},
            "bytes": self.bytes,
            "gaps": self.gaps,
            "resyncs": self.resyncs,
            "drops": self.drops,
            "errors": self.errors,
        }


def count_frames(
    c: Reader, block: bytes, t_recv: float, sched: list[float], lags: list[float]
) -> None:
    """Count the whole frames in ``block`` into ``c`` (C regex scans: fifty readers of a
    busy fleet must not take a core of the machine being measured); once the schedule
    ``sched`` is known, append the sampled robots' belief lags (s) to ``lags``."""
    block = b"\n" + block
    c.events.update(_EVENT.findall(block))
    if c.events[b"hello"] and not c.hello.is_set():
        c.hello.set()
    ids = _ID.findall(block)
    if ids:
        boots = {b for b, _ in ids}
        nums = np.array([int(n) for _, n in ids], dtype=np.int64)
        if c.last_id is not None:
            boot, _, num = c.last_id.rpartition("-")
            if boots == {boot.encode()} and nums[0] != int(num) + 1:
                c.gaps += 1
        if len(boots) == 1:
            c.gaps += int(np.count_nonzero(np.diff(nums) != 1))
        c.last_id = f"{ids[-1][0].decode()}-{ids[-1][1].decode()}"
    if sched:
        t0, robots, interval = sched
        for data in _SAMPLED_BELIEF.findall(block):
            doc = orjson.loads(data)
            belief = doc.get("belief")
            if doc.get("change") == "belief" and belief:
                i = int(str(doc["robot_id"]).lstrip("r"))
                lags.append(t_recv - (t0 + (belief["seq"] * robots + i) * interval))


async def _main(conn: Connection, url: str, token: str | None, n: int) -> None:
    import aiohttp

    loop = asyncio.get_running_loop()
    inbox: asyncio.Queue[tuple[Any, ...]] = asyncio.Queue()
    loop.add_reader(conn.fileno(), lambda: inbox.put_nowait(conn.recv()))
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    clients = [Reader() for _ in range(n)]
    lags: list[float] = []
    sched: list[float] = []  # t0, robots, interval once known
    stopping = asyncio.Event()

    async def run(http: aiohttp.ClientSession, c: Reader) -> None:
        timeout = aiohttp.ClientTimeout(total=None, sock_connect=10, sock_read=60)
        while not stopping.is_set():
            h = dict(headers)
            if c.last_id is not None:
                h["Last-Event-ID"] = c.last_id
            try:
                async with http.get("/events", headers=h, timeout=timeout) as r:
                    if r.status != 200:
                        c.errors += 1
                        await asyncio.sleep(1.0)
                        continue
                    buf = b""
                    async for data in r.content.iter_any():
                        t_recv = time.perf_counter()
                        c.bytes += len(data)
                        buf += data
                        whole, sep, buf = buf.rpartition(b"\n\n")
                        if sep:
                            count_frames(c, whole + sep, t_recv, sched, lags)
                if not stopping.is_set():
                    c.drops += 1  # the server ended the stream: reconnect and resume
            except (TimeoutError, aiohttp.ClientError):
                if not stopping.is_set():
                    c.errors += 1
                    await asyncio.sleep(0.5)

    connector = aiohttp.TCPConnector(limit=0)
    async with aiohttp.ClientSession(url, connector=connector) as http:
        tasks = [asyncio.create_task(run(http, c)) for c in clients]
        try:
            async with asyncio.timeout(60):
                await asyncio.gather(*(c.hello.wait() for c in clients))
            conn.send("ready")
        except TimeoutError:
            conn.send("not ready")
        while True:
            msg = await inbox.get()
            if msg[0] == "schedule":
                sched[:] = msg[1:]
            elif msg[0] in ("results", "stop"):
                stopping.set()
                for t in tasks:
                    t.cancel()
                await asyncio.gather(*tasks, return_exceptions=True)
                if msg[0] == "results":
                    conn.send({"clients": [c.figures() for c in clients], "lags": lags})
                break
    loop.remove_reader(conn.fileno())
