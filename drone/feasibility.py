"""Which candidate steps the helper can serve in time and on its battery (voa-model.md §10).

A pure functional core: numpy in, numpy out, no I/O. Positions are map metres (x east,
y north); times are seconds. For a robot at step ``c`` and candidate steps ``l`` with planned
points ``p_l``:

- flight time  ``t_f(l) = |p_l − drone| / v + t_takeoff``  (straight line at cruise speed)
- robot time   ``t_r(l) = (l − c) · step_duration``
- return time  ``t_h(l) = |home − p_l| / v``
- eligible     ``l > c``, ``t_f ≤ t_r`` and ``t_use + t_h + reserve ≤ battery_left``

where ``t_use`` is ``t_f`` (the helper waits on the ground and leaves just in time), or
``t_r`` with ``wait_in_air`` (it hovers at ``p_l`` until the robot arrives, drawing current).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


@dataclass(frozen=True)
class DroneState:
    """The helper drone's state and performance, in map metres and seconds.

    ``takeoff_overhead_s`` is added to every outbound flight (climb, or a takeoff when
    landed); ``reserve_s`` is the battery margin kept back after returning home.
    """

    position: tuple[float, float]
    home: tuple[float, float]
    cruise_speed_mps: float
    battery_left_s: float
    takeoff_overhead_s: float = 0.0
    reserve_s: float = 60.0
    wait_in_air: bool = False
    #: On the ground and disarmed (where a drone at home charges).
    landed: bool = False

    def __post_init__(self) -> None:
        if not (np.isfinite(self.cruise_speed_mps) and self.cruise_speed_mps > 0):
            raise ValueError(f"cruise speed must be positive, got {self.cruise_speed_mps}")
        for name in ("battery_left_s", "takeoff_overhead_s", "reserve_s"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be finite and ≥ 0, got {value}")


@dataclass(frozen=True)
class Feasibility:
    """Per-candidate times (shape (k,), seconds) and the eligibility mask (k,)."""

    steps: NDArray[np.int64]
    flight_s: FloatArray
    robot_s: FloatArray
    return_s: FloatArray
    in_time: BoolArray
    in_range: BoolArray

    @property
    def eligible(self) -> BoolArray:
        return self.in_time & self.in_range


def battery_left_s(remaining_pct: float, capacity_s: float) -> float:
    """Seconds of flight left: the reported charge (0…100 %) times the full-battery flight time."""
    if not (np.isfinite(capacity_s) and capacity_s > 0):
        raise ValueError(f"battery capacity must be positive seconds, got {capacity_s}")
    return float(np.clip(remaining_pct, 0.0, 100.0)) / 100.0 * capacity_s


def feasibility(
    helper: DroneState,
    current_step: int,
    step_duration_s: float,
    steps: ArrayLike,
    points: ArrayLike,
) -> Feasibility:
    """Times and eligibility of candidate ``steps`` (k,) with planned ``points`` (k, 2).

    ``step_duration_s`` is the robot's step length over its speed.
    """
    l = np.asarray(steps, dtype=np.int64).reshape(-1)
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    if p.shape[0] != l.shape[0]:
        raise ValueError(f"{l.shape[0]} steps but {p.shape[0]} points")
    if not (np.isfinite(step_duration_s) and step_duration_s > 0):
        raise ValueError(f"step duration must be positive, got {step_duration_s}")
    if not np.isfinite(p).all():
        raise ValueError("candidate points must be finite")
    speed = helper.cruise_speed_mps
    out_dist = np.hypot(*(p - np.asarray(helper.position, dtype=np.float64)).T)
    home_dist = np.hypot(*(p - np.asarray(helper.home, dtype=np.float64)).T)
    flight = out_dist / speed + helper.takeoff_overhead_s
    robot = (l - current_step).astype(np.float64) * step_duration_s
    back = home_dist / speed
    in_time = (l > current_step) & (flight <= robot)
    use = np.maximum(flight, robot) if helper.wait_in_air else flight
    in_range = use + back + helper.reserve_s <= helper.battery_left_s
    return Feasibility(l, flight, robot, back, in_time, in_range)
