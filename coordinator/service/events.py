"""The live event stream's hub: every part publishes here, ``GET /events`` clients read here.

Publishers run on any thread (zenoh's callbacks, the VOA thread, the recorder, the
dispatcher, REST handlers) and must never wait for a client: :meth:`EventHub.publish`
serialises the payload once, into its Server-Sent Events wire form, and appends it to a
bounded ring under a lock held for a few microseconds.  Clients keep only a cursor (the
number of the last event they were sent) and read from the ring whatever they have not had,
as one joined chunk; clients that are caught up share that chunk (it is built once).  A
client too slow for the ring — its cursor falls off the oldest end — is told so and dropped
by its reader (``coordinator/api/events.py``); nothing here ever waits for it.

Waking the readers is coalesced: the first event after a wake-up schedules the next one on
the event loop, at most every ``wake_interval_s``, so a fleet publishing thousands of events
per second costs the loop a few wake-ups per second, not one per event per client.

Event ids are ``"{boot}-{n}"``: ``boot`` random hex drawn when the hub is made (each process
start), ``n`` = 1, 2, …  A client resuming with ``Last-Event-ID`` gets every event after it
if the ring still holds them, else (older than the ring, another boot, not an id of ours) a
``resync``: it must read the state again over REST.
"""

from __future__ import annotations

import asyncio
import logging
import re
import secrets
import threading
import time
from collections import Counter
from collections.abc import Callable, Hashable
from dataclasses import dataclass
from typing import Any, Literal

import orjson
from pydantic import BaseModel

log = logging.getLogger("voa.coordinator")

#: Why a resuming client must read the state again (the ``resync`` event's ``reason``).
ResyncReason = Literal["too_old", "restarted", "malformed"]

_ID = re.compile(r"^([0-9a-f]{1,32})-([0-9]{1,19})$")
_ORJSON_OPTIONS = orjson.OPT_SERIALIZE_NUMPY | orjson.OPT_NON_STR_KEYS


def payload_json(data: dict[str, Any] | BaseModel) -> bytes:
    """``data`` as one line of JSON (a model by its aliases, as the REST API answers)."""
    if isinstance(data, BaseModel):
        return data.model_dump_json(by_alias=True).encode()
    return orjson.dumps(data, option=_ORJSON_OPTIONS)


def sse_frame(event: str, data: bytes, event_id: str | None = None) -> bytes:
    """One Server-Sent Event: ``data`` is one line of JSON (JSON never holds a raw newline)."""
    head = b"" if event_id is None else b"id: " + event_id.encode() + b"\n"
    return head + b"event: " + event.encode() + b"\ndata: " + data + b"\n\n"


class Behind(Exception):
    """A client's unsent events are no longer all in the ring (``too_old``), or are more
    bytes than its bound (``too_big``)."""

    def __init__(self, reason: Literal["too_old", "too_big"]) -> None:
        super().__init__(reason)
        self.reason = reason


@dataclass(frozen=True)
class Start:
    """Where a new client starts: after event ``cursor``; ``resync`` when it cannot resume."""

    cursor: int
    last_id: str | None
    resync: ResyncReason | None


