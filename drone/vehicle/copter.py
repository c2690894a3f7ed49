"""The simulated copter: ArduCopter's modes, arming, commands, failsafes and motion, no I/O.

The model is what ``spec/mavlink-vehicle.md`` says ArduCopter SITL does, reduced to a point
mass: the process shell (``drone/vehicle/sim.py``) turns MAVLink messages into calls on
:class:`Vehicle`, advances it with :meth:`Vehicle.step` on the simulated clock, and sends what
the calls and steps report (:class:`Outcome`, :class:`StatusText`, :class:`WaypointReached`).

Frames: the position is (north, east, down) metres from the EKF origin — where the vehicle
booted — as LOCAL_POSITION_NED reports it; home starts there and moves to the arming spot on
each arming unless a ground station set it. The ground is flat at the origin's altitude.
Times are simulated seconds, except ``link_dt`` in :meth:`Vehicle.step`, which is wall time.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from enum import Enum, IntEnum

import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from drone.frames import Geodetic, geodetic_to_ned, ned_to_geodetic
from drone.vehicle import kinematics
from drone.vehicle.params import Params

FloatArray = NDArray[np.float64]

ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
DENIED = mavlink.MAV_RESULT_DENIED
UNSUPPORTED = mavlink.MAV_RESULT_UNSUPPORTED
FAILED = mavlink.MAV_RESULT_FAILED


class Mode(IntEnum):
    """ArduCopter flight-mode numbers (HEARTBEAT ``custom_mode``) the mock implements."""

    STABILIZE = 0
    ALT_HOLD = 2
    AUTO = 3
    GUIDED = 4
    LOITER = 5
    RTL = 6
    LAND = 9
    POSHOLD = 16
    BRAKE = 17


#: Modes that need a position estimate; HEARTBEAT flags them with GUIDED_ENABLED.
POSITION_MODES = frozenset(
    {Mode.AUTO, Mode.GUIDED, Mode.LOITER, Mode.RTL, Mode.POSHOLD, Mode.BRAKE}
)
ARMABLE_MODES = frozenset({Mode.STABILIZE, Mode.ALT_HOLD, Mode.GUIDED, Mode.LOITER, Mode.POSHOLD})
#: Modes whose NAV_TAKEOFF navigates by itself (ALT_HOLD needs param3 = pilot navigates).
TAKEOFF_MODES = frozenset({Mode.GUIDED, Mode.LOITER, Mode.POSHOLD})

#: COMPONENT_ARM_DISARM param2 values that skip the checks (ArduPilot's magic numbers).
FORCE_ARM = 2989.0
FORCE_DISARM = 21196.0

READY_AFTER_S = 2.0  # simulated boot time until the EKF has a position
GRAVITY = 9.80665
YAW_RATE_MAX = math.radians(90.0)
MAX_SUBSTEP_S = 0.02  # keeps the controller accurate at large time-scales
ARRIVAL_SPEED = 0.3  # m/s: "stopped" for the arrival checks
LEG_RADIUS = 0.1  # m: arrival radius of internal legs (takeoff, RTL)
GROUND_IDLE_DRAIN = 0.1  # fraction of the hover current drawn armed on the ground
BATTERY_FULL_V, BATTERY_EMPTY_V = 12.6, 10.2  # a 3S LiPo, linear in remaining charge
CHARGER_RADIUS_M = 2.0  # horizontal distance from home within which a landed vehicle charges

_TERMINATE = "terminate"
_FailsafeAction = Mode | str | None
#: FS_GCS_ENABLE / BATT_FS_*_ACT values → action. SmartRTL and DO_LAND_START fall back to
#: RTL as they do in ArduCopter without a SmartRTL path or a mission.
GCS_FAILSAFE_ACTIONS: dict[int, _FailsafeAction] = {
    1: Mode.RTL,
    2: Mode.RTL,
    3: Mode.RTL,
    4: Mode.LAND,
    5: Mode.LAND,
    6: Mode.RTL,
    7: Mode.BRAKE,
}
BATTERY_FAILSAFE_ACTIONS: dict[int, _FailsafeAction] = {
    1: Mode.LAND,
    2: Mode.RTL,
    3: Mode.RTL,
    4: Mode.LAND,
    5: _TERMINATE,
    6: Mode.RTL,
    7: Mode.BRAKE,
}

_GLOBAL_AMSL = {mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT}
_GLOBAL_RELATIVE = {
    mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
    mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
}
_GLOBAL_TERRAIN = {mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT, mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT}
GLOBAL_FRAMES = frozenset(_GLOBAL_AMSL | _GLOBAL_RELATIVE | _GLOBAL_TERRAIN)
_BODY = {mavlink.MAV_FRAME_BODY_NED, mavlink.MAV_FRAME_BODY_OFFSET_NED}
_LOCAL_OFFSET = {mavlink.MAV_FRAME_LOCAL_OFFSET_NED, *_BODY}


class Phase(Enum):
    """What the position controller is doing."""

    GROUND = "ground"  # landed: nothing moves
    HOLD = "hold"  # hovering on a point
    GOTO = "goto"  # GUIDED flight to a point; reports MISSION_ITEM_REACHED
    VELOCITY = "velocity"  # GUIDED velocity command
    TAKEOFF = "takeoff"
    LAND = "land"
    RTL_CLIMB = "rtl-climb"
    RTL_RETURN = "rtl-return"
    RTL_LOITER = "rtl-loiter"
    RTL_DESCEND = "rtl-descend"  # to RTL_ALT_FINAL when it is not 0
    FALL = "fall"  # disarmed in the air


@dataclass(frozen=True)
class StatusText:
    """A STATUSTEXT to broadcast (MAV_SEVERITY, at most 50 characters)."""

    severity: int
    text: str


@dataclass(frozen=True)
class WaypointReached:
    """A MISSION_ITEM_REACHED to broadcast."""

    seq: int


Event = StatusText | WaypointReached


@dataclass(frozen=True)
class Outcome:
    """The MAV_RESULT of a command and what to announce with it."""

    result: int
    events: tuple[Event, ...] = ()


@dataclass(frozen=True)
class Command:
    """A COMMAND_LONG or COMMAND_INT, normalised.

    ``x, y, z`` are param5–7 of a COMMAND_LONG (degrees for a location) or the x, y, z of a
    COMMAND_INT (degrees·1e7 for a global frame); ``frame`` is None for a COMMAND_LONG.
    """

    command: int
    params: tuple[float, float, float, float]
    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    frame: int | None = None

    def latlon(self) -> tuple[float, float]:
        """The location's latitude and longitude in degrees."""
        if self.frame is None:
            return float(self.x), float(self.y)
        return self.x / 1e7, self.y / 1e7


