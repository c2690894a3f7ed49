"""The dispatcher's pilot: flies one ArduCopter-like vehicle over MAVLink, synchronously.

:class:`Pilot` owns a pymavlink connection and one reader thread. The thread keeps the latest
telemetry, sends the pilot's own HEARTBEAT at 1 Hz and notices link loss; the caller's thread
runs the operations (:meth:`Pilot.arm`, :meth:`Pilot.goto`, …), each bounded in time and
raising a :class:`PilotError` subclass with a readable reason when it cannot complete.

It follows the portable habits of ``spec/mavlink-vehicle.md``: it asks for its own stream
rates, reads the mode from HEARTBEAT rather than trusting an ACK, confirms position targets
(which get no ACK) by watching the vehicle move, resends commands until their COMMAND_ACK
arrives (a bounded number of times) and treats a silent vehicle as a lost link. Positions go
in and out in map metres through :class:`~drone.client.mapframe.MapFrame`.

With :attr:`PilotConfig.signing_key` the link is MAVLink 2 signed (:mod:`drone.signing`): the
pilot signs what it sends and ignores vehicle messages that are not signed with the same key.

Every COMMAND_LONG leaves a :class:`CommandTiming` (hand-over, first send, first ACK) in
:attr:`Pilot.timings` and goes to :attr:`Pilot.on_command`, for the decision-to-ACK budget.
"""

from __future__ import annotations

import logging
import math
import os
import select
import socket
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial
from typing import Any, TypeVar

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from drone.client.mapframe import MapFrame, MapPoint
from drone.frames import Geodetic
from drone.signing import SigningState, advance_clock, enable_signing

log = logging.getLogger("voa.pilot")

Message = Any  # pymavlink's MAVLink_message (untyped)
_T = TypeVar("_T")
_now = time.perf_counter  # one clock for sends, receipts and deadlines

ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
#: SET_POSITION_TARGET_* type_mask: position only (0x0DF8).
POSITION_ONLY = (
    mavlink.POSITION_TARGET_TYPEMASK_VX_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_VY_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_VZ_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
)
POLL_S = 0.05  # how often waits re-check the link, and the reader re-checks its stop flag
MOVING_MPS = 0.3  # closing speed that shows a position target was taken
NEAR_M = 1.0  # a target this close counts as reached when confirming it


class PilotError(Exception):
    """An operation could not be completed; ``reason`` says why in words."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


class LinkLost(PilotError):
    """The vehicle went silent (no HEARTBEAT for the link timeout) or closed the link."""


class PilotTimeout(PilotError):
    """The vehicle answered, but did not do what was asked in time."""


class CommandRejected(PilotError):
    """A COMMAND_ACK other than ACCEPTED."""

    def __init__(self, reason: str, command: int, result: int) -> None:
        super().__init__(reason)
        self.command = command
        self.result = result


class ArmRefused(CommandRejected):
    """Arming FAILED; ``reason`` is the vehicle's STATUSTEXT ("Arm: …") when it sent one."""


class TargetIgnored(PilotError):
    """A position target (which has no ACK) did not make the vehicle move."""


@dataclass(frozen=True)
class PilotConfig:
    """How to reach the vehicle and how patient to be. Times are wall seconds."""

    url: str
    frame: MapFrame
    source_system: int = 200  # not 255: that is what ground stations use
    source_component: int = mavlink.MAV_COMP_ID_MISSIONPLANNER
    target_system: int | None = None  # None: the first autopilot heard
    connect_timeout_s: float = 10.0
    link_timeout_s: float = 3.0
    ack_timeout_s: float = 0.5  # per attempt
    command_attempts: int = 4
    position_hz: float = 10.0
    status_hz: float = 2.0
    #: MAVLink 2 signing key (32 bytes, :func:`drone.signing.read_key_file`); None: unsigned.
    signing_key: bytes | None = field(default=None, repr=False)


@dataclass(frozen=True)
class CommandTiming:
    """One COMMAND_LONG: when it was handed over, first sent and first ACKed (perf_counter)."""

    command: int
    requested_at: float
    sent_at: float
    acked_at: float | None
    result: int | None
    attempts: int

    @property
    def latency_s(self) -> float | None:
        """Hand-over to first COMMAND_ACK, or None when no ACK came."""
        return None if self.acked_at is None else self.acked_at - self.requested_at


