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
"""

from __future__ import annotations

import asyncio
import multiprocessing
import time
from collections import Counter
from multiprocessing.connection import Connection
from typing import Any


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
    asyncio.run(_main(conn, url, token, n))


class _Client:
    def __init__(self) -> None:
        self.events: Counter[str] = Counter()
        self.bytes = 0
        self.gaps = 0
        self.resyncs = 0
        self.drops = 0
        self.errors = 0
        self.last_id: str | None = None
        self.hello = asyncio.Event()

    def figures(self) -> dict[str, Any]:
        return {
            "events": sum(n for e, n in self.events.items() if e != "hello"),
            "by_event": dict(self.events),
            "bytes": self.bytes,
            "gaps": self.gaps,
            "resyncs": self.resyncs,
            "drops": self.drops,
            "errors": self.errors,
        }


async def _main(conn: Connection, url: str, token: str | None, n: int) -> None:
    import aiohttp
    import orjson

    loop = asyncio.get_running_loop()
    inbox: asyncio.Queue[tuple[Any, ...]] = asyncio.Queue()
    loop.add_reader(conn.fileno(), lambda: inbox.put_nowait(conn.recv()))
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    clients = [_Client() for _ in range(n)]
    lags: list[float] = []
    sched: list[float] = []  # t0, robots, interval once known
    stopping = asyncio.Event()

    def frame(c: _Client, raw: bytes, t_recv: float) -> None:
        fields: dict[bytes, bytes] = {}
        for line in raw.split(b"\n"):
            if line and not line.startswith(b":"):
                name, _, value = line.partition(b": ")
                fields[name] = value
        event = fields.get(b"event", b"").decode()
        if not event:
            return
        c.events[event] += 1
        if event == "hello":
            c.hello.set()
        elif event == "resync":
            c.resyncs += 1
        eid = fields.get(b"id")
        if eid is not None:
            text = eid.decode()
            if c.last_id is not None:
                boot, _, num = c.last_id.rpartition("-")
                new_boot, _, new_num = text.rpartition("-")
                if boot == new_boot and int(new_num) != int(num) + 1:
                    c.gaps += 1
            c.last_id = text
        if event == "robot" and sched:
            doc = orjson.loads(fields[b"data"])
            belief = doc.get("belief")
            if doc.get("change") == "belief" and belief:
                t0, robots, interval = sched
                i = int(str(doc["robot_id"]).lstrip("r"))
                lags.append(t_recv - (t0 + (belief["seq"] * robots + i) * interval))

    async def run(http: aiohttp.ClientSession, c: _Client) -> None:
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
                        *frames, buf = buf.split(b"\n\n")
                        for raw in frames:
                            frame(c, raw, t_recv)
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
