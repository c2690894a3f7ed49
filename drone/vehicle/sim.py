"""``voa drone-sim``: the helper drone as a MAVLink vehicle a ground station takes for
ArduCopter SITL (the contract is ``spec/mavlink-vehicle.md``).

The process opens one or more pymavlink links, hands every message that arrives to the
vehicle model (:mod:`drone.vehicle.copter`, through :mod:`drone.vehicle.gcs`), advances the
model on a simulated clock running ``--time-scale`` times wall time, and sends HEARTBEAT at 1 Hz of
wall time on every link, the telemetry each link asked for, and what the vehicle announces.
SIGTERM or SIGINT ends it cleanly within a tick. One log line per event goes to stderr.

Options, each overriding its environment variable ``VOA_DRONE_*``, which overrides the default
(:class:`Settings`; ``voa drone-sim --help`` lists them with their variables and defaults):
``--mavlink URL`` (repeatable, or comma-separated: one link each, e.g. ``tcpin:127.0.0.1:5760``,
SITL's SERIAL0 and the default, or ``udpout:127.0.0.1:14550``), ``--time-scale F``, ``--home
LAT,LON,ALT``, ``--battery-capacity-s S``, ``--charge-rate PCT_PER_MIN`` (disarmed on the
ground within 2 m of home the battery charges this many percent of its capacity per simulated
minute, up to full, and a battery failsafe clears once the charge is above its threshold; 0, the
default, is no charging), ``--sysid N``, ``--prearm-fail TEXT`` (a pre-arm check
that always fails with this text: arming is refused with STATUSTEXT "Arm: TEXT" unless
``ARMING_CHECK`` is 0; for testing a ground station's refusal handling), ``--signing-key FILE``
or ``--security DIR`` (``DIR/mavlink-signing.key``): MAVLink 2 signing with the key of the
passphrase in FILE (:mod:`drone.signing`) — everything sent is signed, and unsigned, badly
signed or replayed messages are dropped without an answer, as ArduPilot drops them, and
counted in the log (at the first, then every 10 s while the counts grow, and at exit).

The vehicle's parameters (``drone/vehicle/params.py``) are ArduCopter's: a ground station sets, for
example, ``SYSID_MYGCS`` (whose heartbeats count for the GCS failsafe, default 255) and
``FS_GCS_ENABLE``; ``SIM_SPEEDUP`` starts at the time scale and changes it live, as in SITL.

Exit status: 0 after SIGTERM/SIGINT, 1 when a link cannot be opened, 2 for bad settings.
Heavy imports (pymavlink, numpy) happen inside :func:`run`, so ``voa --help`` stays fast.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Sequence
from typing import TYPE_CHECKING, Annotated

from pydantic import Field
from pydantic_settings import SettingsConfigDict

from drone.signing import (
    KEY_FILE_NAME,
    SigningKeyError,
    SigningState,
    advance_clock,
    enable_signing,
    key_file_in,
    read_key_file,
)
from robots.wire.config import ConfigError, FleetSettings, Metavar, add_options, load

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
REJECTIONS_LOG_S = 10.0  # how often growing counts of dropped (unsigned, …) messages are logged

Latitude = Annotated[float, Field(ge=-90, le=90)]
Longitude = Annotated[float, Field(ge=-180, le=180)]


class Settings(FleetSettings):
    """The process's configuration: options over ``VOA_DRONE_*`` variables over defaults."""

    model_config = SettingsConfigDict(env_prefix="VOA_DRONE_", frozen=True)

    mavlink: Annotated[tuple[str, ...], Field(min_length=1), Metavar("URL")] = Field(
        DEFAULT_MAVLINK, description="pymavlink connection string, one link each"
    )
    time_scale: Annotated[float, Field(gt=0, le=1000, allow_inf_nan=False), Metavar("F")] = Field(
        1.0, description="simulated seconds per wall second"
    )
    home: Annotated[
        tuple[Latitude, Longitude, Annotated[float, Field(allow_inf_nan=False)]],
        Metavar("LAT,LON,ALT"),
    ] = Field(
        DEFAULT_HOME, description="boot position in degrees and metres AMSL; SITL's by default"
    )
    battery_capacity_s: Annotated[float, Field(gt=0, allow_inf_nan=False), Metavar("SECONDS")] = (
        Field(DEFAULT_BATTERY_CAPACITY_S, description="flight time on a full battery")
    )
    charge_rate: Annotated[float, Field(ge=0, allow_inf_nan=False), Metavar("PCT_PER_MIN")] = Field(
        0.0,
        description="percent of capacity charged per simulated minute while disarmed on "
        "the ground at home (0: no charging)",
    )
    sysid: Annotated[int, Field(ge=1, le=254), Metavar("N")] = Field(
        1, description="MAVLink system id"
    )
    prearm_fail: Annotated[str | None, Metavar("TEXT")] = Field(
        None, description="a pre-arm check that always fails with TEXT, for tests"
    )
    signing_key: Annotated[str | None, Metavar("FILE")] = Field(
        None,
        description="MAVLink 2 signing with the passphrase in FILE (one line): sign all, "
        "drop unsigned messages",
    )
    security: Annotated[str | None, Metavar("DIR")] = Field(
        None, description=f"signing with DIR/{KEY_FILE_NAME} (--signing-key wins)"
    )

    def signing_key_file(self) -> str | None:
        """The passphrase file, if signing is asked for."""
        if self.signing_key:
            return self.signing_key
        return str(key_file_in(self.security)) if self.security else None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_options(parser, Settings)