@dataclass(frozen=True)
class StatusLine:
    """A STATUSTEXT from the vehicle and when it arrived."""

    at: float
    severity: int
    text: str


def _command_name(command: int) -> str:
    entry = mavlink.enums["MAV_CMD"].get(command)
    return entry.name if entry is not None else f"command {command}"


def _result_name(result: int | None) -> str:
    if result is None:
        return "no ACK"
    return str(mavlink.enums["MAV_RESULT"][result].name).removeprefix("MAV_RESULT_")


def _mavutil() -> Any:
    """pymavlink's mavutil speaking MAVLink 2 (it picks the protocol from the environment)."""
    os.environ["MAVLINK20"] = "1"
    from pymavlink import mavutil

    if mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":  # imported earlier without MAVLINK20
        mavutil.set_dialect("ardupilotmega")
    return mavutil


class Pilot:
    """A MAVLink client flying one vehicle. Construct it to connect; :meth:`close` ends it."""

    def __init__(self, config: PilotConfig) -> None:
        self.config = config
        self.frame = config.frame
        self.timings: deque[CommandTiming] = deque(maxlen=1000)
        self.on_command: Callable[[CommandTiming], None] | None = None
        self._mavutil = _mavutil()
        self._cond = threading.Condition(threading.RLock())
        self._send_lock = threading.Lock()  # pymavlink's sender (sequence numbers) is shared
        self._command_lock = threading.Lock()  # one command in flight: ACKs match by id
        self._stop = threading.Event()
        self._closed: str | None = None
        self._target: tuple[int, int] | None = None
        self._vehicle_type = mavlink.MAV_TYPE_QUADROTOR
        self._heartbeat: Message | None = None
        self._heartbeat_at = 0.0
        self._global: Message | None = None
        self._global_at = 0.0
        self._local: Message | None = None
        self._sys_status: Message | None = None
        self._battery: Message | None = None
        self._home: Geodetic | None = None
        self._texts: deque[StatusLine] = deque(maxlen=100)
        self._acks: deque[tuple[float, Message]] = deque(maxlen=64)
        self._reached: deque[tuple[float, int]] = deque(maxlen=16)
        self._goal: MapPoint | None = None
        try:
            self._conn = self._mavutil.mavlink_connection(
                config.url,
                source_system=config.source_system,
                source_component=config.source_component,
                autoreconnect=False,
                retries=0,
            )
        except OSError as exc:
            raise LinkLost(f"cannot open {config.url}: {exc}") from exc
        self._signing: SigningState | None = None
        if config.signing_key is not None:
            self._signing = SigningState(config.signing_key)
            # Link id 0 on every connection: a new one continues the stream at a later
            # timestamp (the wall clock), so the vehicle takes it for the same sender.
            enable_signing(self._conn, self._signing, 0, time.time(), lock=self._send_lock)
        self._reader = threading.Thread(target=self._read_loop, name="pilot-reader", daemon=True)
        self._reader.start()
        try:
            self._wait(lambda: self._target, config.connect_timeout_s, "", check_link=False)
        except PilotTimeout:
            self.close()
            raise LinkLost(
                f"no vehicle HEARTBEAT on {config.url} within {config.connect_timeout_s:g} s"
                + self._signing_hint()
            ) from None
        if self._signing is None and self._conn.mav.signing.sig_count:
            log.warning(
                "the vehicle on %s signs its messages (MAVLink 2 signing) and this pilot has "
                "no key: a vehicle that checks signatures will ignore every command",
                config.url,
            )
        try:
            self._request_streams()
        except BaseException:
            self.close()
            raise

    def __enter__(self) -> Pilot:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()

    def close(self) -> None:
        """Stop the reader and close the link (idempotent)."""
        self._stop.set()
        if self._reader.is_alive() and self._reader is not threading.current_thread():
            self._reader.join(2.0)
        try:
            self._conn.close()
        except OSError:
            pass
        with self._cond:
            self._closed = self._closed or "closed by the pilot"
            self._cond.notify_all()

    # ------------------------------------------------------------------ state

    @property
    def link_ok(self) -> bool:
        with self._cond:
            return self._link_problem() is None

    @property
    def mode(self) -> str | None:
        """The flight mode name from the latest HEARTBEAT (e.g. "GUIDED")."""
        with self._cond:
            hb = self._heartbeat
        return None if hb is None else str(self._mavutil.mode_string_v10(hb))

    @property
    def armed(self) -> bool:
        with self._cond:
            hb = self._heartbeat
        return hb is not None and bool(hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)

    @property
    def home(self) -> Geodetic | None:
        with self._cond:
            return self._home

    @property
    def statustexts(self) -> list[StatusLine]:
        with self._cond:
            return list(self._texts)

    @property
    def ready(self) -> bool:
        """Ready to arm (SYS_STATUS pre-arm bit), with a position fix and a home."""
        with self._cond:
            return self._prearm_ok() and self._global is not None and self._home is not None

    def position_map(self) -> MapPoint:
        """The latest position as (x, y, altitude) map metres."""
        with self._cond:
            g, local = self._global, self._local
        if g is not None:
            return self.frame.from_global(g.lat, g.lon, g.alt / 1000.0)
        if local is not None:
            return self.frame.from_local_ned(local.x, local.y, local.z)
        raise PilotError("no position from the vehicle yet")

    def battery_remaining(self) -> float | None:
        """Remaining charge in percent (BATTERY_STATUS, else SYS_STATUS), None if unknown."""
        with self._cond:
            for msg in (self._battery, self._sys_status):
                if msg is not None and msg.battery_remaining >= 0:  # −1: not reported
                    return float(msg.battery_remaining)
        return None

    # ------------------------------------------------------------- operations

    def wait_ready(self, timeout: float = 30.0) -> None:
        """Until the vehicle is ready to arm, has a position fix and a home position."""
        deadline = _now() + timeout
        while True:
            with self._cond:
                need_home = self._home is None
            if need_home:  # in case the vehicle set home before our stream request
                try:
                    self.command(
                        mavlink.MAV_CMD_REQUEST_MESSAGE,
                        mavlink.MAVLINK_MSG_ID_HOME_POSITION,
                        attempts=1,
                    )
                except PilotTimeout:
                    pass  # asked again next round
            left = deadline - _now()
            try:
                self._wait(lambda: self.ready or None, min(left, 1.0), "vehicle not ready")
                return
            except PilotTimeout:
                if _now() >= deadline:
                    raise PilotTimeout(self._readiness_reason(timeout)) from None

    def set_mode(self, name: str, timeout: float = 5.0) -> None:
        """Switch mode with MAV_CMD_DO_SET_MODE; done when HEARTBEAT shows the new mode."""
        number = self._mode_number(name)
        with self._cond:
            if self._heartbeat is not None and self._heartbeat.custom_mode == number:
                return
        since = _now()
        try:
            timing: CommandTiming | None = self.command(
                mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, number
            )
        except PilotTimeout:
            timing = None  # no ACK is no verdict: the HEARTBEAT below decides
        if timing is not None and timing.result != ACCEPTED:
            why = self._text_since(since) or _result_name(timing.result)
            raise CommandRejected(f"mode {name}: {why}", timing.command, timing.result or 0)

        self._confirm(lambda hb: hb.custom_mode == number, since, timeout, f"mode {name}")

    def arm(self, timeout: float = 5.0) -> None:
        """Arm (COMPONENT_ARM_DISARM); done when HEARTBEAT shows the vehicle armed."""
        if self.armed:
            return
        since = _now()
        timing = self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
        if timing.result != ACCEPTED:
            why = self._text_since(since, ("Arm", "PreArm"))
            raise ArmRefused(
                why or f"arming refused ({_result_name(timing.result)})",
                timing.command,
                timing.result or 0,
            )
        armed = mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        self._confirm(lambda hb: bool(hb.base_mode & armed), since, timeout, "armed")

    def takeoff(self, alt: float, timeout: float = 60.0, tol: float = 0.5) -> None:
        """Take off to map altitude ``alt`` (NAV_TAKEOFF); done within ``tol`` metres of it."""
        home = self.home
        if home is None:
            raise PilotError("takeoff needs the home position (call wait_ready first)")
        since = _now()
        timing = self.command(
            mavlink.MAV_CMD_NAV_TAKEOFF, *[0.0] * 6, self.frame.alt_above(home.alt_m, alt)
        )
        self._expect_accepted(timing, "takeoff", since)
        self._wait(
            lambda: self._position_after(since, lambda p: p[2] >= alt - tol),
            timeout,
            f"did not climb to {alt:g} m",
        )

    def goto(
        self, x: float, y: float, alt: float, confirm_s: float = 1.0, attempts: int = 3
    ) -> None:
        """Fly to map point (x, y) at map altitude ``alt`` in GUIDED.

        SET_POSITION_TARGET_GLOBAL_INT gets no ACK, so the target counts as taken once a fresh
        position shows the vehicle closing in on it (or there); otherwise it is resent, up to
        ``attempts`` times ``confirm_s`` seconds. Returns without waiting for arrival.
        """
        if self.mode != "GUIDED":
            raise TargetIgnored(f"goto needs GUIDED, the vehicle is in {self.mode}")
        self._goal = (x, y, alt)
        for attempt in range(attempts):
            since = self._send_goal()
            try:
                self._wait(partial(self._closing_in, since), confirm_s, "goto")
                return
            except PilotTimeout:
                log.info("goto (%.1f, %.1f, %.1f): no progress, resend %d", x, y, alt, attempt)
        raise TargetIgnored(
            f"vehicle did not move toward ({x:g}, {y:g}, {alt:g}) after {attempts} targets"
        )

    def wait_arrival(
        self, x: float, y: float, tol: float = 1.0, timeout: float = 120.0, stall_s: float = 3.0
    ) -> None:
        """Until the vehicle is within ``tol`` metres (horizontally) of map point (x, y).

        If it stops closing in for ``stall_s`` seconds short of the point, the last goto target
        is resent (the vehicle may have missed or dropped it).
        """
        deadline = _now() + timeout
        best, best_at, seen = math.inf, _now(), 0.0
        while True:
            left = deadline - _now()
            if left <= 0:
                raise PilotTimeout(f"not at ({x:g}, {y:g}) after {timeout:g} s: {best:.1f} m short")
            seen = self._wait(partial(self._position_time_after, seen), left, "position")
            px, py, _ = self.position_map()
            d = math.hypot(px - x, py - y)
            if d <= tol:
                return
            if d < best - 0.5:
                best, best_at = d, _now()
            elif _now() - best_at > stall_s and self._goal is not None:
                log.info(
                    "no progress toward (%g, %g) for %g s: resending the target", x, y, stall_s
                )
                self._send_goal()
                best_at = _now()

    def land(self, timeout: float = 5.0) -> None:
        """Switch to LAND (NAV_LAND); done when HEARTBEAT shows LAND. See :meth:`wait_landed`."""
        self._mode_command(mavlink.MAV_CMD_NAV_LAND, "LAND", timeout)

    def rtl(self, timeout: float = 5.0) -> None:
        """Return to launch (NAV_RETURN_TO_LAUNCH); done when HEARTBEAT shows RTL."""
        self._mode_command(mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH, "RTL", timeout)

    def wait_landed(self, timeout: float = 120.0) -> None:
        """Until the vehicle has landed and disarmed (LAND and RTL disarm on touchdown)."""
        self._wait(lambda: (not self.armed) or None, timeout, "vehicle did not land and disarm")

    def command(self, command: int, *params: float, attempts: int | None = None) -> CommandTiming:
        """COMMAND_LONG ``command`` (up to 7 params), resent until its first COMMAND_ACK.

        Returns the timing with the ACK's result, whatever it is; raises PilotTimeout when
        no ACK came after ``attempts`` sends, LinkLost when the link went down.
        """
        requested = _now()
        tries = attempts or self.config.command_attempts
        p = [float(v) for v in params] + [0.0] * (7 - len(params))
        with self._command_lock:
            first_sent = 0.0
            for attempt in range(tries):
                with self._cond:
                    self._raise_if_link_lost()
                sent = _now()
                first_sent = first_sent or sent
                # confirmation = attempt number, as MAVLink asks of a resend
                self._send("command_long_send", *self._target_ids(), command, attempt, *p)
                try:
                    acked_at, ack = self._wait(
                        partial(self._ack_since, command, first_sent),
                        self.config.ack_timeout_s,
                        "ack",
                    )
                except PilotTimeout:
                    log.debug("%s: no ACK (attempt %d)", _command_name(command), attempt + 1)
                    continue
                return self._record(
                    CommandTiming(command, requested, first_sent, acked_at, ack.result, attempt + 1)
                )
            self._record(CommandTiming(command, requested, first_sent, None, None, tries))
        raise PilotTimeout(f"{_command_name(command)}: no COMMAND_ACK after {tries} sends")

    # -------------------------------------------------------------- internals

    def _record(self, timing: CommandTiming) -> CommandTiming:
        self.timings.append(timing)
        hook = self.on_command
        if hook is not None:
            hook(timing)
        return timing

    def _target_ids(self) -> tuple[int, int]:
        with self._cond:
            if self._target is None:
                raise LinkLost("no vehicle heard yet")
            return self._target

    def _send(self, method: str, *args: Any) -> None:
        with self._send_lock:
            getattr(self._conn.mav, method)(*args)

    def _send_goal(self) -> float:
        """Send the current goto target; returns the send time."""
        assert self._goal is not None
        g = self.frame.to_global(*self._goal)
        sent = _now()
        self._send(
            "set_position_target_global_int_send",
            0,
            *self._target_ids(),
            mavlink.MAV_FRAME_GLOBAL_INT,  # AMSL: independent of where home happens to be
            POSITION_ONLY,
            g.lat_e7,
            g.lon_e7,
            g.alt_amsl_m,
            *[0.0] * 8,
        )
        return sent

    def _closing_in(self, since: float) -> bool | None:
        """A position newer than ``since`` shows the vehicle at the goal or closing in on it."""
        goal = self._goal
        g = self._global
        if goal is None or g is None or self._global_at <= since:
            return None
        if any(t >= since for t, _ in self._reached):
            return True
        x, y, alt = self.frame.from_global(g.lat, g.lon, g.alt / 1000.0)
        delta = (goal[0] - x, goal[1] - y, goal[2] - alt)
        dist = math.dist(goal, (x, y, alt))
        if dist <= NEAR_M:
            return True
        vel = (g.vy / 100.0, g.vx / 100.0, -g.vz / 100.0)  # east, north, up
        closing = sum(v * d for v, d in zip(vel, delta, strict=True)) / dist
        return closing >= MOVING_MPS or None

    def _position_after(self, since: float, test: Callable[[MapPoint], bool]) -> bool | None:
        g = self._global
        if g is None or self._global_at <= since:
            return None
        return test(self.frame.from_global(g.lat, g.lon, g.alt / 1000.0)) or None

    def _position_time_after(self, since: float) -> float | None:
        return self._global_at if self._global_at > since else None

    def _ack_since(self, command: int, since: float) -> tuple[float, Message] | None:
        for at, ack in self._acks:
            if at >= since and ack.command == command:
                return at, ack
        return None

    def _text_since(
        self, since: float, prefixes: tuple[str, ...] = (), wait_s: float = 0.3
    ) -> str | None:
        """The vehicle's latest STATUSTEXT since ``since`` (starting with a prefix, if given);
        waits ``wait_s`` for it, since it may follow the ACK."""

        def find() -> str | None:
            for line in reversed(self._texts):
                if line.at >= since and (not prefixes or line.text.startswith(prefixes)):
                    return line.text
            return None

        try:
            return self._wait(find, wait_s, "statustext")
        except PilotTimeout:
            return None

    def _expect_accepted(self, timing: CommandTiming, what: str, since: float) -> None:
        if timing.result != ACCEPTED:
            why = self._text_since(since) or _result_name(timing.result)
            raise CommandRejected(f"{what}: {why}", timing.command, timing.result or 0)

    def _mode_command(self, command: int, mode: str, timeout: float) -> None:
        since = _now()
        number = self._mode_number(mode)
        self._expect_accepted(self.command(command), mode, since)

        self._confirm(lambda hb: hb.custom_mode == number, since, timeout, mode)

    def _confirm(
        self, test: Callable[[Message], bool], since: float, timeout: float, what: str
    ) -> None:
        """Until a HEARTBEAT received after ``since`` passes ``test``.

        One is requested at once rather than awaited at 1 Hz: a sped-up simulation can
        auto-disarm an idle copter before the next regular HEARTBEAT would show it armed.
        """
        try:
            self.command(
                mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_HEARTBEAT, attempts=1
            )
        except PilotTimeout:
            pass  # an older vehicle may not answer it; the regular HEARTBEAT will do

        def shown() -> bool | None:
            hb = self._heartbeat
            return (hb is not None and self._heartbeat_at >= since and test(hb)) or None

        self._wait(shown, timeout, f"HEARTBEAT never showed {what}")

    def _mode_number(self, name: str) -> int:
        mapping = self._mavutil.mode_mapping_byname(self._vehicle_type) or {}
        if name not in mapping:
            raise PilotError(f"unknown mode {name!r} for vehicle type {self._vehicle_type}")
        return int(mapping[name])

    def _readiness_reason(self, timeout: float) -> str:
        with self._cond:
            missing = [
                what
                for what, ok in (
                    ("pre-arm checks", self._prearm_ok()),
                    ("a position", self._global is not None),
                    ("home", self._home is not None),
                )
                if not ok
            ]
            last = self._texts[-1].text if self._texts else "no STATUSTEXT"
        return f"vehicle not ready after {timeout:g} s: waiting for {', '.join(missing)} ({last})"

    def _prearm_ok(self) -> bool:
        s = self._sys_status
        return s is not None and bool(
            s.onboard_control_sensors_health & mavlink.MAV_SYS_STATUS_PREARM_CHECK
        )

    def _request_streams(self) -> None:
        """Ask for the telemetry the pilot reads (a vehicle streams nothing unasked).

        SET_MESSAGE_INTERVAL per message; where that is refused or unanswered, the older
        REQUEST_DATA_STREAM for the message's stream (which has no ACK).
        """
        c = self.config
        wanted = (
            (mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, c.position_hz, "POSITION"),
            (mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, c.position_hz, "POSITION"),
            (mavlink.MAVLINK_MSG_ID_SYS_STATUS, c.status_hz, "EXTENDED_STATUS"),
            (mavlink.MAVLINK_MSG_ID_BATTERY_STATUS, c.status_hz, "EXTRA3"),
            (mavlink.MAVLINK_MSG_ID_HOME_POSITION, 0.5, None),
        )
        fallback: dict[str, float] = {}
        for msg_id, hz, stream in wanted:
            try:
                result = self.command(
                    mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz, attempts=2
                ).result
            except PilotTimeout:
                result = None
            if result != ACCEPTED and stream is not None:
                fallback[stream] = max(fallback.get(stream, 0.0), hz)
        for stream, hz in fallback.items():
            stream_id = getattr(mavlink, f"MAV_DATA_STREAM_{stream}")
            log.info("falling back to REQUEST_DATA_STREAM %s at %g Hz", stream, hz)
            self._send(
                "request_data_stream_send", *self._target_ids(), stream_id, max(1, round(hz)), 1
            )

    def _wait(
        self,
        ready: Callable[[], _T | None],
        timeout: float,
        what: str,
        check_link: bool = True,
    ) -> _T:
        """``ready()``'s first non-None value, re-evaluated as messages arrive (lock held)."""
        deadline = _now() + timeout
        with self._cond:
            while True:
                value = ready()
                if value is not None:
                    return value
                if check_link:
                    self._raise_if_link_lost()
                elif self._closed is not None:
                    raise LinkLost(self._closed)
                left = deadline - _now()
                if left <= 0:
                    raise PilotTimeout(f"{what} (after {timeout:g} s)")
                self._cond.wait(min(left, POLL_S))

    def _link_problem(self) -> str | None:
        if self._closed is not None:
            return self._closed
        if self._target is None:
            return "no vehicle heard yet"
        silent = _now() - self._heartbeat_at
        if silent > self.config.link_timeout_s:
            return f"no HEARTBEAT from the vehicle for {silent:.1f} s"
        return None

    def _raise_if_link_lost(self) -> None:
        problem = self._link_problem()
        if problem is not None:
            raise LinkLost(problem)

    # ---------------------------------------------------------- reader thread

    def _read_loop(self) -> None:
        next_beat = 0.0
        while not self._stop.is_set():
            now = _now()
            if now >= next_beat:
                self._send_heartbeat()
                next_beat = now + 1.0
            try:
                readable, _, _ = select.select([self._conn.fd], [], [], POLL_S)
                if readable and self._peer_closed():
                    self._mark_closed("the vehicle closed the connection")
                    return
                while (msg := self._conn.recv_msg()) is not None:
                    self._on_message(msg, _now())
            except (OSError, ValueError) as exc:  # reset, or the descriptor closed under us
                if not self._stop.is_set():
                    self._mark_closed(f"link error: {exc}")
                return

    def _send_heartbeat(self) -> None:
        if self._signing is not None:
            with self._send_lock:
                advance_clock(self._conn, time.time())
        try:
            self._send(
                "heartbeat_send",
                mavlink.MAV_TYPE_GCS,
                mavlink.MAV_AUTOPILOT_INVALID,
                0,
                0,
                mavlink.MAV_STATE_ACTIVE,
            )
        except OSError as exc:
            log.debug("heartbeat not sent: %s", exc)

    def _signing_hint(self) -> str:
        """Why a vehicle that talks may still go unheard: messages dropped for their signing."""
        if self._signing is None:
            return ""
        refused = self._signing.rejections
        if not refused.refused:
            return ""
        return f" (MAVLink signing: dropped {refused.describe()}; same key on the vehicle?)"

    def _peer_closed(self) -> bool:
        """A TCP peer that closed reads as end-of-file (pymavlink would only print it)."""
        sock = getattr(self._conn, "port", None)
        if not isinstance(sock, socket.socket) or sock.type != socket.SOCK_STREAM:
            return False
        try:
            return sock.recv(1, socket.MSG_PEEK) == b""
        except BlockingIOError:
            return False
        except OSError:
            return True

    def _mark_closed(self, reason: str) -> None:
        log.warning("link lost: %s", reason)
        with self._cond:
            self._closed = reason
            self._cond.notify_all()

    def _on_message(self, msg: Message, at: float) -> None:
        kind = msg.get_type()
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        with self._cond:
            if kind == "HEARTBEAT":
                if (
                    msg.type == mavlink.MAV_TYPE_GCS
                    or msg.autopilot == mavlink.MAV_AUTOPILOT_INVALID
                ):
                    return  # another ground station
                wanted = self.config.target_system
                if self._target is None and wanted in (None, src[0]):
                    self._target = src
                    self._vehicle_type = msg.type
                if src != self._target:
                    return
                self._heartbeat, self._heartbeat_at = msg, at
            elif src != self._target:
                return
            elif kind == "COMMAND_ACK":
                if getattr(msg, "target_system", 0) in (0, self.config.source_system):
                    self._acks.append((at, msg))
            elif kind == "GLOBAL_POSITION_INT":
                if msg.lat != 0 or msg.lon != 0:  # zeros until the EKF has a position
                    self._global, self._global_at = msg, at
            elif kind == "LOCAL_POSITION_NED":
                self._local = msg
            elif kind == "SYS_STATUS":
                self._sys_status = msg
            elif kind == "BATTERY_STATUS":
                self._battery = msg
            elif kind == "HOME_POSITION":
                self._home = Geodetic(msg.latitude / 1e7, msg.longitude / 1e7, msg.altitude / 1e3)
            elif kind == "STATUSTEXT":
                self._texts.append(StatusLine(at, msg.severity, msg.text))
            elif kind == "MISSION_ITEM_REACHED":
                self._reached.append((at, msg.seq))
            else:
                return
            self._cond.notify_all()