def _warning(text: str) -> StatusText:
    return StatusText(mavlink.MAV_SEVERITY_WARNING, text)


def _info(text: str) -> StatusText:
    return StatusText(mavlink.MAV_SEVERITY_INFO, text)


def _wrap_pi(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


class Vehicle:
    """One copter: state, command handlers and :meth:`step`. Not thread-safe."""

    def __init__(
        self,
        home: Geodetic,
        *,
        sysid: int = 1,
        battery_capacity_s: float = 1200.0,
        charge_rate: float = 0.0,
        params: Mapping[str, float] | None = None,
        ready_after_s: float = READY_AFTER_S,
        prearm_fail: str | None = None,
    ) -> None:
        if not battery_capacity_s > 0:
            raise ValueError(f"battery capacity must be positive seconds, got {battery_capacity_s}")
        if not (math.isfinite(charge_rate) and charge_rate >= 0):
            raise ValueError(f"charge rate must be finite and >= 0 %/min, got {charge_rate}")
        self.params = Params({"SYSID_THISMAV": sysid, **(params or {})})
        self.origin = home
        self.home = home
        self.home_set = False
        self.home_locked = False  # a ground station set home: arming no longer moves it
        self.time_s = 0.0
        self.mode = Mode.STABILIZE
        self.armed = False
        self.landed = True
        self.phase = Phase.GROUND
        self.pos = np.zeros(3)
        self.vel = np.zeros(3)
        self.accel = np.zeros(3)
        self.yaw = 0.0
        self.yaw_rate = 0.0
        self.consumed_mah = 0.0
        # 0 none, 1 low, 2 critical; latched, as in ArduPilot, except by charging at home.
        self.battery_failsafe = 0
        self.gcs_failsafe = False
        self.battery_capacity_s = float(battery_capacity_s)
        #: Percent of capacity gained per simulated minute on the charger (0: no charger).
        self.charge_rate = float(charge_rate)
        self._ready_after_s = ready_after_s
        #: A pre-arm check that always fails with this text (to test refusals).
        self.prearm_fail = prearm_fail
        self._target = np.zeros(3)
        self._vel_cmd = np.zeros(3)
        self._vel_cmd_time = 0.0
        self._speed_override: dict[str, float] = {}  # DO_CHANGE_SPEED in GUIDED: xy, up, down
        self._loiter_until = 0.0
        self._landed_since = 0.0
        self._gcs_seen = False
        self._gcs_silence_s = 0.0
        self._ekf_has_origin = False
        self._handlers: dict[int, Callable[[Command], Outcome]] = {
            mavlink.MAV_CMD_DO_SET_MODE: self._cmd_set_mode,
            mavlink.MAV_CMD_COMPONENT_ARM_DISARM: self._cmd_arm_disarm,
            mavlink.MAV_CMD_NAV_TAKEOFF: self._cmd_takeoff,
            mavlink.MAV_CMD_NAV_LAND: lambda _: self.set_mode(Mode.LAND),
            mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH: lambda _: self.set_mode(Mode.RTL),
            mavlink.MAV_CMD_DO_REPOSITION: self._cmd_reposition,
            mavlink.MAV_CMD_DO_SET_HOME: self._cmd_set_home,
            mavlink.MAV_CMD_DO_CHANGE_SPEED: self._cmd_change_speed,
        }

    # ----------------------------------------------------------------- derived state

    @property
    def ready(self) -> bool:
        """The EKF has a position (the simulated boot is over)."""
        return self.time_s >= self._ready_after_s

    @property
    def location(self) -> Geodetic:
        return ned_to_geodetic(self.pos, self.origin)

    @property
    def home_ned(self) -> FloatArray:
        return geodetic_to_ned(self.home, self.origin)

    @property
    def alt_above_home(self) -> float:
        return self.origin.alt_m - float(self.pos[2]) - self.home.alt_m

    @property
    def heading_deg(self) -> float:
        return math.degrees(self.yaw) % 360.0

    @property
    def capacity_mah(self) -> float:
        return max(self.params["BATT_CAPACITY"], 1.0)

    @property
    def battery_remaining(self) -> float:
        """Remaining charge, 0…1."""
        return max(0.0, 1.0 - self.consumed_mah / self.capacity_mah)

    @property
    def battery_voltage(self) -> float:
        return BATTERY_EMPTY_V + (BATTERY_FULL_V - BATTERY_EMPTY_V) * self.battery_remaining

    @property
    def on_charger(self) -> bool:
        """Disarmed on the ground within ``CHARGER_RADIUS_M`` of home, with a charger there
        (``charge_rate`` > 0)."""
        if self.charge_rate <= 0 or self.armed or not self.landed:
            return False
        north, east, _ = self.pos - self.home_ned
        return math.hypot(north, east) <= CHARGER_RADIUS_M

    @property
    def charging(self) -> bool:
        """On the charger and not yet full."""
        return self.consumed_mah > 0 and self.on_charger

    @property
    def battery_current_a(self) -> float:
        """The current drawn, in A; negative while charging."""
        if self.charging:
            return -self.capacity_mah * self.charge_rate / 100.0 / 60.0 * 3.6  # mAh/s → A
        if not self.armed:
            return 0.0
        hover = self.capacity_mah * 3.6 / self.battery_capacity_s  # mAh over s → A
        return hover * (GROUND_IDLE_DRAIN if self.landed else 1.0)

    @property
    def flight_time_left_s(self) -> float:
        return self.battery_remaining * self.battery_capacity_s

    @property
    def system_status(self) -> int:
        if self.gcs_failsafe or self.battery_failsafe:
            return mavlink.MAV_STATE_CRITICAL
        return mavlink.MAV_STATE_STANDBY if self.landed else mavlink.MAV_STATE_ACTIVE

    @property
    def base_mode(self) -> int:
        flags = (
            mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
            | mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        )
        if self.mode in POSITION_MODES:
            flags |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
        if self.armed:
            flags |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        return flags

    @property
    def landed_state(self) -> int:
        if self.landed:
            return mavlink.MAV_LANDED_STATE_ON_GROUND
        if self.phase is Phase.TAKEOFF:
            return mavlink.MAV_LANDED_STATE_TAKEOFF
        if self.phase is Phase.LAND:
            return mavlink.MAV_LANDED_STATE_LANDING
        return mavlink.MAV_LANDED_STATE_IN_AIR

    def prearm_failure(self) -> str | None:
        """Why the pre-arm checks fail now (the text after "Arm: "), or None when the vehicle
        is ready to arm (SYS_STATUS's PREARM_CHECK bit). The mode is checked at arming."""
        if not self.ready:
            return "AHRS: EKF3 waiting for GPS config data"
        if self.params["ARMING_CHECK"] != 0 and self.battery_failsafe:
            return "Battery failsafe"
        if self.params["ARMING_CHECK"] != 0 and self.prearm_fail:
            return self.prearm_fail
        return None

    # ------------------------------------------------------------------ speed limits

    def _speed(self, key: str, param: str, floor: float = 0.2) -> float:
        return self._speed_override.get(key) or max(self.params[param] / 100.0, floor)

    @property
    def _v_xy(self) -> float:
        if self.phase is Phase.RTL_RETURN and self.params["RTL_SPEED"] > 0:
            return max(self.params["RTL_SPEED"] / 100.0, 0.2)
        return self._speed("xy", "WPNAV_SPEED")

    @property
    def _a_xy(self) -> float:
        return max(self.params["WPNAV_ACCEL"] / 100.0, 0.5)

    @property
    def _a_z(self) -> float:
        return max(self.params["WPNAV_ACCEL_Z"] / 100.0, 0.5)

    def _land_speed(self) -> float:
        """LAND descent speed: fast down to LAND_ALT_LOW, then LAND_SPEED."""
        if -float(self.pos[2]) > self.params["LAND_ALT_LOW"] / 100.0:
            high = self.params["LAND_SPEED_HIGH"]
            return max(high / 100.0, 0.3) if high > 0 else self._speed("down", "WPNAV_SPEED_DN")
        return max(self.params["LAND_SPEED"] / 100.0, 0.3)

    # --------------------------------------------------------------------- frames

    def down_for_alt(self, alt_above_home: float) -> float:
        """The NED down coordinate of an altitude above home."""
        return self.origin.alt_m - (self.home.alt_m + alt_above_home)

    def location_to_ned(self, lat: float, lon: float, alt: float, frame: int) -> FloatArray | None:
        """A global-frame location as NED from the origin, or None for another frame.

        Terrain altitudes are above the flat ground, which is at the origin's altitude.
        """
        if frame in _GLOBAL_AMSL:
            amsl = alt
        elif frame in _GLOBAL_RELATIVE:
            amsl = self.home.alt_m + alt
        elif frame in _GLOBAL_TERRAIN:
            amsl = self.origin.alt_m + alt
        else:
            return None
        if not -90.0 <= lat <= 90.0 or not -180.0 <= lon <= 180.0:
            return None
        return geodetic_to_ned(Geodetic(lat, lon, amsl), self.origin)

    def _body_to_ned(self, v: FloatArray) -> FloatArray:
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]])

    def local_to_ned(self, xyz: FloatArray, frame: int) -> FloatArray | None:
        """A SET_POSITION_TARGET_LOCAL_NED position as NED from the origin, or None."""
        if frame == mavlink.MAV_FRAME_LOCAL_NED:
            return np.asarray(xyz, dtype=np.float64).copy()
        if frame in _LOCAL_OFFSET:
            offset = self._body_to_ned(xyz) if frame in _BODY else np.asarray(xyz, dtype=float)
            return self.pos + offset
        return None

    def local_velocity_to_ned(self, vel: FloatArray, frame: int) -> FloatArray | None:
        if frame in (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_OFFSET_NED):
            return np.asarray(vel, dtype=np.float64).copy()
        if frame in _BODY:
            return self._body_to_ned(vel)
        return None

    # ---------------------------------------------------------------------- modes

    def set_mode(self, number: int) -> Outcome:
        """Switch flight mode as ArduCopter's ``Copter::set_mode`` would (ACCEPTED/FAILED)."""
        try:
            mode = Mode(number)
        except ValueError:
            return Outcome(FAILED, (_warning(f"No such mode {number}"),))
        if mode is self.mode:
            return Outcome(ACCEPTED)
        if mode in POSITION_MODES and not self.ready:
            return Outcome(
                FAILED, (_warning(f"Mode change to {mode.name} failed: requires position"),)
            )
        if mode is Mode.AUTO:
            # The mock has no mission engine; ArduCopter refuses AUTO without a mission too.
            return Outcome(FAILED, (_warning("Mode change to AUTO failed: init failed"),))
        self.mode = mode
        self._speed_override.clear()
        if self.landed or not self.armed:
            return Outcome(ACCEPTED)
        if mode is Mode.LAND:
            self._start_land()
        elif mode is Mode.RTL:
            self._start_rtl()
        else:
            self._hold_at(self._stopping_point())
        return Outcome(ACCEPTED)

    def _stopping_point(self) -> FloatArray:
        xy = kinematics.stopping_point(self.pos[:2], self.vel[:2], self._a_xy)
        z = kinematics.stopping_point(self.pos[2:], self.vel[2:], self._a_z)
        return np.array([xy[0], xy[1], min(float(z[0]), 0.0)])

    def _hold_at(self, point: FloatArray) -> None:
        self._target = point
        self.phase = Phase.HOLD

    def _start_land(self) -> None:
        self._target = self._stopping_point()
        self.phase = Phase.LAND

    def _start_rtl(self) -> None:
        climb_min = self.params["RTL_CLIMB_MIN"] / 100.0
        return_alt = max(self.alt_above_home + climb_min, self.params["RTL_ALT"] / 100.0)
        self._target = self._stopping_point()
        self._target[2] = min(self.down_for_alt(return_alt), self._target[2])
        self.phase = Phase.RTL_CLIMB

    # ------------------------------------------------------------- arm and disarm

    def arm(self, force: bool = False) -> Outcome:
        if self.armed:
            return Outcome(ACCEPTED)
        reason = "Mode not armable" if self.mode not in ARMABLE_MODES else None
        if reason is None and not force:  # forcing (2989) skips the checks, not the mode
            reason = self.prearm_failure()
        if reason is not None:
            return Outcome(FAILED, (StatusText(mavlink.MAV_SEVERITY_CRITICAL, f"Arm: {reason}"),))
        self.armed = True
        self._landed_since = self.time_s
        if self.ready and not self.home_locked:
            self.home = self.location  # ArduCopter resets home to the arming spot
            self.home_set = True
        return Outcome(ACCEPTED, (_info("Arming motors"),))

    def disarm(self, force: bool = False) -> Outcome:
        if not self.armed:
            return Outcome(ACCEPTED)
        if not self.landed and not force:
            return Outcome(FAILED)  # ArduCopter refuses a GCS disarm while flying
        return Outcome(ACCEPTED, self._disarm())

    def _disarm(self) -> tuple[Event, ...]:
        self.armed = False
        if not self.landed:
            self.phase = Phase.FALL
        return (_info("Disarming motors"),)

    # ---------------------------------------------------------- guided navigation

    def takeoff(self, alt_above_home: float, pilot_navigates: bool = False) -> Outcome:
        """NAV_TAKEOFF: climb to ``alt_above_home`` metres (FAILED unless it can)."""
        allowed = self.mode in TAKEOFF_MODES or (self.mode is Mode.ALT_HOLD and pilot_navigates)
        if (
            not self.armed
            or not self.landed
            or not allowed
            or not math.isfinite(alt_above_home)
            or alt_above_home <= self.alt_above_home
        ):
            return Outcome(FAILED)
        self.landed = False
        self._target = np.array([self.pos[0], self.pos[1], self.down_for_alt(alt_above_home)])
        self.phase = Phase.TAKEOFF
        return Outcome(ACCEPTED)

    def goto(self, target_ned: FloatArray) -> bool:
        """A GUIDED position target; False (ignored) outside GUIDED. On the ground the target
        is accepted but, as in ArduCopter, nothing moves until a takeoff."""
        if self.mode is not Mode.GUIDED:
            return False
        if self.armed and not self.landed:
            self._target = np.array([target_ned[0], target_ned[1], min(float(target_ned[2]), 0.0)])
            self.phase = Phase.GOTO
        return True

    def set_velocity(self, vel_ned: FloatArray) -> bool:
        """A GUIDED velocity target (m/s NED), held for GUID_TIMEOUT seconds."""
        if self.mode is not Mode.GUIDED:
            return False
        if self.armed and not self.landed:
            self._vel_cmd = np.asarray(vel_ned, dtype=np.float64).copy()
            self._vel_cmd_time = self.time_s
            self.phase = Phase.VELOCITY
        return True

    def set_home(self, home: Geodetic) -> None:
        self.home = home
        self.home_set = True
        self.home_locked = True

    # ------------------------------------------------------------------- commands

    def handle_command(self, cmd: Command) -> Outcome:
        """A COMMAND_LONG/INT addressed to the vehicle; unknown commands are UNSUPPORTED."""
        handler = self._handlers.get(cmd.command)
        return handler(cmd) if handler else Outcome(UNSUPPORTED)

    def _cmd_set_mode(self, cmd: Command) -> Outcome:
        if not int(cmd.params[0]) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return Outcome(DENIED)  # only custom (ArduPilot) mode numbers are understood
        return self.set_mode(int(cmd.params[1]))

    def _cmd_arm_disarm(self, cmd: Command) -> Outcome:
        p1, p2 = cmd.params[0], cmd.params[1]
        if p1 == 1.0:
            return self.arm(force=p2 == FORCE_ARM)
        if p1 == 0.0:
            return self.disarm(force=p2 == FORCE_DISARM)
        return Outcome(DENIED)

    def _cmd_takeoff(self, cmd: Command) -> Outcome:
        if cmd.frame is not None and cmd.frame not in _GLOBAL_RELATIVE:
            return Outcome(DENIED)
        return self.takeoff(float(cmd.z), pilot_navigates=cmd.params[2] != 0)

    def _cmd_reposition(self, cmd: Command) -> Outcome:
        if cmd.frame is None:
            # The contract (spec/mavlink-vehicle.md) has DO_REPOSITION as COMMAND_INT only.
            return Outcome(UNSUPPORTED)
        change_mode = int(cmd.params[1]) & mavlink.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE
        if self.mode is not Mode.GUIDED and not change_mode:
            return Outcome(DENIED)
        lat, lon = cmd.latlon()
        alt = float(cmd.z)
        if not math.isfinite(alt):
            alt = self.alt_above_home if cmd.frame in _GLOBAL_RELATIVE else self.location.alt_m
        # ArduPilot's Location::sanitize: 0,0 or a relative altitude of 0 are not a place.
        if (cmd.x == 0 and cmd.y == 0) or (alt == 0 and cmd.frame in _GLOBAL_RELATIVE):
            return Outcome(DENIED)
        target = self.location_to_ned(lat, lon, alt, cmd.frame)
        if target is None:
            return Outcome(DENIED)
        events: tuple[Event, ...] = ()
        if self.mode is not Mode.GUIDED:
            changed = self.set_mode(Mode.GUIDED)
            if changed.result != ACCEPTED:
                return Outcome(FAILED, changed.events)
            events = changed.events
        self.goto(target)
        return Outcome(ACCEPTED, events)

    def _cmd_set_home(self, cmd: Command) -> Outcome:
        if cmd.params[0] == 1.0:
            if not self.ready:
                return Outcome(FAILED)
            self.set_home(self.location)
            return Outcome(ACCEPTED)
        lat, lon = cmd.latlon()
        if (cmd.x == 0 and cmd.y == 0) or not (-90 <= lat <= 90 and -180 <= lon <= 180):
            return Outcome(DENIED)
        frame = mavlink.MAV_FRAME_GLOBAL if cmd.frame is None else cmd.frame
        ned = self.location_to_ned(lat, lon, float(cmd.z), frame)
        if ned is None:
            return Outcome(DENIED)
        self.set_home(ned_to_geodetic(ned, self.origin))
        return Outcome(ACCEPTED)

    def _cmd_change_speed(self, cmd: Command) -> Outcome:
        kind, speed = cmd.params[0], cmd.params[1]
        if self.mode is not Mode.GUIDED or not speed > 0:
            return Outcome(FAILED)
        key = "down" if kind > 2.9 else "up" if kind > 1.9 else "xy"
        self._speed_override[key] = float(speed)
        return Outcome(ACCEPTED)

    # ------------------------------------------------------------------- GCS link

    def gcs_heartbeat(self, sysid: int) -> bool:
        """A HEARTBEAT arrived from ``sysid``; True if it is our GCS (SYSID_MYGCS)."""
        if sysid != int(self.params["SYSID_MYGCS"]):
            return False
        self._gcs_seen = True
        self._gcs_silence_s = 0.0
        return True

    # ----------------------------------------------------------------------- step

    def step(self, dt: float, link_dt: float | None = None) -> list[Event]:
        """Advance the simulation by ``dt`` simulated seconds.

        ``link_dt`` is the wall time that passed (default ``dt``): the GCS failsafe counts
        heartbeat silence in wall time because ground stations send heartbeats at 1 Hz of wall
        time whatever the speed-up, so a fast simulation must not mistake that for link loss.
        """
        events: list[Event] = []
        self._gcs_silence_s += dt if link_dt is None else link_dt
        remaining = max(float(dt), 0.0)
        while remaining > 1e-9:
            h = min(MAX_SUBSTEP_S, remaining)
            remaining -= h
            self._substep(h, events)
        if self.ready and not self._ekf_has_origin:
            self._ekf_has_origin = True
            events.append(_info("EKF3 IMU0 is using GPS"))
            self.home_set = True  # a ground station may have set home already; keep it
        self._check_auto_disarm(events)
        self._check_gcs_failsafe(events)
        self._check_battery_failsafe(events)
        return events

    def _substep(self, h: float, events: list[Event]) -> None:
        self.time_s += h
        consumed = self.consumed_mah + self.battery_current_a / 3.6 * h
        self.consumed_mah = min(max(consumed, 0.0), self.capacity_mah)
        if self.phase is Phase.GROUND:
            self.vel[:] = 0.0
            self.accel[:] = 0.0
            self.yaw_rate = 0.0
            return
        old_vel = self.vel.copy()
        was_landing = self.phase is Phase.LAND
        if self.phase is Phase.FALL:
            self._fall(h)
        elif self.phase is Phase.VELOCITY:
            self._fly_velocity(h)
        elif self.phase is Phase.LAND:
            self._fly_land(h)
        else:
            self._fly_to(self._target, h)
            self._advance_leg(events)
        self.accel = (self.vel - old_vel) / h
        self._turn(h)
        if self.pos[2] >= 0.0 and self.vel[2] >= 0.0:
            self._touchdown(was_landing, events)

    def _limits(self) -> kinematics.Limits:
        return kinematics.Limits(
            v_xy=self._v_xy,
            v_up=self._speed("up", "WPNAV_SPEED_UP"),
            v_down=self._speed("down", "WPNAV_SPEED_DN"),
            a_xy=self._a_xy,
            a_z=self._a_z,
        )

    def _fly_to(self, target: FloatArray, h: float) -> None:
        self.pos, self.vel = kinematics.fly_line(self.pos, self.vel, target, self._limits(), h)

    def _fly_velocity(self, h: float) -> None:
        if self.time_s - self._vel_cmd_time > self.params["GUID_TIMEOUT"]:
            self._hold_at(self._stopping_point())  # a stale velocity command stops the copter
            self._fly_to(self._target, h)
            return
        cmd = self._vel_cmd.copy()
        speed_xy = float(np.linalg.norm(cmd[:2]))
        if speed_xy > self._v_xy:
            cmd[:2] *= self._v_xy / speed_xy
        cmd[2] = min(
            max(cmd[2], -self._speed("up", "WPNAV_SPEED_UP")), self._speed("down", "WPNAV_SPEED_DN")
        )
        vxy = kinematics.track_velocity(self.vel[:2], cmd[:2], self._a_xy, h)
        vz = kinematics.track_velocity(self.vel[2:], cmd[2:], self._a_z, h)
        new_vel = np.array([vxy[0], vxy[1], vz[0]])
        self.pos = self.pos + 0.5 * (self.vel + new_vel) * h
        self.vel = new_vel

    def _fly_land(self, h: float) -> None:
        xy, vxy = kinematics.approach(
            self.pos[:2], self.vel[:2], self._target[:2], self._v_xy, self._a_xy, h
        )
        vz = kinematics.track_velocity(self.vel[2:], np.array([self._land_speed()]), self._a_z, h)
        z = self.pos[2] + 0.5 * (self.vel[2] + vz[0]) * h
        self.pos = np.array([xy[0], xy[1], z])
        self.vel = np.array([vxy[0], vxy[1], vz[0]])

    def _fall(self, h: float) -> None:
        new_vel = self.vel + np.array([0.0, 0.0, GRAVITY * h])
        self.pos = self.pos + 0.5 * (self.vel + new_vel) * h
        self.vel = new_vel

    def _arrived(self, target: FloatArray, radius: float) -> bool:
        near = float(np.linalg.norm(target - self.pos)) <= radius
        return near and float(np.linalg.norm(self.vel)) <= ARRIVAL_SPEED

    def _advance_leg(self, events: list[Event]) -> None:
        """Phase transitions when the current leg's target is reached."""
        phase = self.phase
        if phase is Phase.RTL_LOITER:
            if self.time_s >= self._loiter_until:
                self._rtl_final()
            return
        if phase is Phase.HOLD:
            return
        radius = self.params["WPNAV_RADIUS"] / 100.0 if phase is Phase.GOTO else LEG_RADIUS
        if not self._arrived(self._target, max(radius, LEG_RADIUS)):
            return
        if phase is Phase.GOTO:
            events.append(WaypointReached(0))
            self.phase = Phase.HOLD
        elif phase is Phase.RTL_CLIMB:
            home = self.home_ned
            self._target = np.array([home[0], home[1], self._target[2]])
            self.phase = Phase.RTL_RETURN
        elif phase is Phase.RTL_RETURN:
            self._loiter_until = self.time_s + self.params["RTL_LOIT_TIME"] / 1000.0
            self.phase = Phase.RTL_LOITER
        else:  # TAKEOFF and RTL_DESCEND end in a hover
            self.phase = Phase.HOLD

    def _rtl_final(self) -> None:
        final_alt = self.params["RTL_ALT_FINAL"] / 100.0
        if final_alt > 0:
            self._target = self._target.copy()
            self._target[2] = self.down_for_alt(final_alt)
            self.phase = Phase.RTL_DESCEND
        else:
            self.phase = Phase.LAND

    def _turn(self, h: float) -> None:
        """Yaw toward where the copter is going (WP_YAW_BEHAVIOR 2: not in RTL)."""
        desired: float | None = None
        if self.phase is Phase.GOTO:
            d = self._target[:2] - self.pos[:2]
            if float(np.linalg.norm(d)) > 2.0:
                desired = math.atan2(d[1], d[0])
        elif self.phase is Phase.VELOCITY and float(np.linalg.norm(self._vel_cmd[:2])) > 0.5:
            desired = math.atan2(self._vel_cmd[1], self._vel_cmd[0])
        if desired is None or self.params["WP_YAW_BEHAVIOR"] == 0:
            self.yaw_rate = 0.0
            return
        turn = max(-YAW_RATE_MAX * h, min(YAW_RATE_MAX * h, _wrap_pi(desired - self.yaw)))
        self.yaw = _wrap_pi(self.yaw + turn)
        self.yaw_rate = turn / h

    def _touchdown(self, was_landing: bool, events: list[Event]) -> None:
        self.pos[2] = 0.0
        self.vel[:] = 0.0
        self.accel[:] = 0.0
        self.landed = True
        self.phase = Phase.GROUND
        self._landed_since = self.time_s
        if self.armed and (was_landing or self.mode is Mode.LAND):
            events.extend(self._disarm())  # LAND disarms as soon as it detects the landing

    def _check_auto_disarm(self, events: list[Event]) -> None:
        if not (self.armed and self.landed):
            return
        delay = self.params["DISARM_DELAY"]
        if self.mode is Mode.LAND or (delay > 0 and self.time_s - self._landed_since >= delay):
            events.extend(self._disarm())

    # ----------------------------------------------------------------- failsafes

    def _failsafe(self, action: _FailsafeAction, events: list[Event]) -> None:
        """ArduCopter's do_failsafe_action: disarm on the ground, else switch mode (LAND if
        the mode is refused), or cut the motors for "terminate"."""
        if not self.armed:
            return
        if self.landed:
            events.extend(self._disarm())
            return
        if action == _TERMINATE:
            events.extend(self._disarm())
        elif isinstance(action, Mode) and self.mode is not action:
            outcome = self.set_mode(action)
            events.extend(outcome.events)
            if outcome.result != ACCEPTED and action is not Mode.LAND:
                events.extend(self.set_mode(Mode.LAND).events)

    def _check_gcs_failsafe(self, events: list[Event]) -> None:
        enable = int(self.params["FS_GCS_ENABLE"])
        if enable == 0:
            self.gcs_failsafe = False
            return
        if not self._gcs_seen:
            return  # ArduCopter only watches a GCS it has heard from
        lost = self._gcs_silence_s > self.params["FS_GCS_TIMEOUT"]
        if lost and not self.gcs_failsafe:
            self.gcs_failsafe = True
            events.append(_warning("GCS Failsafe"))
            self._failsafe(GCS_FAILSAFE_ACTIONS.get(enable, Mode.RTL), events)
        elif not lost and self.gcs_failsafe:
            self.gcs_failsafe = False
            events.append(_warning("GCS Failsafe Cleared"))

    def _battery_level(self) -> int:
        """The failsafe level the charge is at: 0 above both thresholds, 1 low, 2 critical."""
        p = self.params
        remaining_mah = self.capacity_mah - self.consumed_mah
        volts = self.battery_voltage

        def below(mah: str, volt: str) -> bool:
            return (p[mah] > 0 and remaining_mah < p[mah]) or (p[volt] > 0 and volts < p[volt])

        if below("BATT_CRT_MAH", "BATT_CRT_VOLT"):
            return 2
        return 1 if below("BATT_LOW_MAH", "BATT_LOW_VOLT") else 0

    def _check_battery_failsafe(self, events: list[Event]) -> None:
        if not self.armed:
            self._clear_charged_failsafe(events)
            return  # ArduPilot evaluates battery failsafes only while armed
        level = self._battery_level()
        if level <= self.battery_failsafe:
            return
        self.battery_failsafe = level
        name, act = ("critical", "BATT_FS_CRT_ACT") if level == 2 else ("low", "BATT_FS_LOW_ACT")
        volts = self.battery_voltage
        events.append(
            _warning(f"Battery 1 is {name} {volts:.2f}V used {self.consumed_mah:.0f} mAh")
        )
        self._failsafe(BATTERY_FAILSAFE_ACTIONS.get(int(self.params[act])), events)

    def _clear_charged_failsafe(self, events: list[Event]) -> None:
        """On the charger, the failsafe falls back to the level the charge has risen above.

        ArduPilot latches a battery failsafe until it reboots, which swapping the pack
        entails; charging at home stands for that swap here (a charged pack is as good as a
        fresh one), so a vehicle charged above the thresholds may arm again."""
        if not (self.battery_failsafe and self.on_charger):
            return
        level = self._battery_level()
        if level < self.battery_failsafe:
            self.battery_failsafe = level
            if level == 0:
                events.append(_warning("Battery Failsafe Cleared"))
