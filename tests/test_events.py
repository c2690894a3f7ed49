"""The live event stream: the hub (ids, ring, resume and resync, rate bounds, threads), GET
/events served by uvicorn in this process (hello, resume, resync, keep-alive, slow clients
dropped while publishing goes on), and a real coordinator whose stream a client reads,
leaves and resumes without a gap."""

from __future__ import annotations

import asyncio
import json
import socket
import threading
import time
import types
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import uvicorn
from fastapi import FastAPI
from processes import Fleet, fake_robot, free_port, metrics, wait_for
from pydantic import BaseModel, Field

from coordinator.api.events import EventStream, StreamLimits, router
from coordinator.service.core import Service
from coordinator.service.event_feed import EventTicker
from coordinator.service.events import Behind, EventHub, Start
from coordinator.service.store import Store
from coordinator.settings import CoordinatorSettings
from robots.model.costmap import CostMap

# --- SSE parsing -----------------------------------------------------------------------------


@dataclass
class Sse:
    event: str
    data: Any
    id: str | None = None


def parse(text: str) -> tuple[list[Sse], list[str]]:
    """Events and comment lines of a complete SSE text (frames end with a blank line)."""
    events, comments = [], []
    for frame in text.split("\n\n"):
        fields: dict[str, str] = {}
        for line in frame.split("\n"):
            if line.startswith(":"):
                comments.append(line[1:].strip())
            elif line:
                name, _, value = line.partition(": ")
                assert name not in fields, f"field {name} twice in {frame!r}"
                fields[name] = value
        if fields:
            events.append(Sse(fields["event"], json.loads(fields["data"]), fields.get("id")))
    return events, comments


def numbers(events: list[Sse]) -> list[int]:
    return [int(e.id.rsplit("-", 1)[1]) for e in events if e.id is not None]


# --- the hub ---------------------------------------------------------------------------------


def test_ids_are_boot_and_sequence_and_each_event_is_one_sse_frame() -> None:
    hub = EventHub(100)
    assert len(hub.boot) == 8 and int(hub.boot, 16) >= 0 and EventHub().boot != hub.boot
    hub.publish("robot", {"robot_id": "a1", "mean": np.array([1.5, 2.0]), "n": np.int64(3)})
    hub.publish("decision", {"id": "d-1"})

    class Model(BaseModel):
        schema_: str = Field("s/1", alias="schema")

    hub.publish("voa", Model())
    last, chunk = hub.read(0)
    events, comments = parse(chunk.decode())
    assert last == 3 and not comments
    assert [e.id for e in events] == [f"{hub.boot}-{n}" for n in (1, 2, 3)]
    assert [e.event for e in events] == ["robot", "decision", "voa"]
    assert events[0].data == {"robot_id": "a1", "mean": [1.5, 2.0], "n": 3}
    assert events[2].data == {"schema": "s/1"}  # models by alias, as the REST API answers
    assert hub.figures() == (0, 0, {"robot": 1, "decision": 1, "voa": 1})
    assert (
        hub.read(3) == (3, b"")
        and hub.read(1)[1] == chunk[chunk.index(b"id: " + hub.boot.encode() + b"-2") :]
    )


def test_a_payload_that_is_not_json_is_logged_not_raised(caplog: pytest.LogCaptureFixture) -> None:
    hub = EventHub(10)
    hub.publish("robot", {"x": object()})
    hub.publish_keyed("k", "robot", lambda: 1 / 0, 1.0)  # type: ignore[arg-type,return-value]
    assert hub.last_n == 0 and "not published" in caplog.text


def test_the_ring_keeps_the_newest_events_and_resumes_from_them_without_gaps() -> None:
    hub = EventHub(5, boot="ab12")
    for i in range(12):
        hub.publish("robot", {"i": i})
    # The ring holds 8..12: a client that had 7 (or later) resumes, one that had 6 cannot.
    for had in (7, 9, 12):
        start = hub.start(f"ab12-{had}")
        assert start == Start(had, "ab12-12", None)
        _, chunk = hub.read(start.cursor)
        events, _ = parse(chunk.decode())
        assert numbers(events) == list(range(had + 1, 13))
        assert [e.data["i"] for e in events] == list(range(had, 12))
    assert hub.start("ab12-6") == Start(12, "ab12-12", "too_old")
    with pytest.raises(Behind) as behind:
        hub.read(6)
    assert behind.value.reason == "too_old"


