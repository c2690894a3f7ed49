"""``voa coordinator``: the coordinator service (ingest, VOA, decisions, store, REST).

Every option also comes from the environment (``coordinator/settings.py`` lists them all):
``--connect`` ``VOA_CONNECT`` (repeatable / comma-separated), ``--fleet`` ``VOA_FLEET``,
``--api-host`` ``VOA_API_HOST``, ``--api-port`` ``VOA_API_PORT``, ``--db`` ``VOA_DB``,
``--map`` ``VOA_MAP``, ``--normalisation`` ``VOA_NORMALISATION``, ``--threshold``
``VOA_THRESHOLD``, ``--kinds`` ``VOA_KINDS``, ``--workers`` ``VOA_WORKERS`` (processes
computing VOA), ``--mavlink`` ``VOA_MAVLINK`` (the drone, e.g. ``tcp:127.0.0.1:5760``;
without it no drone is attached and decisions stay ``proposed``).
Options win over the environment.

SIGTERM or SIGINT: uvicorn stops accepting requests, waits at most ``shutdown_timeout_s`` for
open ones, then the lifespan closes the service (worker, bus) and the store; exit 0.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
from typing import Any


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help="Zenoh router endpoint, repeatable (env VOA_CONNECT; default tcp/127.0.0.1:7447)",
    )
    parser.add_argument("--fleet", help="fleet key prefix (env VOA_FLEET; default voa/default)")
    parser.add_argument("--api-host", help="REST bind address (env VOA_API_HOST; 127.0.0.1)")
    parser.add_argument("--api-port", type=int, help="REST port (env VOA_API_PORT; 8080)")
    parser.add_argument("--db", help="SQLite file (env VOA_DB; default voa.db)")
    parser.add_argument("--map", help="cost map file or paper:SEED (env VOA_MAP; paper:0)")
    parser.add_argument(
        "--normalisation",
        choices=["none", "path_length", "remaining_cost", "per_flight_second"],
        help="score normalisation (env VOA_NORMALISATION; default path_length)",
    )
    parser.add_argument("--threshold", type=float, help="minimum score (env VOA_THRESHOLD; 0)")
    parser.add_argument("--kinds", help="relocation,localization (env VOA_KINDS; default both)")
    parser.add_argument(
        "--workers",
        type=int,
        help="processes computing VOA, 0 = in this process (env VOA_WORKERS; default 1)",
    )
    parser.add_argument(
        "--mavlink",
        metavar="URL",
        help="the helper drone's pymavlink connection, e.g. tcp:127.0.0.1:5760 "
        "(env VOA_MAVLINK; default: no drone)",
    )


def _settings(args: argparse.Namespace) -> Any:
    from coordinator.settings import CoordinatorSettings

    given = {
        name: getattr(args, name)
        for name in (
            "connect",
            "fleet",
            "api_host",
            "api_port",
            "db",
            "map",
            "normalisation",
            "threshold",
            "kinds",
            "workers",
            "mavlink",
        )
        if getattr(args, name, None) is not None
    }
    return CoordinatorSettings(**given)


def drone_dispatcher(settings: Any) -> Any:
    """The DroneDispatcher ``settings`` describe, or None without ``mavlink``."""
    if not settings.mavlink:
        return None
    from coordinator.service.dispatcher import DroneConfig, DroneDispatcher
    from drone.client.mapframe import MapFrame
    from drone.frames import Geodetic

    return DroneDispatcher(
        DroneConfig(
            url=settings.mavlink,
            frame=MapFrame(Geodetic(*settings.map_origin)),
            home=settings.helper_home,
            cruise_mps=settings.helper_speed,
            takeoff_alt=settings.takeoff_alt,
            battery_s=settings.helper_battery_s,
            reserve_s=settings.helper_reserve_s,
            overhead_s=settings.helper_overhead_s,
        )
    )


def run(args: argparse.Namespace) -> int:
    import uvicorn
    from pydantic import ValidationError

    from coordinator.api.app import create_app
    from robots.model.costmap import MapError
    from robots.model.mapfiles import load_map

    logging.basicConfig(
        level=logging.INFO, stream=sys.stderr, format="%(asctime)s %(name)s %(message)s"
    )
    try:
        settings = _settings(args)
        cmap = load_map(settings.map)
    except ValidationError as exc:
        first = exc.errors()[0]
        print(f"voa: error: {first['loc'][0]}: {first['msg']}", file=sys.stderr)
        return 2
    except (MapError, ValueError, OSError) as exc:
        print(f"voa: error: {exc}", file=sys.stderr)
        return 2
    config = uvicorn.Config(
        create_app(settings, cmap, drone_dispatcher(settings)),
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
    server = uvicorn.Server(config)
    logging.getLogger("voa.coordinator").info(
        "REST on http://%s:%d (db %s)", settings.api_host, settings.api_port, settings.db
    )
    # uvicorn restores the handlers it found and re-raises the signal after its graceful
    # shutdown; with these no-op handlers in place a SIGTERM ends the process with status 0.
    for signum in (signal.SIGTERM, signal.SIGINT):
        signal.signal(signum, lambda *_: None)
    server.run()
    return 0 if server.started else 1
