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
        self._held: dict[Hashable, tuple[float, str, dict[str, Any] | BaseModel]] = {}
        # Readers: the loop they run on, how many, and the wake-up they wait for.
        self._loop: asyncio.AbstractEventLoop | None = None
        self._changed: asyncio.Event | None = None
        self._wake_armed = False
        self._last_wake = -1e9
        self.clients = 0
        self.dropped = 0

    # --- publishing (any thread) -------------------------------------------------------------

    def publish(self, event: str, data: dict[str, Any] | BaseModel) -> None:
        """Append ``event`` with payload ``data`` to the stream; returns at once."""
        try:
            body = payload_json(data)
        except (TypeError, ValueError, orjson.JSONEncodeError):  # a bug in the caller
            log.exception("event %s not published: its payload is not JSON", event)
            return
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

    def publish_limited(
        self, key: Hashable, event: str, data: dict[str, Any] | BaseModel, interval_s: float
    ) -> None:
        """Publish at most once per ``interval_s`` for ``key``: within the interval the latest
        ``data`` is held (not serialised) and :meth:`flush_due` sends it when it is due, so
        the stream always ends on a key's latest value."""
        now = self._clock()
        with self._lock:
            last = self._limited_at.get(key)
            if last is not None and now - last < interval_s:
                self._held[key] = (last + interval_s, event, data)
                return
            self._limited_at[key] = now
            self._held.pop(key, None)
        self.publish(event, data)

    def flush_due(self) -> int:
        """Publish the held values whose interval has passed; returns how many."""
        now = self._clock()
        with self._lock:
            due = [(k, v) for k, v in self._held.items() if v[0] <= now]
            for key, _ in due:
                del self._held[key]
                self._limited_at[key] = now
        for _, (_, event, data) in due:
            self.publish(event, data)
        return len(due)

    def drop_held(self, key: Hashable) -> None:
        """Forget ``key``'s held value (e.g. superseded by an event published at once)."""
        with self._lock:
            self._held.pop(key, None)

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

    def read(self, after: int) -> tuple[int, bytes] | None:
        """Every event after number ``after`` as one chunk, and the number of the last one;
        None when the ring no longer holds them all (the client fell behind)."""
        with self._lock:
            last = self._last
            if after < self._oldest() - 1:
                return None
            if after >= last:
                return last, b""
            c_after, c_upto, chunk = self._chunk
            if c_after == after and c_upto == last:
                return last, chunk
            size = self.ring_size
            frames = [self._frames[n % size] for n in range(after + 1, last + 1)]
        chunk = b"".join(frames)
        with self._lock:
            self._chunk = (after, last, chunk)
        return last, chunk

    def backlog_bytes(self, after: int) -> int:
        """Bytes published after event ``after`` (which the ring must still hold)."""
        with self._lock:
            if after >= self._last:
                return 0
            base = 0 if after <= 0 else self._bytes[after % (self.ring_size + 1)]
            return self._total_bytes - base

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

    async def wait(self, timeout: float) -> None:
        """Until the next coalesced wake-up after an event is published, or ``timeout``
        seconds.  Call between :meth:`attach` and :meth:`detach`, right after :meth:`read`."""
        # No early return when events are already there: the caller has just read the ring
        # (without awaiting since), and an event published meanwhile arms a wake-up that
        # sets this very ``changed`` — so a client never writes more often than the wake-ups.
        with self._lock:
            changed = self._changed
        if changed is None:
            await asyncio.sleep(timeout)
            return
        try:
            await asyncio.wait_for(changed.wait(), timeout)
        except TimeoutError:
            pass

    def _arm(self) -> None:
        """On the loop: schedule the wake-up, no sooner than ``wake_interval_s`` after the last."""
        loop = asyncio.get_running_loop()
        delay = max(0.0, self._last_wake + self.wake_interval_s - loop.time())
        loop.call_later(delay, self._fire)

    def _fire(self) -> None:
        with self._lock:
            self._wake_armed = False
            changed, self._changed = self._changed, asyncio.Event()
        self._last_wake = asyncio.get_running_loop().time()
        if changed is not None:
            changed.set()