def test_resync_for_other_boot_malformed_and_unknown_ids() -> None:
    hub = EventHub(100, boot="ab12")
    for i in range(3):
        hub.publish("robot", {"i": i})
    assert hub.start(None) == Start(3, "ab12-3", None)  # a new client: live from now
    assert hub.start("cd34-2").resync == "restarted"
    for bad in ("", "ab12", "ab12-", "ab12-x", "-3", "ab12-3-4", "ab12-99", "x" * 500, "AB 12-1"):
        assert hub.start(bad) == Start(3, "ab12-3", "malformed"), bad
    assert hub.start(" ab12-2 ") == Start(2, "ab12-3", None)
    assert EventHub(10, boot="ab12").start("ab12-0") == Start(0, None, None)


def test_a_client_too_far_behind_in_bytes_is_refused() -> None:
    hub = EventHub(1000)
    for i in range(100):
        hub.publish("robot", {"pad": "x" * 1000, "i": i})
    assert len(hub.read(90, max_bytes=20_000)[1]) < 20_000
    with pytest.raises(Behind) as behind:
        hub.read(10, max_bytes=20_000)
    assert behind.value.reason == "too_big"


def test_keyed_publishing_is_bounded_per_key_and_always_ends_on_the_latest() -> None:
    now = [100.0]
    hub = EventHub(100, clock=lambda: now[0])
    built: list[int] = []

    def make(i: int) -> Any:
        def build() -> dict[str, int]:
            built.append(i)
            return {"i": i}

        return build

    hub.publish_keyed("a", "robot", make(1), 1.0)  # first: at once
    now[0] += 0.3
    hub.publish_keyed("a", "robot", make(2), 1.0)  # held
    hub.publish_keyed("b", "robot", make(10), 1.0)  # another key: at once
    now[0] += 0.3
    hub.publish_keyed("a", "robot", make(3), 1.0)  # replaces 2, never built
    assert hub.flush_due() == 0 and built == [1, 10]
    now[0] += 0.5  # 1.1 s after the first
    assert hub.flush_due() == 1 and built == [1, 10, 3]
    hub.publish_keyed("a", "robot", make(4), 1.0)  # held again (3 went out just now)
    hub.publish_keyed("a", "robot", make(5), 1.0, now=True)  # e.g. going offline: at once
    now[0] += 5
    assert hub.flush_due() == 0  # 4 was superseded by 5
    # An event at once does not move the bound's phase: the next value 1 s after the
    # previous bounded one goes out at once, not 1 s after the immediate one.
    now[0] = 200.0
    hub.publish_keyed("c", "robot", make(20), 1.0)
    now[0] = 200.5
    hub.publish_keyed("c", "robot", make(21), 1.0, now=True)
    now[0] = 201.0
    hub.publish_keyed("c", "robot", make(22), 1.0)
    events, _ = parse(hub.read(0)[1].decode())
    assert [e.data["i"] for e in events] == [1, 10, 3, 5, 20, 21, 22]
    assert built == [1, 10, 3, 5, 20, 21, 22]


def test_publishing_from_many_threads_gives_every_event_once_in_order() -> None:
    hub = EventHub(100_000)
    threads, per = 8, 2000
    seen: list[int] = []
    done = threading.Event()

    def reader() -> None:  # reads the ring while it is written
        cursor = 0
        while not done.is_set() or cursor < threads * per:
            cursor_before = cursor
            cursor, chunk = hub.read(cursor)
            got = numbers(parse(chunk.decode())[0])
            assert got == list(range(cursor_before + 1, cursor + 1))
            seen.extend(got)

    def writer(t: int) -> None:
        for i in range(per):
            hub.publish("robot", {"t": t, "i": i})

    r = threading.Thread(target=reader)
    r.start()
    ws = [threading.Thread(target=writer, args=(t,)) for t in range(threads)]
    for w in ws:
        w.start()
    for w in ws:
        w.join()
    done.set()
    r.join(30)
    assert seen == list(range(1, threads * per + 1))
    events, _ = parse(hub.read(0)[1].decode())
    for t in range(threads):  # each thread's events in the order it published them
        assert [e.data["i"] for e in events if e.data["t"] == t] == list(range(per))
    assert hub.figures()[2] == {"robot": threads * per}


