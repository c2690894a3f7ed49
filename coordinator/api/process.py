"""``voa coordinator``: the coordinator service (ingest, VOA, decisions, store, REST).

Every option also comes from the environment, options winning over variables: the fields of
:class:`~coordinator.settings.CoordinatorSettings` (``voa coordinator --help`` lists each with
its ``VOA_*`` variable and default).  ``--mavlink`` (``VOA_MAVLINK``) attaches a helper drone,
e.g. ``tcp:127.0.0.1:5760``; repeated (or comma-separated) it attaches several, ``d1``,
``d2``, … in that order (docs/model.md §13); without it decisions stay ``proposed``.
``--mavlink-signing-key FILE`` (or ``--security DIR`` holding ``mavlink-signing.key``) signs
the links with MAVLink 2 (``drone/signing.py``); a key file that cannot be used is a bad
setting (exit 2).
``--landmarks FILE`` (``VOA_LANDMARKS``) gives the robots landmark fixes (docs/model.md §11);
a file that cannot be read is a bad setting too, and so is ``approx_localization`` among
the kinds with ``--localization-method paper`` (§12 has no paper recipe).

SIGTERM or SIGINT: uvicorn stops accepting requests, waits at most ``shutdown_timeout_s`` for
open ones, then the lifespan closes the service (worker, bus) and the store; exit 0.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
from typing import TYPE_CHECKING, Any

from coordinator.settings import CoordinatorSettings
from robots.wire.config import add_options, load

if TYPE_CHECKING:
    from robots.model.costmap import CostMap


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_options(parser, CoordinatorSettings)


def mavlink_signing_key(settings: CoordinatorSettings) -> bytes | None:
    """The drone link's signing key: ``mavlink_signing_key``'s file, else ``mavlink-signing.key``
    in the ``security`` directory when it is there (the directory also serves other parts, so
    its absence means an unsigned link); None: unsigned.  SigningKeyError (a ValueError) for a
    file that is there but cannot be used."""
    from drone.signing import key_file_in, read_key_file

    if settings.mavlink_signing_key:
        return read_key_file(settings.mavlink_signing_key)
    if settings.security and key_file_in(settings.security).exists():
        return read_key_file(key_file_in(settings.security))
    return None


def drone_dispatcher(
    settings: CoordinatorSettings, cmap: CostMap, signing_key: bytes | None = None
) -> Any:
    """The drones ``settings`` describe on ``cmap`` — one DroneDispatcher per ``--mavlink``,
    ``d1``, ``d2``, … in order, behind one DroneFleet — or None without ``mavlink``.  They
    share the configured performance, reserve, signing key and fix covariance (the one
    approx_localization's assists carry, in the map's frame); each takes its home from its
    vehicle."""
    if not settings.mavlink:
        return None
    from coordinator.decide.scoring import helper_fix_cov
    from coordinator.service.dispatcher import DroneConfig, DroneDispatcher
    from coordinator.service.drones import DroneFleet
    from drone.client.mapframe import MapFrame
    from drone.frames import Geodetic

    fix_cov = helper_fix_cov(settings, cmap)
    return DroneFleet(
        [
            DroneDispatcher(
                DroneConfig(
                    url=url,
                    id=f"d{i}",
                    frame=MapFrame(Geodetic(*settings.map_origin)),
                    home=settings.helper_home,
                    cruise_mps=settings.helper_speed,
                    takeoff_alt=settings.takeoff_alt,
                    battery_s=settings.helper_battery_s,
                    reserve_s=settings.helper_reserve_s,
                    overhead_s=settings.helper_overhead_s,
                    signing_key=signing_key,
                    fix_cov=fix_cov,
                )
            )
            for i, url in enumerate(settings.mavlink, start=1)
        ]
    )


def reachable_store(url: str) -> None:
    """Open the store once (making its schema) before anything starts: a server that does
    not answer, or a file that is not a database, stops us with a ValueError naming it."""
    from coordinator.service.databases import redact
    from coordinator.service.store import Store

    store = Store(url)
    try:
        store.open()
    except store.errors as exc:
        raise ValueError(f"cannot open the store {redact(url)}: {exc}") from None
    finally:
        store.close()


def run(args: argparse.Namespace) -> int:
    import uvicorn

    from coordinator.api.app import create_app
    from coordinator.service.databases import redact
    from coordinator.service.tokens import read_tokens_file
    from robots.model.costmap import MapError
    from robots.model.mapfiles import load_map
    from robots.model.sensing import load_landmarks
    from robots.wire.security import COORDINATOR

    logging.basicConfig(
        level=logging.INFO, stream=sys.stderr, format="%(asctime)s %(name)s %(message)s"
    )
    try:
        settings = load(CoordinatorSettings, args)
        settings.bus(identity=COORDINATOR)  # a bad --security or --zenoh-config stops us here
        if settings.tokens_file:  # read again at start-up; a malformed line stops us here
            read_tokens_file(settings.tokens_file)
        cmap = load_map(settings.map)
        landmarks = load_landmarks(settings.landmarks, cmap) if settings.landmarks else None
        signing_key = mavlink_signing_key(settings)
        reachable_store(settings.db)
    except (MapError, ValueError, OSError) as exc:  # ConfigError, TokenError, SigningKeyError,
        # LandmarkError
        print(f"voa: error: {exc}", file=sys.stderr)
        return 2
    from coordinator.api.events import stop_streams

    def stop_on_lost_lead() -> None:  # a supervisor starts it again, as a standby
        os.kill(os.getpid(), signal.SIGTERM)

    app = create_app(
        settings, cmap, drone_dispatcher(settings, cmap, signing_key), landmarks, stop_on_lost_lead
    )
    config = uvicorn.Config(
        app,
        host=settings.api_host,
        port=settings.api_port,
        log_level="warning",
        timeout_graceful_shutdown=int(max(1, settings.shutdown_timeout_s)),
        lifespan="on",
    )
    # Ingest callbacks, the VOA feeder and the REST loop share one interpreter lock; the
    # default 5 ms switch interval lets one of them keep a request waiting that long at every
    # hand-over, a 1 ms one bounds the wait at little cost.
    sys.setswitchinterval(0.001)

    class Server(uvicorn.Server):
        async def shutdown(self, sockets: Any = None) -> None:
            stop_streams(app)  # open /events streams end now, not at the graceful timeout
            await super().shutdown(sockets)

    server = Server(config)
    logger = logging.getLogger("voa.coordinator")
    logger.info(
        "REST on http://%s:%d (db %s)", settings.api_host, settings.api_port, redact(settings.db)
    )
    if settings.mavlink:
        logger.info(
            "%d drone link(s), %s",
            len(settings.mavlink),
            "MAVLink 2 signed" if signing_key else "unsigned",
        )
    # uvicorn restores the handlers it found and re-raises the signal after its graceful
    # shutdown; with these no-op handlers in place a SIGTERM ends the process with status 0.
    for signum in (signal.SIGTERM, signal.SIGINT):
        signal.signal(signum, lambda *_: None)
    server.run()
    return 0 if server.started else 1
