"""``GET /events``: the live event stream, as Server-Sent Events (``docs/events.md``).

Each client is one coroutine on the event loop keeping a cursor into the service's
:class:`~coordinator.service.events.EventHub`.  At each coalesced wake-up it writes every
event it has not sent as one chunk (the hub builds that chunk once for all clients at the same
place), so the cost of a client is a few writes per second however busy the fleet is.

A client never slows anything but itself, and not for long: it is dropped when its unsent
events have left the ring or exceed ``max_backlog_bytes``, or when one write stays blocked
for ``write_timeout_s`` (it stopped reading: the socket's buffers are full).  It may then
reconnect with ``Last-Event-ID``; if what it missed is still in the ring it gets it, else a
``resync``.  A dropped client whose write was blocked leaves without the response's end
(uvicorn then closes the connection and logs that the response was not completed).
"""

from __future__ import annotations

import asyncio
import logging
from dataclasses import dataclass
from typing import Annotated, Any

import orjson
from fastapi import APIRouter, Header, Query, Request
from starlette.responses import Response
from starlette.types import Receive, Scope, Send

from coordinator.service.events import Behind, EventHub, Start, sse_frame

log = logging.getLogger("voa.coordinator")


@dataclass(frozen=True)
class StreamLimits:
    """How a stream treats its client (``app.state.event_limits`` overrides the defaults)."""

    #: A comment line this often when no event went out, so proxies and clients see it alive.
    keepalive_s: float = 10.0
    #: One write blocked this long: the client stopped reading.
    write_timeout_s: float = 10.0
    #: More unsent than this (a whole default ring is about 4 MB): the client cannot keep up.
    max_backlog_bytes: int = 32 * 2**20


KEEPALIVE = b": keep-alive\n\n"


def hello_frames(hub: EventHub, start: Start) -> bytes:
    """The events a client gets first: ``hello``, and ``resync`` when it cannot resume."""
    hello = {"boot": hub.boot, "last_id": start.last_id, "ring_size": hub.ring_size}
    out = sse_frame("hello", orjson.dumps(hello))
    if start.resync is not None:
        out += sse_frame("resync", orjson.dumps({"reason": start.resync}))
    return out


class EventStream(Response):
    """The response of one ``GET /events`` client: ``hello`` (and ``resync``), then the
    events after its start, until it disconnects, is dropped or the server stops."""

    media_type = "text/event-stream"

    def __init__(self, hub: EventHub, start: Start, limits: StreamLimits, client: str) -> None:
        self.hub, self.start, self.limits, self.client = hub, start, limits, client
        self.status_code = 200
        self.background = None
        # No content-length (it never ends); no caching or proxy buffering of a live stream.
        self.init_headers({"cache-control": "no-cache", "x-accel-buffering": "no"})

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        hub = self.hub
        task = asyncio.current_task()
        assert task is not None
        gone = False

        async def watch() -> None:  # the client hanging up ends the stream at once
            nonlocal gone
            while (await receive())["type"] != "http.disconnect":
                pass
            gone = True
            task.cancel()

        hub.attach()
        watcher = asyncio.create_task(watch())
        dropped: str | None = None
        try:
            await send({"type": "http.response.start", "status": 200, "headers": self.raw_headers})
            dropped = await self._stream(send, hello_frames(hub, self.start))
        except asyncio.CancelledError:
            if not gone:
                raise  # the server is stopping: not ours to swallow
            task.uncancel()
        finally:
            watcher.cancel()
            hub.detach(dropped is not None)
            if dropped is not None:
                log.warning("event stream client %s dropped: %s", self.client, dropped)

    async def _stream(self, send: Send, first: bytes) -> str | None:
        """Write until the server stops (None) or the client must go (why)."""
        hub, limits = self.hub, self.limits
        loop = asyncio.get_running_loop()
        cursor, pending = self.start.cursor, first
        last_write = -1e9
        while not hub.closed:
            try:
                cursor, chunk = hub.read(cursor, limits.max_backlog_bytes)
            except Behind as exc:
                reason = {"too_old": "fell off the event ring", "too_big": "backlog too large"}
                await self._end(send, reason[exc.reason])
                return reason[exc.reason]
            body = pending + chunk if pending else chunk
            pending = b""
            if not body and loop.time() - last_write >= limits.keepalive_s:
                body = KEEPALIVE
            if body:
                try:
                    async with asyncio.timeout(limits.write_timeout_s):
                        await send({"type": "http.response.body", "body": body, "more_body": True})
                except TimeoutError:
                    return f"a write blocked for {limits.write_timeout_s:g} s"
                last_write = loop.time()
            await hub.wait(cursor, max(0.0, limits.keepalive_s - (loop.time() - last_write)))
        await self._end(send, "server stopping")
        return None

    async def _end(self, send: Send, why: str) -> None:
        """End the response with a comment saying why (unless that write blocks too)."""
        body = b": closed: " + why.encode() + b"\n\n"
        try:
            async with asyncio.timeout(min(1.0, self.limits.write_timeout_s)):
                await send({"type": "http.response.body", "body": body, "more_body": False})
        except TimeoutError:
            pass


router = APIRouter()


@router.get(
    "/events",
    # Said here: FastAPI otherwise reads the default status from the response class's
    # constructor, which EventStream's has not, and /openapi.json fails.
    status_code=200,
    response_class=EventStream,
    responses={200: {"content": {"text/event-stream": {}}, "description": "the event stream"}},
)
async def events(
    request: Request,
    last_event_id: Annotated[
        str | None,
        Query(
            description="resume after this event id (for clients that cannot set the "
            "Last-Event-ID header; the header wins)"
        ),
    ] = None,
    last_event_id_header: Annotated[str | None, Header(alias="Last-Event-ID")] = None,
) -> Response:
    """Server-Sent Events: ``hello``, then ``robot``, ``voa``, ``decision``, ``drone`` and
    ``audit`` events as they happen (``docs/events.md``).  ``Last-Event-ID`` resumes without a
    gap while the ring holds what was missed, else the stream starts with ``resync``."""
    hub: EventHub = request.app.state.service.shared.events
    limits: StreamLimits = getattr(request.app.state, "event_limits", StreamLimits())
    given = last_event_id_header if last_event_id_header is not None else last_event_id
    client = request.client
    where = f"{client.host}:{client.port}" if client is not None else "?"
    return EventStream(hub, hub.start(given), limits, where)


def stop_streams(app: Any) -> None:
    """As the server stops (on its loop): every stream ends its response now."""
    service = getattr(app.state, "service", None)
    if service is not None:
        service.shared.events.close()