def test_readers_are_woken_coalesced_not_per_event() -> None:
    """2000 events from a thread over ~1 s reach a reader in far fewer wake-ups than events,
    and a wake-up comes within a bounded time of an event."""

    async def main() -> tuple[int, list[int], float]:
        hub = EventHub(10_000, wake_interval_s=0.05)
        hub.attach()
        done = threading.Event()

        def writer() -> None:
            for i in range(2000):
                hub.publish("robot", {"i": i})
                if i % 20 == 0:
                    time.sleep(0.01)
            done.set()

        cursor, got, wakeups = 0, [], 0
        threading.Thread(target=writer).start()
        while not (done.is_set() and cursor == 2000):
            await hub.wait(cursor, 2.0)
            wakeups += 1
            cursor, chunk = hub.read(cursor)
            got += numbers(parse(chunk.decode())[0])
        # Alone now: one event, woken within the interval (plus scheduling slack).
        t = time.perf_counter()
        threading.Thread(target=hub.publish, args=("robot", {"last": 1})).start()
        await hub.wait(cursor, 5.0)
        latency = time.perf_counter() - t
        hub.detach()
        return wakeups, got, latency

    wakeups, got, latency = asyncio.run(main())
    assert got == list(range(1, 2001))
    assert wakeups < 100, wakeups  # ~1 s / 50 ms ≈ 20, never one per event
    assert latency < 1.0, latency


def test_the_services_hub_takes_its_ring_and_wake_interval_from_the_settings() -> None:
    settings = CoordinatorSettings(events_ring=123, events_wake_s=0.2)
    with Store(":memory:") as store:
        hub = Service(settings, store, CostMap(np.zeros((4, 4)))).shared.events
    assert hub.ring_size == 123 and hub.wake_interval_s == 0.2
    with pytest.raises(ValueError):
        CoordinatorSettings(events_wake_s=0)


def test_the_ticker_sends_the_drone_on_change_and_held_values_when_due() -> None:
    hub = EventHub(100)
    state = {"link": True, "mode": "GUIDED", "position": {"x": 1.0, "y": 2.0, "alt": 10.0}}
    flies = [True]
    shared: Any = types.SimpleNamespace(
        events=hub,
        dispatcher=types.SimpleNamespace(has_drone=True, status=lambda: dict(state)),
        flies_a_drone=lambda: flies[0],
    )
    ticker = EventTicker(shared, tick_s=0.02)
    ticker.drone()
    ticker.drone()  # unchanged: not sent again
    state["mode"] = "RTL"
    ticker.drone()
    flies[0] = False  # no drone attached: nothing
    state["mode"] = "LAND"
    ticker.drone()
    assert [(e.event, e.data["mode"]) for e in parse(hub.read(0)[1].decode())[0]] == [
        ("drone", "GUIDED"),
        ("drone", "RTL"),
    ]
    cursor = hub.last_n
    hub.publish_keyed("r1", "robot", lambda: {"seq": 1}, 0.2)
    hub.publish_keyed("r1", "robot", lambda: {"seq": 2}, 0.2)  # held 0.2 s
    ticker.start()
    try:
        wait_for(lambda: hub.last_n == cursor + 2, 5, "the held value")
    finally:
        ticker.stop()
    assert [e.data for e in parse(hub.read(cursor)[1].decode())[0]] == [{"seq": 1}, {"seq": 2}]


# --- GET /events in this process -------------------------------------------------------------


@dataclass
class Served:
    url: str
    hub: EventHub
    app: FastAPI


@contextmanager
def served(hub: EventHub, limits: StreamLimits) -> Iterator[Served]:
    """The events router alone (no auth: create_app adds it) under uvicorn on a thread."""
    app = FastAPI()
    app.include_router(router)
    app.state.service = types.SimpleNamespace(shared=types.SimpleNamespace(events=hub))
    app.state.event_limits = limits
    port = free_port()
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="error"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    wait_for(lambda: server.started, 10, "uvicorn")
    try:
        yield Served(f"http://127.0.0.1:{port}", hub, app)
    finally:
        server.should_exit = True
        thread.join(10)


