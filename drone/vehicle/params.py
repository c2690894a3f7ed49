"""The vehicle's parameters: the ArduCopter names, types, units and defaults the mock obeys.

Only parameters that change the mock's behaviour (plus a few a ground station looks for, such
as ``ARMING_CHECK``) are listed; a real ArduCopter has about a thousand. Values are stored as
floats, the way PARAM_VALUE carries them, and integer types are rounded and clamped to their
range on every write, as ArduPilot's AP_Param does.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from enum import IntEnum


class ParamType(IntEnum):
    """MAV_PARAM_TYPE values ArduPilot uses."""

    INT8 = 2
    INT16 = 4
    INT32 = 6
    REAL32 = 9


_INT_RANGE = {
    ParamType.INT8: (-(2**7), 2**7 - 1),
    ParamType.INT16: (-(2**15), 2**15 - 1),
    ParamType.INT32: (-(2**31), 2**31 - 1),
}


@dataclass(frozen=True)
class ParamSpec:
    name: str
    default: float
    type: ParamType
    doc: str


I8, I16, I32, F32 = ParamType.INT8, ParamType.INT16, ParamType.INT32, ParamType.REAL32

#: The table, alphabetical so that PARAM_VALUE indices are stable across runs.
SPECS: tuple[ParamSpec, ...] = (
    ParamSpec("ARMING_CHECK", 1, I32, "arming checks bitmask; 0 skips the optional ones"),
    ParamSpec("BATT_CAPACITY", 3300, I32, "battery capacity, mAh"),
    ParamSpec("BATT_CRT_MAH", 0, F32, "critical remaining capacity, mAh (0 = off)"),
    ParamSpec("BATT_CRT_VOLT", 0, F32, "critical voltage, V (0 = off)"),
    ParamSpec("BATT_FS_CRT_ACT", 0, I8, "critical battery action: 0 none 1 land 2 RTL ..."),
    ParamSpec("BATT_FS_LOW_ACT", 0, I8, "low battery action: 0 none 1 land 2 RTL ..."),
    ParamSpec("BATT_LOW_MAH", 0, F32, "low remaining capacity, mAh (0 = off)"),
    ParamSpec("BATT_LOW_VOLT", 10.5, F32, "low voltage, V (0 = off)"),
    ParamSpec("BATT_MONITOR", 4, I8, "battery monitor type (4 = voltage and current)"),
    ParamSpec("DISARM_DELAY", 10, I8, "auto-disarm delay after landing, s (0 = off)"),
    ParamSpec("FENCE_ENABLE", 0, I8, "geofence enable (the mock has no fence)"),
    ParamSpec("FRAME_CLASS", 1, I8, "frame class (1 = quad)"),
    ParamSpec("FRAME_TYPE", 1, I8, "frame type (1 = X)"),
    ParamSpec("FS_GCS_ENABLE", 0, I8, "GCS failsafe: 0 off 1 RTL 5 land 7 brake ..."),
    ParamSpec("FS_GCS_TIMEOUT", 5, F32, "GCS heartbeat timeout, s"),
    ParamSpec("GUID_TIMEOUT", 3, F32, "guided velocity command timeout, s"),
    ParamSpec("LAND_ALT_LOW", 1000, I16, "altitude below which LAND slows to LAND_SPEED, cm"),
    ParamSpec("LAND_SPEED", 50, I16, "final landing descent speed, cm/s"),
    ParamSpec("LAND_SPEED_HIGH", 0, I16, "descent speed above LAND_ALT_LOW, cm/s (0 = WPNAV)"),
    ParamSpec("RTL_ALT", 1500, I32, "RTL return altitude above home, cm"),
    ParamSpec("RTL_ALT_FINAL", 0, I16, "RTL final altitude, cm (0 = land)"),
    ParamSpec("RTL_CLIMB_MIN", 0, I16, "minimum RTL climb, cm"),
    ParamSpec("RTL_LOIT_TIME", 5000, I32, "RTL loiter above home before descent, ms"),
    ParamSpec("RTL_SPEED", 0, I16, "RTL horizontal speed, cm/s (0 = WPNAV_SPEED)"),
    ParamSpec("SIM_SPEEDUP", 1, F32, "simulation speed-up factor (the --time-scale)"),
    ParamSpec("SYSID_MYGCS", 255, I16, "system id of the GCS whose heartbeats count"),
    ParamSpec("SYSID_THISMAV", 1, I16, "this vehicle's system id"),
    ParamSpec("WPNAV_ACCEL", 250, F32, "horizontal acceleration, cm/s²"),
    ParamSpec("WPNAV_ACCEL_Z", 100, F32, "vertical acceleration, cm/s²"),
    ParamSpec("WPNAV_RADIUS", 200, F32, "waypoint radius, cm"),
    ParamSpec("WPNAV_SPEED", 1000, F32, "horizontal speed, cm/s"),
    ParamSpec("WPNAV_SPEED_DN", 150, F32, "descent speed, cm/s"),
    ParamSpec("WPNAV_SPEED_UP", 250, F32, "climb speed, cm/s"),
    ParamSpec("WP_YAW_BEHAVIOR", 2, I8, "yaw while navigating (2 = face target except RTL)"),
)


def coerce(spec: ParamSpec, value: float) -> float | None:
    """``value`` as the parameter's type would store it, or None if it is not a number."""
    if not math.isfinite(value):
        return None
    if spec.type is ParamType.REAL32:
        return float(value)
    lo, hi = _INT_RANGE[spec.type]
    return float(min(max(round(value), lo), hi))


class Params:
    """Parameter values by name and by index (the PARAM_VALUE ``param_index``)."""

    def __init__(self, overrides: Mapping[str, float] | None = None) -> None:
        self._specs = {s.name: s for s in SPECS}
        self._names = [s.name for s in SPECS]
        self._values = {s.name: float(s.default) for s in SPECS}
        for name, value in (overrides or {}).items():
            if self.set(name, value) is None:
                raise ValueError(f"bad parameter override {name}={value!r}")

    def __len__(self) -> int:
        return len(self._names)

    def __contains__(self, name: object) -> bool:
        return name in self._values

    def __getitem__(self, name: str) -> float:
        return self._values[name]

    def names(self) -> list[str]:
        return list(self._names)

    def index(self, name: str) -> int:
        return self._names.index(name)

    def name_at(self, index: int) -> str | None:
        return self._names[index] if 0 <= index < len(self._names) else None

    def type_of(self, name: str) -> ParamType:
        return self._specs[name].type

    def set(self, name: str, value: float) -> float | None:
        """Store ``value`` (coerced to the type); the stored value, or None when the name is
        unknown or the value is not a finite number — ArduPilot ignores such writes."""
        spec = self._specs.get(name)
        if spec is None:
            return None
        stored = coerce(spec, float(value))
        if stored is not None:
            self._values[name] = stored
        return stored
