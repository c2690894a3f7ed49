"""``voa drone-sim``: the helper drone as a MAVLink vehicle a ground station takes for
ArduCopter SITL (the contract is ``spec/mavlink-vehicle.md``).

The process opens one or more pymavlink links, hands every message that arrives to the
vehicle model (:mod:`drone.vehicle.copter`, through :mod:`drone.vehicle.gcs`), advances the
model on a simulated clock running ``--time-scale`` times wall time, and sends HEARTBEAT at 1 Hz of
wall time on every link, the telemetry each link asked for, and what the vehicle announces.
SIGTERM or SIGINT ends it cleanly within a tick. One log line per event goes to stderr.

Options, each overriding its environment variable, which overrides the default:

- ``--mavlink URL`` / ``VOA_DRONE_MAVLINK``: a pymavlink connection string, such as
  ``tcpin:127.0.0.1:5760`` (SITL's SERIAL0, the default) or ``udpout:127.0.0.1:14550``;
  repeat the option, or comma-separate the variable, for several links.
- ``--time-scale F`` / ``VOA_DRONE_TIME_SCALE``: simulated seconds per wall second (1).
- ``--home LAT,LON,ALT`` / ``VOA_DRONE_HOME``: the boot position in degrees and metres AMSL
  (SITL's -35.363261,149.165230,584).
- ``--battery-capacity-s S`` / ``VOA_DRONE_BATTERY_CAPACITY_S``: flight time on a full
  battery (1200).
- ``--sysid N`` / ``VOA_DRONE_SYSID``: the MAVLink system id (1).
- ``--prearm-fail TEXT`` / ``VOA_DRONE_PREARM_FAIL``: a pre-arm check that always fails with
  this text (arming is refused with STATUSTEXT "Arm: TEXT" unless ``ARMING_CHECK`` is 0);
  for testing a ground station's refusal handling.

The vehicle's parameters (``drone/vehicle/params.py``) are ArduCopter's: a ground station sets, for
example, ``SYSID_MYGCS`` (whose heartbeats count for the GCS failsafe, default 255) and
``FS_GCS_ENABLE``; ``SIM_SPEEDUP`` starts at the time scale and changes it live, as in SITL.

Exit status: 0 after SIGTERM/SIGINT, 1 when a link cannot be opened, 2 for bad settings.
Heavy imports (pymavlink, numpy) happen inside :func:`run`, so ``voa --help`` stays fast.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import signal
import sys
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from drone.vehicle.copter import Vehicle
    from drone.vehicle.gcs import Gcs, Link

log = logging.getLogger("voa.drone-sim")

DEFAULT_MAVLINK = ("tcpin:127.0.0.1:5760",)
DEFAULT_HOME = (-35.363261, 149.165230, 584.0)  # ArduPilot SITL's default location (CMAC)
DEFAULT_BATTERY_CAPACITY_S = 1200.0
TICK_S = 0.01  # the loop wakes at least this often, so ACKs go out within ~10 ms
MAX_WALL_DT_S = 0.5  # a stalled process resumes instead of jumping the simulation ahead
HEARTBEAT_PERIOD_S = 1.0


@dataclass(frozen=True)
class Settings:
    """The process's configuration: options over environment variables over defaults."""

    mavlink: tuple[str, ...] = DEFAULT_MAVLINK
    time_scale: float = 1.0
    home: tuple[float, float, float] = DEFAULT_HOME
    battery_capacity_s: float = DEFAULT_BATTERY_CAPACITY_S
    sysid: int = 1
    prearm_fail: str | None = None

    def __post_init__(self) -> None:
        if not self.mavlink or any(not url.strip() for url in self.mavlink):
            raise ValueError("--mavlink needs at least one non-empty connection string")
        if not (math.isfinite(self.time_scale) and 0 < self.time_scale <= 1000):
            raise ValueError(f"--time-scale must be in (0, 1000], got {self.time_scale}")
        lat, lon, alt = self.home
        if not (-90 <= lat <= 90 and -180 <= lon <= 180 and math.isfinite(alt)):
            raise ValueError(f"--home is not a position: {self.home}")
        if not (math.isfinite(self.battery_capacity_s) and self.battery_capacity_s > 0):
            raise ValueError(
                f"--battery-capacity-s must be positive, got {self.battery_capacity_s}"
            )
        if not 1 <= self.sysid <= 254:
            raise ValueError(f"--sysid must be 1…254, got {self.sysid}")

    @classmethod
    def from_sources(cls, args: argparse.Namespace, environ: Mapping[str, str]) -> Settings:
        """Resolve each setting: the option if given, else ``VOA_DRONE_*``, else the default."""

        def pick(option: Any, variable: str) -> Any:
            if option is not None:
                return option
            value = environ.get(variable, "").strip()
            return value or None

        urls = pick(args.mavlink, "VOA_DRONE_MAVLINK")
        if isinstance(urls, str):
            urls = [u.strip() for u in urls.split(",")]
        home = pick(args.home, "VOA_DRONE_HOME")
        scale = pick(args.time_scale, "VOA_DRONE_TIME_SCALE")
        battery = pick(args.battery_capacity_s, "VOA_DRONE_BATTERY_CAPACITY_S")
        sysid = pick(args.sysid, "VOA_DRONE_SYSID")
        prearm_fail = pick(getattr(args, "prearm_fail", None), "VOA_DRONE_PREARM_FAIL")
        try:
            return cls(
                mavlink=tuple(urls) if urls else DEFAULT_MAVLINK,
                time_scale=1.0 if scale is None else float(scale),
                home=DEFAULT_HOME if home is None else _parse_home(home),
                battery_capacity_s=DEFAULT_BATTERY_CAPACITY_S
                if battery is None
                else float(battery),
                sysid=1 if sysid is None else int(sysid),
                prearm_fail=prearm_fail,
            )
        except (TypeError, ValueError) as exc:
            raise ValueError(str(exc)) from exc


