"""How far along its plan a ROS robot is, from its pose estimates: such a robot publishes where
it is, not our step index ``k`` (``Plan.points[k]``, k = 0…m)."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from robots.model.motion import FloatArray, ModelError


class Progress:
    """The plan step a robot has reached, updated from its positions.

    Each :meth:`update` takes the plan point nearest the position among the current step and
    the ``window`` steps after it, ``k* = argmin_{k ∈ [s, min(s + window, m)]} ‖p_k − (x, y)‖``
    (the earliest on a tie), and moves to ``k*`` if that point is within ``tolerance_m``.
    Hence the step

    - never goes back (a robot that reverses a little, or a pose that jitters, keeps it);
    - moves at most ``window`` steps per update, so a path that crosses or comes back near
      itself does not jump to its later pass;
    - stays where it is while the robot is farther than ``tolerance_m`` from every point of
      the window (off the plan: avoiding an obstacle, or lost).

    Parameters
    ----------
    plan_points : (m+1, 2) array of positions in metres: the plan's points (``Plan.points``).
    tolerance_m : positive float, metres: the farthest a position may be from the chosen point.
    window : positive int; how many steps ahead of the current one are searched.
    start_step : the step to start from (e.g. when taking over a robot mid-plan).
    """

    def __init__(
        self, plan_points: ArrayLike, tolerance_m: float, window: int = 10, start_step: int = 0
    ) -> None:
        points = np.asarray(plan_points, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 2 or len(points) == 0:
            raise ModelError(f"plan points must be (m+1, 2), got shape {points.shape}")
        if not np.isfinite(points).all():
            raise ModelError("plan points must be finite")
        if not (np.isfinite(tolerance_m) and tolerance_m > 0):
            raise ModelError(f"tolerance must be a positive number of metres, got {tolerance_m}")
        if isinstance(window, bool) or not isinstance(window, int) or window < 1:
            raise ModelError(f"window must be a positive number of steps, got {window!r}")
        if not 0 <= start_step < len(points):
            raise ModelError(f"start step must be in [0, {len(points) - 1}], got {start_step}")
        self._points: FloatArray = points
        self.tolerance_m = float(tolerance_m)
        self.window = window
        self._step = int(start_step)

    @property
    def step(self) -> int:
        """The step reached so far, in [0, m]."""
        return self._step

    @property
    def m(self) -> int:
        """The plan's number of steps."""
        return len(self._points) - 1

    def update(self, x: float, y: float) -> int:
        """Take the position (x, y) m into account; returns the step reached."""
        if not (np.isfinite(x) and np.isfinite(y)):
            raise ModelError(f"position must be finite, got ({x}, {y})")
        ahead = self._points[self._step : self._step + self.window + 1]
        distances = np.hypot(ahead[:, 0] - x, ahead[:, 1] - y)
        nearest = int(np.argmin(distances))
        if distances[nearest] <= self.tolerance_m:
            self._step += nearest
        return self._step
