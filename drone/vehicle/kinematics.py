"""Point-mass motion with speed and acceleration limits: the copter's position controller.

ArduCopter's position controller flies to a point along a speed profile that accelerates at
the configured limit, cruises at the speed limit and brakes so it stops on the point. A
square-root controller reproduces that: the commanded speed toward a target ``d`` metres away
is ``min(v_max, √(2·b·d))`` — the speed from which braking at ``b`` stops at the target, with
``b`` a little below the acceleration limit ``a`` — and the velocity follows the command no
faster than ``a``. The functions are pure and work on NumPy vectors (NED metres, m/s).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

#: Below this distance (m) and speed (m/s) the vehicle is put exactly on its target, so that
#: the discrete controller settles instead of dithering around the point.
SNAP_DISTANCE = 1e-3
SNAP_SPEED = 1e-2
#: The speed profile brakes at this fraction of the acceleration limit, leaving the velocity
#: loop headroom to catch up with the profile instead of overshooting the target.
BRAKING_FRACTION = 0.8


@dataclass(frozen=True)
class Limits:
    """Speed (m/s) and acceleration (m/s²) limits, horizontal and vertical."""

    v_xy: float
    v_up: float
    v_down: float
    a_xy: float
    a_z: float


def track_velocity(vel: FloatArray, vel_cmd: FloatArray, a_max: float, dt: float) -> FloatArray:
    """New velocity: ``vel`` moved toward ``vel_cmd`` by at most ``a_max·dt`` (m/s)."""
    dv = vel_cmd - vel
    n = float(np.linalg.norm(dv))
    step = a_max * dt
    if n <= step:
        return vel_cmd.copy()
    return vel + dv * (step / n)


def speed_command(err: FloatArray, v_max: float, a_max: float, dt: float) -> FloatArray:
    """The velocity command toward a target ``err`` metres away (the square-root profile).

    The speed never exceeds ``d/dt``, so one step cannot jump past the target.
    """
    d = float(np.linalg.norm(err))
    if d == 0.0:
        return np.zeros_like(err)
    speed = min(v_max, float(np.sqrt(2.0 * BRAKING_FRACTION * a_max * d)), d / dt)
    return err * (speed / d)


def approach(
    pos: FloatArray, vel: FloatArray, target: FloatArray, v_max: float, a_max: float, dt: float
) -> tuple[FloatArray, FloatArray]:
    """Advance ``(pos, vel)`` by ``dt`` seconds toward ``target``, speed within ``v_max``
    and acceleration within ``a_max``."""
    if _settled(pos, vel, target, a_max * dt):
        return target.copy(), np.zeros_like(vel)
    new_vel = track_velocity(vel, speed_command(target - pos, v_max, a_max, dt), a_max, dt)
    # Trapezoidal integration: the average velocity over the step moves the vehicle.
    return pos + 0.5 * (vel + new_vel) * dt, new_vel


def line_limits(err: FloatArray, limits: Limits) -> tuple[float, float]:
    """Speed and acceleration limits along the straight line ``err`` (3-D NED): the largest
    that keep its horizontal and vertical components within their own limits."""
    horizontal = float(np.hypot(err[0], err[1]))
    vertical = abs(float(err[2]))
    n = float(np.hypot(horizontal, vertical))
    v_z = limits.v_up if err[2] < 0 else limits.v_down  # NED: negative down is up
    v_max = a_max = float("inf")
    if horizontal > 1e-9 * n:
        v_max, a_max = limits.v_xy * n / horizontal, limits.a_xy * n / horizontal
    if vertical > 1e-9 * n:
        v_max, a_max = min(v_max, v_z * n / vertical), min(a_max, limits.a_z * n / vertical)
    if n == 0.0:
        v_max, a_max = min(limits.v_xy, v_z), min(limits.a_xy, limits.a_z)
    return v_max, a_max


def fly_line(
    pos: FloatArray, vel: FloatArray, target: FloatArray, limits: Limits, dt: float
) -> tuple[FloatArray, FloatArray]:
    """Advance a 3-D NED ``(pos, vel)`` by ``dt`` straight toward ``target``.

    As ArduCopter's waypoint controller does, the speed profile runs along the line (so a
    climbing or descending leg is straight, not a dog-leg); the horizontal and vertical
    velocities follow it each within its own acceleration limit.
    """
    if _settled(pos, vel, target, min(limits.a_xy, limits.a_z) * dt):
        return target.copy(), np.zeros_like(vel)
    err = target - pos
    cmd = speed_command(err, *line_limits(err, limits), dt)
    vxy = track_velocity(vel[:2], cmd[:2], limits.a_xy, dt)
    vz = track_velocity(vel[2:], cmd[2:], limits.a_z, dt)
    new_vel = np.concatenate([vxy, vz])
    return pos + 0.5 * (vel + new_vel) * dt, new_vel


def stopping_point(pos: FloatArray, vel: FloatArray, a_max: float) -> FloatArray:
    """Where the vehicle comes to rest braking at ``a_max`` from ``vel``: ``p + v·|v|/(2a)``."""
    if a_max <= 0:
        return pos.copy()
    return pos + vel * (float(np.linalg.norm(vel)) / (2.0 * a_max))


def _settled(pos: FloatArray, vel: FloatArray, target: FloatArray, dv: float) -> bool:
    near = float(np.linalg.norm(target - pos)) < SNAP_DISTANCE
    return near and float(np.linalg.norm(vel)) < max(SNAP_SPEED, dv)
