"""The one place that turns fleet settings into a Zenoh session.

Every process of the fleet (robots, router, coordinator, drone bridge) builds its Zenoh
``Config`` here, so all of them agree on discovery and timing:

- multicast scouting and gossip are **off** (no multicast on these networks or across a
  Docker bridge): a client finds its router only through ``connect`` endpoints;
- a client waits up to ``connect_timeout_ms`` (default 10 000 ms) for its router when it
  opens, and after that reconnects by itself forever (e.g. across a router restart);
- ``lease_ms`` sets ``transport/link/tx/lease``: the lease of the *departing* node decides
  how fast others see it gone when it freezes; robots use 2000 ms (gone in ~1.5 s).

A process's bus options are :class:`BusOptions` (``--connect`` / ``VOA_CONNECT``, ``--fleet`` /
``VOA_FLEET``) or, for the router, :class:`RouterOptions` (also ``--listen`` / ``VOA_LISTEN``),
read like every setting of the fleet (``robots/wire/config.py``: options over variables over
defaults, lists comma-separated); :meth:`BusOptions.bus` turns them into :class:`BusSettings`.

:func:`open_session` yields a :class:`Bus` that remembers what it declared and undeclares
it all (subscribers first) before closing the session, on every exit path.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Annotated, Any, Literal

from pydantic import Field, field_validator

from robots.wire.config import FleetSettings, Metavar
from robots.wire.protocol import DEFAULT_FLEET, Keys

Mode = Literal["client", "peer", "router"]

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
#: How long a client waits for its router when it opens, in milliseconds.
DEFAULT_CONNECT_TIMEOUT_MS = 10_000
#: Link lease for robots, in milliseconds: a frozen robot is seen gone after ~1.5 s.
ROBOT_LEASE_MS = 2000
#: Longest pause between reconnection attempts, in milliseconds (router restarts heal fast).
RETRY_MAX_MS = 1000


@dataclass(frozen=True)
class BusSettings:
    """How one process joins the fleet's Zenoh network."""

    mode: Mode = "client"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    fleet: str = DEFAULT_FLEET
    connect_timeout_ms: int = DEFAULT_CONNECT_TIMEOUT_MS
    #: ``transport/link/tx/lease`` in milliseconds; ``None`` keeps Zenoh's 10 000 ms.
    lease_ms: int | None = None
    extra: Mapping[str, Any] = field(default_factory=dict)

    @property
    def keys(self) -> Keys:
        return Keys(self.fleet)

    def connect_endpoints(self) -> tuple[str, ...]:
        if self.connect or self.mode != "client":
            return self.connect
        return (DEFAULT_ENDPOINT,)

    def listen_endpoints(self) -> tuple[str, ...]:
        if self.listen or self.mode != "router":
            return self.listen
        return (DEFAULT_ENDPOINT,)


class BusOptions(FleetSettings):
    """How a client process finds the fleet (``VOA_CONNECT``, ``VOA_FLEET``); every process's
    settings class derives from it, so the whole fleet shares one spelling of both."""

    connect: Annotated[list[str], Metavar("ENDPOINT")] = Field(
        default_factory=lambda: [DEFAULT_ENDPOINT], description="Zenoh endpoint to connect to"
    )
    fleet: str = Field(DEFAULT_FLEET, description="key prefix of the fleet")

    @field_validator("fleet")
    @classmethod
    def _fleet(cls, value: str) -> str:
        return Keys(value).fleet  # refuse a bad prefix at start-up, not at the first put

    def bus(self, mode: Mode = "client", **session: Any) -> BusSettings:
        """The session these options describe; ``session``: the other :class:`BusSettings`
        fields (``lease_ms``, ...)."""
        return BusSettings(mode=mode, connect=tuple(self.connect), fleet=self.fleet, **session)


class RouterOptions(BusOptions):
    """A router's bus options: where it listens (``VOA_LISTEN``) and, by default, no other
    router to connect to."""

    connect: Annotated[list[str], Metavar("ENDPOINT")] = Field(
        default_factory=list, description="another router to connect to"
    )
    listen: Annotated[list[str], Metavar("ENDPOINT")] = Field(
        default_factory=lambda: [DEFAULT_ENDPOINT], description="endpoint to listen on"
    )

    def bus(self, mode: Mode = "router", **session: Any) -> BusSettings:
        return super().bus(mode, listen=tuple(self.listen), **session)


def config_dict(settings: BusSettings) -> dict[str, Any]:
    """The Zenoh configuration keys (``path/to/key`` → value) for ``settings``."""
    conf: dict[str, Any] = {
        "mode": settings.mode,
        "connect/endpoints": list(settings.connect_endpoints()),
        "listen/endpoints": list(settings.listen_endpoints()),
        "scouting/multicast/enabled": False,
        "scouting/gossip/enabled": False,
        # Wait for the router at open, then keep retrying: never give up on the fleet.
        "connect/timeout_ms": settings.connect_timeout_ms,
        "connect/exit_on_failure": settings.mode == "client",
        "connect/retry": {
            "period_init_ms": 200,
            "period_max_ms": RETRY_MAX_MS,
            "period_increase_factor": 2,
        },
    }
    if settings.lease_ms is not None:
        conf["transport/link/tx/lease"] = int(settings.lease_ms)
    conf.update(settings.extra)
    return conf


def build_config(settings: BusSettings) -> Any:
    """A ``zenoh.Config`` for ``settings``."""
    import zenoh

    config = zenoh.Config()
    for key, value in config_dict(settings).items():
        config.insert_json5(key, json.dumps(value))
    return config


class Bus:
    """An open Zenoh session that tracks what it declares, so closing it is clean."""

    def __init__(self, session: Any, settings: BusSettings) -> None:
        self.session = session
        self.settings = settings
        self.keys = settings.keys
        self._subscribers: list[Any] = []
        self._others: list[Any] = []

    def subscribe(self, key: str, callback: Callable[[Any], None]) -> Any:
        sub = self.session.declare_subscriber(key, callback)
        self._subscribers.append(sub)
        return sub

    def subscribe_liveliness(
        self, key: str, callback: Callable[[Any], None], history: bool = True
    ) -> Any:
        sub = self.session.liveliness().declare_subscriber(key, callback, history=history)
        self._subscribers.append(sub)
        return sub

    def queryable(self, key: str, callback: Callable[[Any], None]) -> Any:
        q = self.session.declare_queryable(key, callback)
        self._subscribers.append(q)
        return q

    def publisher(self, key: str, encoding: str) -> Any:
        pub = self.session.declare_publisher(key, encoding=encoding)
        self._others.append(pub)
        return pub

    def token(self, key: str) -> Any:
        tok = self.session.liveliness().declare_token(key)
        self._others.append(tok)
        return tok

    def close(self) -> None:
        """Undeclare subscribers and queryables (so no callback runs into a closing session),
        then publishers and tokens, then close the session."""
        for entity in [*reversed(self._subscribers), *reversed(self._others)]:
            try:
                entity.undeclare()
            except Exception:  # already gone with a broken link: keep closing the rest
                pass
        self._subscribers.clear()
        self._others.clear()
        self.session.close()


@contextmanager
def open_session(settings: BusSettings) -> Iterator[Bus]:
    """Open a session for ``settings``; always undeclare everything and close it on exit."""
    import zenoh

    bus = Bus(zenoh.open(build_config(settings)), settings)
    try:
        yield bus
    finally:
        bus.close()