def _parse_home(text: str) -> tuple[float, float, float]:
    parts = [p.strip() for p in str(text).split(",")]
    if len(parts) != 3:
        raise ValueError(f"--home wants LAT,LON,ALT, got {text!r}")
    lat, lon, alt = (float(p) for p in parts)
    return lat, lon, alt


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--mavlink",
        action="append",
        metavar="URL",
        help="pymavlink connection string, repeatable (default tcpin:127.0.0.1:5760; "
        "env VOA_DRONE_MAVLINK, comma-separated)",
    )
    parser.add_argument(
        "--time-scale",
        type=float,
        metavar="F",
        help="simulated seconds per wall second (default 1; env VOA_DRONE_TIME_SCALE)",
    )
    parser.add_argument(
        "--home",
        metavar="LAT,LON,ALT",
        help="boot position in degrees and metres AMSL (default SITL's "
        "-35.363261,149.165230,584; env VOA_DRONE_HOME)",
    )
    parser.add_argument(
        "--battery-capacity-s",
        type=float,
        metavar="SECONDS",
        help="flight time on a full battery (default 1200; env VOA_DRONE_BATTERY_CAPACITY_S)",
    )
    parser.add_argument(
        "--sysid", type=int, metavar="N", help="MAVLink system id (default 1; env VOA_DRONE_SYSID)"
    )
    parser.add_argument(
        "--prearm-fail",
        metavar="TEXT",
        help="a pre-arm check that always fails with TEXT, for tests (env VOA_DRONE_PREARM_FAIL)",
    )


def run(args: argparse.Namespace) -> int:
    try:
        settings = Settings.from_sources(args, os.environ)
    except ValueError as exc:
        print(f"voa drone-sim: error: {exc}", file=sys.stderr)
        return 2
    logging.basicConfig(stream=sys.stderr, format="%(asctime)s %(name)s: %(message)s")
    log.setLevel(logging.INFO)
    # pymavlink chooses MAVLink 1 or 2 when mavutil is first imported.
    os.environ["MAVLINK20"] = "1"
    from pymavlink import mavutil

    from drone.frames import Geodetic
    from drone.vehicle.copter import Vehicle
    from drone.vehicle.gcs import COMPONENT_ID, Gcs, Link

    vehicle = Vehicle(
        Geodetic(*settings.home),
        sysid=settings.sysid,
        battery_capacity_s=settings.battery_capacity_s,
        params={"SIM_SPEEDUP": settings.time_scale},
        prearm_fail=settings.prearm_fail,
    )
    links: list[Link] = []
    try:
        for url in settings.mavlink:
            conn = mavutil.mavlink_connection(
                url, source_system=settings.sysid, source_component=COMPONENT_ID
            )
            links.append(Link(url, conn))
            log.info("link %s open", url)
    except Exception as exc:  # pymavlink raises whatever its transport raises
        log.error("cannot open %s: %s", url, exc)
        _close(links)
        return 1

    stop = threading.Event()
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGTERM, signal.SIGINT)}
    log.info(
        "vehicle %d at %.6f,%.6f,%.1f, time scale %g",
        settings.sysid,
        *settings.home,
        settings.time_scale,
    )
    try:
        _serve(vehicle, Gcs(vehicle, links, time.time), links, stop)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        _close(links)
    log.info("stopped")
    return 0


def _close(links: Sequence[Link]) -> None:
    for link in links:
        try:
            link.conn.close()
        except OSError:
            pass


def _serve(vehicle: Vehicle, gcs: Gcs, links: Sequence[Link], stop: threading.Event) -> None:
    """The loop: read every link, step the vehicle, send what is due; until ``stop``."""
    import select

    last = time.monotonic()
    next_heartbeat = last
    while not stop.is_set():
        try:
            select.select([link.fileno() for link in links], [], [], TICK_S)
        except (OSError, ValueError):  # a descriptor changed under us (TCP client left)
            time.sleep(TICK_S)
        for link in links:
            for msg in link.receive():
                gcs.handle(link, msg)
        now = time.monotonic()
        wall_dt = min(now - last, MAX_WALL_DT_S)
        last = now
        # SIM_SPEEDUP is SITL's own knob; it starts at --time-scale and may be changed live.
        scale = min(max(vehicle.params["SIM_SPEEDUP"], 0.01), 1000.0)
        gcs.publish(vehicle.step(wall_dt * scale, link_dt=wall_dt))
        gcs.after_change()
        if now >= next_heartbeat:
            gcs.send_heartbeats()
            next_heartbeat += HEARTBEAT_PERIOD_S
            if next_heartbeat <= now:  # fell behind: restart the cadence, do not burst
                next_heartbeat = now + HEARTBEAT_PERIOD_S
        gcs.send_streams(now)
        gcs.send_param_batches()
