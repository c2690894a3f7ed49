"""Telemetry from the vehicle's state: one builder per MAVLink message the mock sends.

Each builder takes the :class:`~drone.vehicle.copter.Vehicle` and the wall-clock Unix time and
returns a pymavlink message, or None when ArduCopter would not send it yet (no position
before the EKF is ready, no HOME_POSITION before home is set). Units follow the MAVLink
definitions: degrees·1e7, millimetres, centimetres per second, centidegrees.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from drone.vehicle.copter import Vehicle

Message = Any  # pymavlink's MAVLink_message (untyped)
Builder = Callable[[Vehicle, float], Message | None]

GPS_SATELLITES = 10
HOVER_THROTTLE_PCT = 45
#: ArduCopter 4.7.0-dev (FIRMWARE_VERSION_TYPE_DEV = 0) — what MAVProxy prints on connect.
FLIGHT_SW_VERSION = (4 << 24) | (7 << 16) | (0 << 8) | mavlink.FIRMWARE_VERSION_TYPE_DEV
CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
)
_SENSORS = (
    mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mavlink.MAV_SYS_STATUS_SENSOR_GPS
    | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mavlink.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | mavlink.MAV_SYS_STATUS_AHRS
    | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY
    | mavlink.MAV_SYS_STATUS_PREARM_CHECK
    | mavlink.MAV_SYS_STATUS_GEOFENCE
)
_EKF_READY = (
    mavlink.EKF_ATTITUDE
    | mavlink.EKF_VELOCITY_HORIZ
    | mavlink.EKF_VELOCITY_VERT
    | mavlink.EKF_POS_HORIZ_REL
    | mavlink.EKF_POS_HORIZ_ABS
    | mavlink.EKF_POS_VERT_ABS
    | mavlink.EKF_PRED_POS_HORIZ_REL
    | mavlink.EKF_PRED_POS_HORIZ_ABS
)
_EKF_BOOTING = mavlink.EKF_ATTITUDE | mavlink.EKF_CONST_POS_MODE


def _ms(v: Vehicle) -> int:
    return int(v.time_s * 1000) & 0xFFFFFFFF


def _e7(deg: float) -> int:
    return round(deg * 1e7)


def heartbeat(v: Vehicle, _unix: float = 0.0) -> Message:
    return mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_QUADROTOR,
        mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
        v.base_mode,
        int(v.mode),
        v.system_status,
        3,
    )


def statustext(severity: int, text: str) -> Message:
    return mavlink.MAVLink_statustext_message(severity, text.encode()[:50])


def sys_status(v: Vehicle, _unix: float) -> Message:
    health = _SENSORS
    if not v.ready:
        health &= ~(mavlink.MAV_SYS_STATUS_SENSOR_GPS | mavlink.MAV_SYS_STATUS_AHRS)
    if v.prearm_failure() is not None:
        health &= ~mavlink.MAV_SYS_STATUS_PREARM_CHECK
    if v.battery_failsafe:
        health &= ~mavlink.MAV_SYS_STATUS_SENSOR_BATTERY
    enabled = _SENSORS
    if v.params["FENCE_ENABLE"] == 0:
        enabled &= ~mavlink.MAV_SYS_STATUS_GEOFENCE  # present, healthy, not enabled
    return mavlink.MAVLink_sys_status_message(
        _SENSORS,
        enabled,
        health,
        150,
        round(v.battery_voltage * 1000),
        _centiamps(v.battery_current_a),
        round(v.battery_remaining * 100),
        *(0,) * 6,
    )


def _centiamps(amps: float) -> int:
    """A current in the int16 cA field of SYS_STATUS / BATTERY_STATUS, saturated at INT16_MAX
    and INT16_MIN (a tiny ``--battery-capacity-s`` draws more than 327.67 A, a huge
    ``--charge-rate`` charges with more, and neither would pack)."""
    return max(min(round(amps * 100), 32767), -32768)


def gps_raw_int(v: Vehicle, _unix: float) -> Message:
    usec = int(v.time_s * 1e6)
    if not v.ready:
        return mavlink.MAVLink_gps_raw_int_message(
            usec, mavlink.GPS_FIX_TYPE_NO_FIX, 0, 0, 0, 65535, 65535, 0, 65535, 0
        )
    loc = v.location
    speed = math.hypot(v.vel[0], v.vel[1])
    cog = round(math.degrees(math.atan2(v.vel[1], v.vel[0])) % 360 * 100) if speed > 0.2 else 0
    return mavlink.MAVLink_gps_raw_int_message(
        usec,
        mavlink.GPS_FIX_TYPE_3D_FIX,
        _e7(loc.lat_deg),
        _e7(loc.lon_deg),
        round(loc.alt_m * 1000),
        121,
        200,
        round(speed * 100),
        cog % 36000,
        GPS_SATELLITES,
    )


def global_position_int(v: Vehicle, _unix: float) -> Message:
    if not v.ready:
        return mavlink.MAVLink_global_position_int_message(_ms(v), 0, 0, 0, 0, 0, 0, 0, 0)
    loc = v.location
    return mavlink.MAVLink_global_position_int_message(
        _ms(v),
        _e7(loc.lat_deg),
        _e7(loc.lon_deg),
        round(loc.alt_m * 1000),
        round(v.alt_above_home * 1000),
        *(round(float(c) * 100) for c in v.vel),
        round(v.heading_deg * 100) % 36000,
    )


def local_position_ned(v: Vehicle, _unix: float) -> Message | None:
    if not v.ready:
        return None
    return mavlink.MAVLink_local_position_ned_message(
        _ms(v), *(float(c) for c in v.pos), *(float(c) for c in v.vel)
    )


def attitude(v: Vehicle, _unix: float) -> Message:
    # A multicopter tilts into its acceleration: pitch forward to speed up, roll to turn.
    c, s = math.cos(v.yaw), math.sin(v.yaw)
    a_fwd = c * v.accel[0] + s * v.accel[1]
    a_right = -s * v.accel[0] + c * v.accel[1]
    roll = math.atan2(a_right, 9.80665)
    pitch = -math.atan2(a_fwd, 9.80665)
    return mavlink.MAVLink_attitude_message(_ms(v), roll, pitch, v.yaw, 0.0, 0.0, v.yaw_rate)


def vfr_hud(v: Vehicle, _unix: float) -> Message:
    speed = math.hypot(v.vel[0], v.vel[1])
    throttle = HOVER_THROTTLE_PCT if v.armed and not v.landed else 0
    return mavlink.MAVLink_vfr_hud_message(
        speed, speed, round(v.heading_deg) % 360, throttle, v.location.alt_m, -float(v.vel[2])
    )


def system_time(v: Vehicle, unix: float) -> Message:
    return mavlink.MAVLink_system_time_message(int(unix * 1e6), _ms(v))


def battery_status(v: Vehicle, _unix: float) -> Message:
    state = (
        mavlink.MAV_BATTERY_CHARGE_STATE_CHARGING
        if v.charging
        else mavlink.MAV_BATTERY_CHARGE_STATE_CRITICAL
        if v.battery_failsafe >= 2
        else mavlink.MAV_BATTERY_CHARGE_STATE_LOW
        if v.battery_failsafe
        else mavlink.MAV_BATTERY_CHARGE_STATE_OK
    )
    return mavlink.MAVLink_battery_status_message(
        0,
        mavlink.MAV_BATTERY_FUNCTION_UNKNOWN,
        mavlink.MAV_BATTERY_TYPE_UNKNOWN,
        32767,  # INT16_MAX: temperature unknown
        [round(v.battery_voltage * 1000)] + [65535] * 9,
        _centiamps(v.battery_current_a),
        round(v.consumed_mah),
        -1,
        round(v.battery_remaining * 100),
        round(v.flight_time_left_s),
        state,
    )


def ekf_status_report(v: Vehicle, _unix: float) -> Message:
    flags = _EKF_READY if v.ready else _EKF_BOOTING
    return mavlink.MAVLink_ekf_status_report_message(flags, 0.02, 0.02, 0.02, 0.02, 0.0, 0.0)


def home_position(v: Vehicle, _unix: float) -> Message | None:
    if not v.home_set:
        return None
    ned = v.home_ned
    return mavlink.MAVLink_home_position_message(
        _e7(v.home.lat_deg),
        _e7(v.home.lon_deg),
        round(v.home.alt_m * 1000),
        *(float(c) for c in ned),
        [1.0, 0.0, 0.0, 0.0],
        0.0,
        0.0,
        0.0,
        int(v.time_s * 1e6),
    )


def gps_global_origin(v: Vehicle, _unix: float) -> Message | None:
    if not v.ready:
        return None
    o = v.origin
    return mavlink.MAVLink_gps_global_origin_message(
        _e7(o.lat_deg), _e7(o.lon_deg), round(o.alt_m * 1000), int(v.time_s * 1e6)
    )


def extended_sys_state(v: Vehicle, _unix: float) -> Message:
    return mavlink.MAVLink_extended_sys_state_message(
        mavlink.MAV_VTOL_STATE_UNDEFINED, v.landed_state
    )


def autopilot_version(v: Vehicle, _unix: float) -> Message:
    sysid = int(v.params["SYSID_THISMAV"])
    return mavlink.MAVLink_autopilot_version_message(
        CAPABILITIES,
        FLIGHT_SW_VERSION,
        0,
        0,
        0,
        list(b"voamock\0"),
        [0] * 8,
        [0] * 8,
        0,
        0,
        sysid,
    )


#: Messages the mock can stream or send on request, by name.
BUILDERS: dict[str, Builder] = {
    "HEARTBEAT": heartbeat,
    "SYS_STATUS": sys_status,
    "GPS_RAW_INT": gps_raw_int,
    "GLOBAL_POSITION_INT": global_position_int,
    "LOCAL_POSITION_NED": local_position_ned,
    "ATTITUDE": attitude,
    "VFR_HUD": vfr_hud,
    "SYSTEM_TIME": system_time,
    "BATTERY_STATUS": battery_status,
    "EKF_STATUS_REPORT": ekf_status_report,
    "HOME_POSITION": home_position,
    "GPS_GLOBAL_ORIGIN": gps_global_origin,
    "EXTENDED_SYS_STATE": extended_sys_state,
    "AUTOPILOT_VERSION": autopilot_version,
}
#: The same, by MAVLink message id (for MAV_CMD_REQUEST_MESSAGE / SET_MESSAGE_INTERVAL).
BUILDERS_BY_ID: dict[int, str] = {
    getattr(mavlink, f"MAVLINK_MSG_ID_{name}"): name for name in BUILDERS
}