@dataclass
class Reader:
    """A thread reading one /events stream over a plain socket (so that stopping is simply
    closing it) into ``text``, the body with its chunked framing taken off."""

    url: str
    headers: dict[str, str] = field(default_factory=dict)
    params: dict[str, str] = field(default_factory=dict)
    text: str = ""
    status: int | None = None
    ended: bool = False
    stop: threading.Event = field(default_factory=threading.Event)

    def __post_init__(self) -> None:
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        u = httpx.URL(self.url)
        target = httpx.URL(self.url + "/events", params=self.params).raw_path.decode()
        head = f"GET {target} HTTP/1.1\r\nHost: {u.host}\r\n"
        head += "".join(f"{k}: {v}\r\n" for k, v in self.headers.items())
        with socket.create_connection((u.host, u.port or 80), timeout=5) as sock:
            sock.sendall((head + "\r\n").encode())
            sock.settimeout(0.1)
            buf = b""
            while not self.stop.is_set():
                try:
                    data = sock.recv(65536)
                except TimeoutError:
                    continue
                if not data:
                    break
                buf += data
                if self.status is None:
                    if b"\r\n\r\n" not in buf:
                        continue
                    status_headers, buf = buf.split(b"\r\n\r\n", 1)
                    self.status = int(status_headers.split()[1])
                buf, done = self._chunks(buf)
                if done:
                    break
        self.ended = True

    def _chunks(self, buf: bytes) -> tuple[bytes, bool]:
        """Take the complete chunks off ``buf`` into ``text``; True at the last chunk."""
        while b"\r\n" in buf:
            size_line, rest = buf.split(b"\r\n", 1)
            size = int(size_line, 16)
            if size == 0:
                return b"", True
            if len(rest) < size + 2:
                break
            self.text += rest[:size].decode()
            buf = rest[size + 2 :]
        return buf, False

    def events(self) -> list[Sse]:
        return parse(self.text[: self.text.rfind("\n\n") + 2])[0]

    def comments(self) -> list[str]:
        return parse(self.text[: self.text.rfind("\n\n") + 2])[1]

    def close(self) -> None:
        self.stop.set()
        self.thread.join(10)


def test_stream_says_hello_then_sends_live_events() -> None:
    hub = EventHub(100, boot="ab12")
    hub.publish("robot", {"i": 0})
    with served(hub, StreamLimits(keepalive_s=0.3)) as s:
        r = Reader(s.url)
        wait_for(lambda: r.events(), 5, "hello")
        wait_for(lambda: hub.clients == 1, 5, "the client counted")
        for i in range(1, 4):
            hub.publish("decision", {"i": i})
        wait_for(lambda: len(r.events()) == 4, 5, "three events")
        hello, *live = r.events()
        assert r.status == 200 and hello == Sse(
            "hello", {"boot": "ab12", "last_id": "ab12-1", "ring_size": 100}
        )
        assert [(e.id, e.event, e.data) for e in live] == [
            (f"ab12-{i + 1}", "decision", {"i": i}) for i in range(1, 4)
        ]
        wait_for(lambda: "keep-alive" in r.comments(), 5, "a keep-alive comment")
        r.close()
        wait_for(lambda: hub.clients == 0, 5, "the client gone")
        assert hub.dropped == 0


def test_last_event_id_resumes_from_the_ring_header_or_query() -> None:
    hub = EventHub(100, boot="ab12")
    for i in range(10):
        hub.publish("robot", {"i": i})
    with served(hub, StreamLimits()) as s:
        by_header = Reader(s.url, headers={"Last-Event-ID": "ab12-3"})
        by_query = Reader(s.url, params={"last_event_id": "ab12-7"})
        both = Reader(
            s.url, headers={"Last-Event-ID": "ab12-8"}, params={"last_event_id": "ab12-1"}
        )
        for r, had in ((by_header, 3), (by_query, 7), (both, 8)):
            wait_for(lambda r=r, had=had: len(r.events()) == 1 + 10 - had, 5, "the missed events")
        hub.publish("robot", {"i": 10})
        for r, had in ((by_header, 3), (by_query, 7), (both, 8)):
            wait_for(lambda r=r: r.events()[-1].data == {"i": 10}, 5, "the live event")
            hello, *rest = r.events()
            assert hello.event == "hello" and hello.data["last_id"] == "ab12-10"
            assert numbers(rest) == list(range(had + 1, 12)), had
            r.close()


@pytest.mark.parametrize(
    ("given", "reason"),
    [
        ("cd34-5", "restarted"),
        ("ab12-2", "too_old"),
        ("garbage", "malformed"),
        ("ab12-50", "malformed"),
    ],
)
def test_a_client_that_cannot_resume_is_told_to_resync(given: str, reason: str) -> None:
    hub = EventHub(5, boot="ab12")
    for i in range(10):
        hub.publish("robot", {"i": i})
    with served(hub, StreamLimits()) as s:
        r = Reader(s.url, headers={"Last-Event-ID": given})
        wait_for(lambda: len(r.events()) == 2, 5, "hello and resync")
        hub.publish("robot", {"i": 10})
        wait_for(lambda: len(r.events()) == 3, 5, "the live event")
        hello, resync, live = r.events()
        assert hello.event == "hello" and hello.id is None and resync.id is None
        assert resync == Sse("resync", {"reason": reason})
        assert live.id == "ab12-11"  # live from now: nothing of the old ring replayed
        r.close()


