"""``voa router``: a Zenoh router for the fleet, started from Python (routing only).

It routes pub/sub, queries and liveliness between the fleet's client sessions; the REST and
storage plugins of ``zenohd`` are not available from the Python wheel. It logs one line per
event to stderr: listening, a robot or coordinator token appearing or going (under
``<fleet>/alive/**``), stopping. SIGTERM or SIGINT: close and exit 0.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from typing import Any

from robots.wire.bus import RouterOptions
from robots.wire.config import ConfigError, add_options, load

log = logging.getLogger("voa.router")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_options(parser, RouterOptions)


def run(args: argparse.Namespace) -> int:
    from robots.wire.arenas import limit_arenas

    limit_arenas()  # before Zenoh's threads exist: a router's memory stays flat over days
    import zenoh

    from robots.wire.bus import open_session

    logging.basicConfig(
        level=logging.INFO, stream=sys.stderr, format="%(asctime)s %(name)s %(message)s"
    )
    try:
        settings = load(RouterOptions, args).bus()
    except ConfigError as exc:
        print(f"voa: error: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()

    def on_signal(signum: int, _frame: Any) -> None:
        log.info("signal %s: stopping", signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)

    def on_token(sample: Any) -> None:
        state = "up" if sample.kind == zenoh.SampleKind.PUT else "gone"
        log.info("token %s %s", sample.key_expr, state)

    try:
        with open_session(settings) as bus:
            bus.subscribe_liveliness(f"{settings.fleet}/alive/**", on_token)
            log.info(
                "router %s listening on %s (fleet %s%s)",
                bus.session.info.zid(),
                ",".join(settings.listen_endpoints()),
                settings.fleet,
                ", mTLS and access control" if settings.identity else "",
            )
            while not stop.wait(0.5):
                pass
    except zenoh.ZError as exc:  # e.g. the port is taken
        log.error("router failure: %s", exc)
        return 1
    log.info("stopped")
    return 0