def run(args: argparse.Namespace) -> int:
    try:
        settings = load(Settings, args)
        key_file = settings.signing_key_file()
        signing = SigningState(read_key_file(key_file)) if key_file else None
    except (ConfigError, SigningKeyError) as exc:
        print(f"voa: error: {exc}", file=sys.stderr)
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
        charge_rate=settings.charge_rate,
        params={"SIM_SPEEDUP": settings.time_scale},
        prearm_fail=settings.prearm_fail,
    )
    links: list[Link] = []
    try:
        for url in settings.mavlink:
            conn = mavutil.mavlink_connection(
                url, source_system=settings.sysid, source_component=COMPONENT_ID
            )
            if signing is not None:
                # The links share one replay record (ArduPilot's rule): a message recorded
                # on one cannot be played back on another.
                enable_signing(conn, signing, link_id=len(links), unix_time=time.time())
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
    if signing is not None:
        log.info("MAVLink signing on (key from %s): unsigned messages are dropped", key_file)
    try:
        _serve(vehicle, Gcs(vehicle, links, time.time), links, stop, signing)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        _close(links)
    if signing is not None:
        log.info("signing: dropped %s", signing.rejections.describe())
    log.info("stopped")
    return 0


def _close(links: Sequence[Link]) -> None:
    for link in links:
        try:
            link.conn.close()
        except OSError:
            pass


def _serve(
    vehicle: Vehicle,
    gcs: Gcs,
    links: Sequence[Link],
    stop: threading.Event,
    signing: SigningState | None = None,
) -> None:
    """The loop: read every link, step the vehicle, send what is due; until ``stop``."""
    import select

    last = time.monotonic()
    next_heartbeat = last
    next_report, reported = last, 0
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
            if signing is not None:
                for link in links:
                    advance_clock(link.conn, time.time())
            gcs.send_heartbeats()
            next_heartbeat += HEARTBEAT_PERIOD_S
            if next_heartbeat <= now:  # fell behind: restart the cadence, do not burst
                next_heartbeat = now + HEARTBEAT_PERIOD_S
        gcs.send_streams(now)
        gcs.send_param_batches()
        # The first drop at once (a ground station with the wrong key shows up straight
        # away), then at most every REJECTIONS_LOG_S while the counts grow.
        if signing is not None and now >= next_report:
            refused = signing.rejections
            if refused.refused != reported:
                reported, next_report = refused.refused, now + REJECTIONS_LOG_S
                log.warning("signing: dropped %s so far", refused.describe())