def test_a_client_that_stops_reading_is_dropped_and_publishing_never_waits() -> None:
    """A client that connects and never reads: the server's socket buffers fill, one write
    blocks, and after ``write_timeout_s`` it is dropped.  Meanwhile a reading client gets
    every event and no publish takes long."""
    hub = EventHub(100_000)
    with served(hub, StreamLimits(write_timeout_s=1.0, keepalive_s=0.5)) as s:
        port = int(s.url.rsplit(":", 1)[1])
        stuck = socket.socket()
        stuck.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        stuck.connect(("127.0.0.1", port))
        stuck.sendall(b"GET /events HTTP/1.1\r\nHost: x\r\n\r\n")
        reader = Reader(s.url)
        wait_for(lambda: hub.clients == 2, 5, "both clients")
        pad = "x" * 2000
        times = []
        deadline = time.monotonic() + 20
        i = 0
        while hub.dropped == 0:
            assert time.monotonic() < deadline, "the stuck client was never dropped"
            t = time.perf_counter()
            hub.publish("robot", {"i": i, "pad": pad})
            times.append(time.perf_counter() - t)
            i += 1
            if i % 50 == 0:
                time.sleep(0.005)  # ~10k events/s, 20 MB/s: far more than a socket buffers
        assert hub.clients == 1
        hub.publish("robot", {"i": "last"})
        wait_for(lambda: reader.events()[-1].data["i"] == "last", 10, "the reader's last event")
        assert numbers(reader.events()) == list(range(1, i + 2))  # all, in order
        times.sort()
        median, p99, worst = times[len(times) // 2], times[int(0.99 * len(times))], times[-1]
        # Microseconds each; the bounds leave room for a loaded machine, far below the 1 s a
        # publish would take if it waited for the blocked client.
        assert median < 0.0005 and p99 < 0.01 and worst < 0.5, (median, p99, worst)
        reader.close()
        stuck.close()


def test_a_client_whose_events_left_the_ring_is_dropped_with_a_closing_comment() -> None:
    """The stream's own logic with an ASGI ``send`` that blocks (a client reading slowly, not
    stuck): by the time it can write again the ring has moved on, so it ends the response."""

    async def main() -> tuple[list[dict[str, Any]], EventHub]:
        hub = EventHub(10)
        stream = EventStream(hub, hub.start(None), StreamLimits(write_timeout_s=5), "test")
        sent: list[dict[str, Any]] = []
        gate = asyncio.Event()

        async def send(message: Any) -> None:
            if message.get("body"):
                await gate.wait()  # the first body write waits until the ring has wrapped
            sent.append(message)

        async def receive() -> Any:
            await asyncio.Event().wait()  # never disconnects

        task = asyncio.create_task(stream({"type": "http"}, receive, send))
        await asyncio.sleep(0.05)  # the hello's write is waiting now
        for i in range(30):
            hub.publish("robot", {"i": i})
        await asyncio.sleep(0.1)
        gate.set()
        await asyncio.wait_for(task, 5)
        return sent, hub

    sent, hub = asyncio.run(main())
    assert sent[0]["type"] == "http.response.start" and sent[0]["status"] == 200
    assert b"event: hello" in sent[1]["body"] and sent[1]["more_body"]
    assert sent[-1] == {
        "type": "http.response.body",
        "body": b": closed: fell off the event ring\n\n",
        "more_body": False,
    }
    assert hub.figures()[:2] == (0, 1)


def test_closing_the_hub_ends_every_stream() -> None:
    hub = EventHub(10)
    with served(hub, StreamLimits()) as s:
        readers = [Reader(s.url) for _ in range(3)]
        wait_for(lambda: hub.clients == 3, 5, "three clients")
        loop_done = threading.Event()

        async def close() -> None:
            hub.close()
            loop_done.set()

        asyncio.run_coroutine_threadsafe(close(), hub._loop)  # type: ignore[arg-type]
        wait_for(loop_done.is_set, 5, "close on the loop")
        for r in readers:
            wait_for(lambda r=r: r.ended, 5, "the stream to end")
            assert r.comments()[-1] == "closed: server stopping"
        assert hub.clients == 0 and hub.dropped == 0


# --- a real coordinator ----------------------------------------------------------------------


@pytest.mark.process
def test_a_running_coordinator_streams_robots_and_decisions_and_resumes_without_gaps(
    tmp_path: Path,
) -> None:
    fleet = Fleet(tmp_path, "test/events")
    with (
        fleet.router(),
        fleet.coordinator(
            tmp_path / "voa.db", VOA_MAX_CANDIDATES="4", VOA_EVENTS_ROBOT_HZ="20", VOA_WORKERS="0"
        ) as (proc, api),
        fleet.session() as bus,
    ):
        url, auth = api.url, api.headers
        assert httpx.get(f"{url}/events", timeout=5).status_code == 401
        bad = httpx.get(f"{url}/events", headers={"Authorization": "Bearer nope"}, timeout=5)
        assert bad.status_code == 401
        steady = Reader(url, headers=auth)  # stays for the whole test
        leaving = Reader(url, headers=auth)
        wait_for(lambda: steady.events() and leaving.events(), 10, "hello")

        def known(rid: str) -> bool:
            return any(e.event == "robot" and e.data["robot_id"] == rid for e in steady.events())

        fake_robot(bus, "a1", steps=3, known=lambda: known("a1"))
        fake_robot(bus, "b2", steps=2, known=lambda: known("b2"))
        wait_for(
            lambda: any(e.event == "decision" for e in leaving.events()), 30, "a decision event"
        )
        leaving.close()
        had = leaving.events()
        last = had[-1].id
        assert last is not None
        # While it is away: a new robot, its beliefs, scores.
        fake_robot(bus, "c3", steps=3, known=lambda: known("c3"))
        wait_for(
            lambda: any(e.event == "voa" and e.data["robot_id"] == "c3" for e in steady.events()),
            30,
            "c3's scores",
        )
        back = Reader(url, headers={**auth, "Last-Event-ID": last})
        wait_for(lambda: len(back.events()) > 1, 10, "the missed events")
        time.sleep(1.0)
        figures = metrics(api)
        back.close()
        steady.close()
        assert figures["voa_event_clients"] == 2 and figures["voa_event_clients_dropped_total"] == 0
        assert figures['voa_events_published_total{event="robot"}'] >= 6
        assert figures['voa_events_published_total{event="decision"}'] >= 1

        hello, *resumed = back.events()
        assert hello.event == "hello" and not any(e.event == "resync" for e in resumed)
        boot = hello.data["boot"]
        assert last.startswith(boot + "-")
        n_last = int(last.rsplit("-", 1)[1])
        assert numbers(resumed) == list(range(n_last + 1, n_last + 1 + len(resumed)))
        # The same events as the client that never left, after the one it last had.
        steady_after = [e for e in steady.events() if e.id and int(e.id.rsplit("-", 1)[1]) > n_last]
        assert resumed == steady_after[: len(resumed)]
        assert numbers(had[1:]) == list(range(numbers(had[1:])[0], n_last + 1))

        robots = [e.data for e in steady.events() if e.event == "robot"]
        a1 = [r for r in robots if r["robot_id"] == "a1"]
        assert {r["change"] for r in a1} >= {"online", "plan", "belief"}
        belief = next(r for r in a1 if r["change"] == "belief")
        assert belief["plan_id"] == "p1" and belief["online"]
        assert set(belief["belief"]) >= {"mean", "cov", "seq", "step", "plan_id"}
        assert belief["progress"] == pytest.approx(belief["step"] / 30)
        voa = next(e.data for e in steady.events() if e.event == "voa")
        rest_voa = api.get(f"/robots/{voa['robot_id']}/voa").json()
        assert set(voa) == set(rest_voa) and set(voa["kinds"]) == {"relocation", "localization"}
        decision = next(e.data for e in steady.events() if e.event == "decision")
        listed = api.get("/decisions").json()["items"]
        assert set(decision) == set(listed[0])
        assert decision["id"] in {d["id"] for d in listed} and decision["status"] == "proposed"

        # SIGTERM: an open stream is ended by the server (not cut at its graceful timeout).
        last_one = Reader(url, headers=auth)
        wait_for(lambda: last_one.events(), 10, "hello")
        proc.terminate()
        assert proc.wait(20) == 0
        wait_for(lambda: last_one.ended, 5, "the stream to end")
        assert last_one.comments()[-1] == "closed: server stopping"
