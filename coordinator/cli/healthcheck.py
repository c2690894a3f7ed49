"""``voa healthcheck``: the container health probes of docker-compose.yml, as one command.

Exit 0 when every requested check passes, 1 otherwise (with the failing check on stderr):

- ``--http URL``: the URL answers 200 (the coordinator's ``/health``);
- ``--alive KEY``: at least one liveliness token matches ``<fleet>/alive/KEY`` on the bus
  (``VOA_CONNECT`` / ``VOA_FLEET`` as for every fleet process), e.g. ``robots/*``; with
  ``--security DIR`` it connects as the read-only ``observer`` identity;
- ``--mavlink URL``: a MAVLink HEARTBEAT arrives on that pymavlink connection string.
"""

from __future__ import annotations

import argparse
import sys

from robots.wire.bus import BusOptions, BusSettings
from robots.wire.config import ConfigError, add_options, load
from robots.wire.security import OBSERVER


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--http", help="URL that must answer 200")
    p.add_argument("--alive", help="liveliness key under <fleet>/alive/, e.g. robots/*")
    p.add_argument("--mavlink", help="pymavlink connection string that must hear a HEARTBEAT")
    p.add_argument("--timeout", type=float, default=5.0, help="seconds per check (default 5)")
    add_options(p, BusOptions)


def run(args: argparse.Namespace) -> int:
    if not (args.http or args.alive or args.mavlink):
        print("voa: error: give at least one of --http, --alive, --mavlink", file=sys.stderr)
        return 2
    try:
        bus = load(BusOptions, args).bus(identity=OBSERVER)
    except ConfigError as exc:
        print(f"voa: error: {exc}", file=sys.stderr)
        return 2
    failures = []
    if args.http and not _http(args.http, args.timeout):
        failures.append(f"{args.http} did not answer 200")
    if args.alive and not _alive(bus, args.alive, args.timeout):
        failures.append(f"no liveliness token matches alive/{args.alive}")
    if args.mavlink and not _heartbeat(args.mavlink, args.timeout):
        failures.append(f"no HEARTBEAT on {args.mavlink}")
    for failure in failures:
        print(f"unhealthy: {failure}", file=sys.stderr)
    return 1 if failures else 0


def _http(url: str, timeout: float) -> bool:
    import httpx

    try:
        return httpx.get(url, timeout=timeout).status_code == 200
    except httpx.HTTPError:
        return False


def _alive(settings: BusSettings, key: str, timeout: float) -> bool:
    from robots.wire.bus import open_session

    try:
        with open_session(settings) as bus:
            replies = bus.session.liveliness().get(f"{settings.fleet}/alive/{key}", timeout=timeout)
            return any(getattr(r, "ok", None) is not None for r in replies)
    except Exception:  # any failure to reach the bus means unhealthy
        return False


def _heartbeat(url: str, timeout: float) -> bool:
    from pymavlink import mavutil

    try:
        link = mavutil.mavlink_connection(url, source_system=254)
    except OSError:
        return False
    try:
        return link.wait_heartbeat(timeout=timeout) is not None
    finally:
        link.close()