class EventHub:
    """A bounded ring of serialised events, written from any thread, read by the event loop.

    ``ring``: how many events are kept for resuming clients; ``wake_interval_s``: the
    shortest time between two wake-ups of the readers."""

    def __init__(
        self,
        ring: int = 10_000,
        *,
        boot: str | None = None,
        wake_interval_s: float = 0.05,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if ring < 1:
            raise ValueError("the event ring must hold at least one event")
        self.boot = boot if boot is not None else secrets.token_hex(4)
        self.ring_size = ring
        self.wake_interval_s = wake_interval_s
        self._clock = clock
        self._lock = threading.Lock()
        self._frames: list[bytes] = [b""] * ring
        #: Bytes published up to and including event n, at n % (ring + 1): a client's backlog
        #: in bytes is a subtraction (one slot more, for a client just before the oldest).
        self._bytes: list[int] = [0] * (ring + 1)
        self._last = 0
        self._total_bytes = 0
        #: The last chunk built, (after, upto, bytes): caught-up clients all ask for it.
        self._chunk: tuple[int, int, bytes] = (0, 0, b"")
        #: Events by name, for /metrics.
        self.published: Counter[str] = Counter()
        # Rate-bounded publishing: when each key last went out, and its latest held back.
        self._limited_at: dict[Hashable, float] = {}
        self._held: dict[Hashable, tuple[float, str, Callable[[], dict[str, Any] | BaseModel]]] = {}
        # Readers: the loop they run on, how many, and the wake-up they wait for.
        self._loop: asyncio.AbstractEventLoop | None = None
        self._changed: asyncio.Event | None = None
        self._wake_armed = False
        self._last_wake = -1e9
        self.clients = 0
        self.dropped = 0
        self.closed = False

    # --- publishing (any thread) -------------------------------------------------------------

    def publish(self, event: str, data: dict[str, Any] | BaseModel) -> None:
        """Append ``event`` with payload ``data`` to the stream; returns at once."""
        try:
            body = payload_json(data)
        except (TypeError, ValueError, orjson.JSONEncodeError):  # a bug in the caller
            log.exception("event %s not published: its payload is not JSON", event)
            return
        self.publish_json(event, body)

    def publish_json(self, event: str, body: bytes) -> None:
        """:meth:`publish` with the payload already serialised (one line of JSON)."""
        wake: asyncio.AbstractEventLoop | None = None
        with self._lock:
            n = self._last + 1
            frame = sse_frame(event, body, f"{self.boot}-{n}")
            i = n % self.ring_size
            self._frames[i] = frame
            self._total_bytes += len(frame)
            self._bytes[n % (self.ring_size + 1)] = self._total_bytes
            self._last = n
            self.published[event] += 1
            if self.clients and not self._wake_armed and self._loop is not None:
                self._wake_armed = True
                wake = self._loop
        if wake is not None:
            try:
                wake.call_soon_threadsafe(self._arm)
            except RuntimeError:  # the loop has closed: nobody is reading any more
                with self._lock:
                    self._wake_armed = False
                    if self._loop is wake:
                        self._loop = None

    def publish_keyed(
        self,
        key: Hashable,
        event: str,
        make: Callable[[], dict[str, Any] | BaseModel],
        interval_s: float,
        now: bool = False,
    ) -> None:
        """Publish ``make()`` at most once per ``interval_s`` for ``key``.  Within the
        interval the latest ``make`` is held, not called, and :meth:`flush_due` publishes it
        when it is due: a key's last value always goes out, at most ``interval_s`` (plus a
        tick) late.  With ``now`` (a rare change, e.g. a robot going offline) it goes out at
        once and replaces the held one, without moving the bound's phase: the next bounded
        value is not held for it."""
        t = self._clock()
        with self._lock:
            if now:
                self._held.pop(key, None)
            else:
                last = self._limited_at.get(key)
                if last is not None and t - last < interval_s:
                    self._held[key] = (last + interval_s, event, make)
                    return
                self._limited_at[key] = t
                self._held.pop(key, None)
        self._publish_made(event, make)

    def flush_due(self) -> int:
        """Publish the held values whose interval has passed; returns how many."""
        t = self._clock()
        with self._lock:
            due = [(k, v) for k, v in self._held.items() if v[0] <= t]
            for key, (at, _, _) in due:
                del self._held[key]
                # Counted from when it was due, not from this tick: a key updated at about
                # the bound's rate is not pushed one tick later at every update.
                self._limited_at[key] = at
        for _, (_, event, make) in due:
            self._publish_made(event, make)
        return len(due)

    def _publish_made(self, event: str, make: Callable[[], dict[str, Any] | BaseModel]) -> None:
        try:
            data = make()
        except Exception:  # a bug in the caller: its thread (zenoh's, the VOA one) goes on
            log.exception("event %s not published: its payload could not be built", event)
            return
        self.publish(event, data)

    # --- reading (the event loop) ------------------------------------------------------------

    @property
    def last_n(self) -> int:
        with self._lock:
            return self._last

    def event_id(self, n: int) -> str | None:
        return None if n <= 0 else f"{self.boot}-{n}"

    def _oldest(self) -> int:
        """The number of the oldest event the ring holds (``_last + 1`` when empty)."""
        return max(1, self._last - self.ring_size + 1)

    def start(self, last_event_id: str | None) -> Start:
        """Where a client resuming after ``last_event_id`` (None: a new client) starts."""
        with self._lock:
            last = self._last
            live = Start(last, self.event_id(last), None)
            if last_event_id is None:
                return live
            m = _ID.match(last_event_id.strip())
            if m is None:
                return Start(last, live.last_id, "malformed")
            if m.group(1) != self.boot:
                return Start(last, live.last_id, "restarted")
            n = int(m.group(2))
            if n > last:  # an id of this boot that was never given out
                return Start(last, live.last_id, "malformed")
            if n < self._oldest() - 1:
                return Start(last, live.last_id, "too_old")
            return Start(n, live.last_id, None)

    def read(self, after: int, max_bytes: int | None = None) -> tuple[int, bytes]:
        """Every event after number ``after`` as one chunk, and the number of the last one.
        :class:`Behind` when the ring no longer holds them all, or they are more than
        ``max_bytes``: the client cannot catch up."""
        with self._lock:
            last = self._last
            if after < self._oldest() - 1:
                raise Behind("too_old")
            if after >= last:
                return last, b""
            if max_bytes is not None:
                base = 0 if after <= 0 else self._bytes[after % (self.ring_size + 1)]
                if self._total_bytes - base > max_bytes:
                    raise Behind("too_big")
            c_after, c_upto, chunk = self._chunk
            if c_after == after and c_upto == last:
                return last, chunk
            size = self.ring_size
            frames = [self._frames[n % size] for n in range(after + 1, last + 1)]
        chunk = b"".join(frames)
        with self._lock:
            self._chunk = (after, last, chunk)
        return last, chunk

    def figures(self) -> tuple[int, int, dict[str, int]]:
        """Clients reading now, clients dropped so far, events published by name."""
        with self._lock:
            return self.clients, self.dropped, dict(self.published)

    def attach(self) -> None:
        """A reader starts (on the running event loop): wake-ups now go to that loop."""
        loop = asyncio.get_running_loop()
        with self._lock:
            if self._loop is not loop:
                self._loop = loop
                self._changed = asyncio.Event()
                self._wake_armed = False
            self.clients += 1

    def detach(self, dropped: bool = False) -> None:
        with self._lock:
            self.clients -= 1
            if dropped:
                self.dropped += 1

    async def wait(self, after: int, timeout: float) -> None:
        """Until the next coalesced wake-up with events after number ``after``, or
        ``timeout`` seconds.  Call between :meth:`attach` and :meth:`detach`."""
        with self._lock:
            # Events after ``after`` whose wake-up already fired (the caller was writing
            # then): nothing more will wake it for them, so it reads now.  With a wake-up
            # armed, that one will set the ``changed`` taken here: the caller waits for it,
            # so it never writes more often than the wake-ups come.
            if self._last > after and not self._wake_armed:
                return
            changed = self._changed
        if changed is None:
            await asyncio.sleep(timeout)
            return
        try:
            async with asyncio.timeout(timeout):
                await changed.wait()
        except TimeoutError:
            pass

    def close(self) -> None:
        """On the readers' loop, as the server stops: every reader wakes up, sees ``closed``
        and ends its response (rather than hold the server's shutdown until it times out)."""
        self.closed = True
        self._fire()

    def _arm(self) -> None:
        """On the loop: schedule the wake-up, no sooner than ``wake_interval_s`` after the last."""
        loop = asyncio.get_running_loop()
        delay = max(0.0, self._last_wake + self.wake_interval_s - loop.time())
        loop.call_later(delay, self._fire)

    def _fire(self) -> None:
        with self._lock:
            self._wake_armed = False
            changed = self._changed
            self._changed = None if changed is None else asyncio.Event()
        self._last_wake = asyncio.get_running_loop().time()
        if changed is not None:
            changed.set()
