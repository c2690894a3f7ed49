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
``VOA_FLEET``, ``--security`` / ``VOA_SECURITY``, ``--zenoh-config`` / ``VOA_ZENOH_CONFIG``) or,
for the router, :class:`RouterOptions` (also ``--listen`` / ``VOA_LISTEN``), read like every
setting of the fleet (``robots/wire/config.py``: options over variables over defaults, lists
comma-separated); :meth:`BusOptions.bus` turns them into :class:`BusSettings`:

- ``--security DIR`` (``voa security init``'s directory): the session speaks TLS only, shows
  the certificate of the process's identity (``robots/wire/security.py``) and checks the
  router's against the fleet's CA; a router requires client certificates and applies the
  access control of ``DIR/router.json5``;
- ``--zenoh-config FILE``: a Zenoh configuration (JSON5, parsed by the ``json5`` package) merged
  over everything above — objects key by key, any other value replaced — so any Zenoh setting
  can be used without code (:func:`config_document`).

:func:`open_session` yields a :class:`Bus` that remembers what it declared and undeclares
it all (subscribers first) before closing the session, on every exit path.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field, field_validator

from robots.wire.config import ConfigError, FleetSettings, Metavar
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
    #: More configuration keys (``path/to/key`` → value), over the ones above.
    extra: Mapping[str, Any] = field(default_factory=dict)
    #: A nested Zenoh configuration merged over everything else (``--zenoh-config``).
    overlay: Mapping[str, Any] = field(default_factory=dict)
    #: The certificate's identity on a secured bus (None: plain tcp).
    identity: str | None = None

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
    security: Annotated[str | None, Metavar("DIR")] = Field(
        default=None,
        description="security directory of voa security init: join the bus over mTLS with "
        "this process's certificate from it",
    )
    zenoh_config: Annotated[str | None, Metavar("FILE")] = Field(
        default=None,
        description="Zenoh JSON5 configuration merged over the fleet's own (its values win)",
    )

    @field_validator("fleet")
    @classmethod
    def _fleet(cls, value: str) -> str:
        return Keys(value).fleet  # refuse a bad prefix at start-up, not at the first put

    def bus(
        self, mode: Mode = "client", identity: str | None = None, **session: Any
    ) -> BusSettings:
        """The session these options describe; ``identity``: the process's certificate under
        ``--security`` (``robots/wire/security.py``); ``session``: the other
        :class:`BusSettings` fields (``lease_ms``, ...).  Raises :class:`ConfigError`."""
        settings = BusSettings(mode=mode, connect=tuple(self.connect), fleet=self.fleet, **session)
        return with_options(settings, self.security, self.zenoh_config, identity)


class RouterOptions(BusOptions):
    """A router's bus options: where it listens (``VOA_LISTEN``) and, by default, no other
    router to connect to."""

    connect: Annotated[list[str], Metavar("ENDPOINT")] = Field(
        default_factory=list, description="another router to connect to"
    )
    listen: Annotated[list[str], Metavar("ENDPOINT")] = Field(
        default_factory=lambda: [DEFAULT_ENDPOINT], description="endpoint to listen on"
    )

    def bus(
        self, mode: Mode = "router", identity: str | None = None, **session: Any
    ) -> BusSettings:
        from robots.wire.security import ROUTER

        return super().bus(mode, identity or ROUTER, listen=tuple(self.listen), **session)


def with_options(
    settings: BusSettings, security: str | None, zenoh_config: str | None, identity: str | None
) -> BusSettings:
    """``settings`` secured by the directory ``security`` for ``identity`` and with the Zenoh
    configuration file ``zenoh_config`` over it; :class:`ConfigError` naming what is wrong."""
    from robots.wire import security as sec

    extra = dict(settings.extra)
    if security:
        if identity is None:
            raise ConfigError(f"--security {security}: this command has no identity to use")
        folder = Path(security).resolve()
        try:
            sec.check_directory(folder, identity)
            sec.check_endpoints(settings.connect_endpoints(), "--connect")
            if settings.mode == "router":
                sec.check_endpoints(settings.listen_endpoints(), "--listen")
                extra["transport/link/tls"] = sec.router_tls(folder)
                extra["access_control"] = sec.read_access_control(folder)
            else:
                extra["transport/link/tls"] = sec.client_tls(folder, identity)
        except sec.SecurityError as exc:
            raise ConfigError(str(exc)) from None
        extra["transport/link/protocols"] = [sec.PROTOCOL]
    overlay = read_zenoh_config(zenoh_config) if zenoh_config else {}
    out = replace(settings, extra=extra, overlay=overlay, identity=identity if security else None)
    if zenoh_config:
        try:
            build_config(out)
        except Exception as exc:  # zenoh.ZError: Zenoh's own words on a key or value it refuses
            raise ConfigError(f"--zenoh-config {zenoh_config}: Zenoh refuses it: {exc}") from None
    return out


def read_zenoh_config(path: str) -> dict[str, Any]:
    """The JSON5 object in ``path``; :class:`ConfigError` when it is unreadable or not one."""
    import json5

    try:
        doc = json5.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise ConfigError(f"--zenoh-config {path}: {exc}") from None
    if not isinstance(doc, dict):
        raise ConfigError(f"--zenoh-config {path}: not a JSON5 object")
    return doc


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


def nest(flat: Mapping[str, Any]) -> dict[str, Any]:
    """``{"a/b": 1, "a/c": 2}`` → ``{"a": {"b": 1, "c": 2}}`` (Zenoh's paths as one document)."""
    doc: dict[str, Any] = {}
    for key, value in flat.items():
        *parents, last = key.split("/")
        node = doc
        for part in parents:
            node = node.setdefault(part, {})
        node[last] = merge(node[last], value) if last in node else value
    return doc


def merge(base: Any, over: Any) -> Any:
    """``over`` merged into ``base``: objects key by key (recursively), anything else — a
    list, a number, a string — replaced whole by ``over``'s."""
    if isinstance(base, Mapping) and isinstance(over, Mapping):
        out = dict(base)
        for key, value in over.items():
            out[key] = merge(out[key], value) if key in out else value
        return out
    return over


def config_document(settings: BusSettings) -> dict[str, Any]:
    """The whole Zenoh configuration of ``settings``: :func:`config_dict` nested, with the
    ``--zenoh-config`` overlay merged over it."""
    return merge(nest(config_dict(settings)), settings.overlay)


def build_config(settings: BusSettings) -> Any:
    """A ``zenoh.Config`` for ``settings``."""
    import zenoh

    return zenoh.Config.from_json5(json.dumps(config_document(settings)))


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
