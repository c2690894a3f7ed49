"""A differential-drive robot driven open-loop as in the paper's lab experiment.

The paper's Turtlebot3 followed a 6 m path of 6 waypoints: at each waypoint it turned in
place at a constant 0.2 rad/s for the time the commanded angle needs, then drove forward
at 0.1 m/s for ``segment_length / 0.1`` seconds.  No feedback, so errors accumulate the way
a real robot's do (heading errors bend the rest of the path), not as the i.i.d. position
steps of the VOA model (spec voa-model.md §3).  This module is that robot, vectorised over
runs: the "real world" against which the model's VOA is checked.

Positions are sampled after every ``sample_period`` seconds of driving (turns are not
sampled), so with the defaults one sample = one 0.1 m step of
``robots.model.motion.Plan.from_waypoints(waypoints, step_length=0.1)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: The lab path (m): a meander ("square wave") of 5 segments of 1.0, 1.5, 1.0, 1.5, 1.0 m
#: (10–15 s of driving each, as in the paper), 6 m in total, with turns of +90°, −90°, −90°,
#: +90° at the four interior waypoints.  It lies 1 m from the edges of a 5 m × 3.5 m floor.
LAB_WAYPOINTS: FloatArray = np.array(
    [[1.0, 1.0], [2.0, 1.0], [2.0, 2.5], [3.0, 2.5], [3.0, 1.0], [4.0, 1.0]]
)
#: Segments must be whole numbers of samples to this tolerance (m).
_LENGTH_TOLERANCE = 1e-9


@dataclass(frozen=True)
class Course:
    """The commanded programme: waypoints (S+1, 2) in m, forward ``speed`` (m/s), in-place
    ``turn_rate`` (rad/s) and the position ``sample_period`` (s of driving).

    The robot starts on waypoint 0 facing the first segment; before segment s it turns by
    the commanded angle from segment s−1's heading to segment s's (zero for s = 0).
    """

    waypoints: FloatArray
    speed: float = 0.1
    turn_rate: float = 0.2
    sample_period: float = 1.0

    def __post_init__(self) -> None:
        w = np.asarray(self.waypoints, dtype=np.float64)
        if w.ndim != 2 or w.shape[1] != 2 or len(w) < 2 or not np.all(np.isfinite(w)):
            raise ValueError(f"waypoints must be ≥ 2 finite (x, y) pairs, got shape {w.shape}")
        for name in ("speed", "turn_rate", "sample_period"):
            value = float(getattr(self, name))
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number, got {value!r}")
            object.__setattr__(self, name, value)
        samples = np.linalg.norm(np.diff(w, axis=0), axis=1) / (self.speed * self.sample_period)
        if np.any(samples < 1 - _LENGTH_TOLERANCE) or np.any(
            np.abs(samples - np.rint(samples)) > _LENGTH_TOLERANCE * np.maximum(samples, 1)
        ):
            raise ValueError(
                "every segment must be a positive whole number of samples "
                f"(speed × sample_period = {self.speed * self.sample_period} m), "
                f"got {samples.tolist()} samples"
            )
        w.setflags(write=False)
        object.__setattr__(self, "waypoints", w)

    @property
    def step_length(self) -> float:
        """Planned distance per sample (m)."""
        return self.speed * self.sample_period

    @property
    def segment_steps(self) -> IntArray:
        """Samples (steps) per segment, (S,)."""
        lengths = np.linalg.norm(np.diff(self.waypoints, axis=0), axis=1)
        return np.rint(lengths / self.step_length).astype(np.int64)

    @property
    def waypoint_steps(self) -> IntArray:
        """Step index at which each waypoint is reached, (S+1,): 0, …, m."""
        return np.concatenate([[0], np.cumsum(self.segment_steps)]).astype(np.int64)

    @property
    def m(self) -> int:
        return int(self.segment_steps.sum())

    @property
    def headings(self) -> FloatArray:
        """Planned heading of each segment (rad), (S,)."""
        d = np.diff(self.waypoints, axis=0)
        return np.arctan2(d[:, 1], d[:, 0])

    @property
    def turn_angles(self) -> FloatArray:
        """Commanded in-place turn before each segment (rad, wrapped to [−π, π)), (S,)."""
        turns = np.diff(self.headings, prepend=self.headings[0])
        return (turns + np.pi) % (2 * np.pi) - np.pi

    @property
    def step_segment(self) -> IntArray:
        """Segment driven during step k = 1…m, (m,)."""
        return np.repeat(np.arange(len(self.segment_steps)), self.segment_steps)

    @property
    def duration(self) -> float:
        """Total programme time (s): turning plus driving."""
        turning = float(np.abs(self.turn_angles).sum()) / self.turn_rate
        return turning + self.m * self.sample_period

    def planned_points(self) -> FloatArray:
        """Where a noise-free robot is after each sample, (m+1, 2) in m."""
        seg = self.step_segment
        start = self.waypoint_steps[seg]
        k_in = np.arange(1, self.m + 1) - start
        d = np.diff(self.waypoints, axis=0)[seg] / self.segment_steps[seg, None]
        return np.concatenate([self.waypoints[:1], self.waypoints[seg] + k_in[:, None] * d])


LAB_COURSE = Course(LAB_WAYPOINTS)


@dataclass(frozen=True)
class DiffDriveNoise:
    """Open-loop execution errors (all zero-mean Gaussian, independent).

    * turn error (rad) of each in-place turn: s.d. ``√(turn_sd² + (turn_rel_sd·|Δθ|)²)`` for a
      commanded angle ``Δθ`` — a fixed part (start/stop slip) plus a turn-rate error;
    * heading random walk while driving: ``heading_sd`` rad per sample (per 1 s / 0.1 m);
    * speed: each segment is driven at ``speed·(1 + speed_sd·z)`` (wheel slip, battery).

    The defaults give an end-of-path position error of 0.1–0.2 m (s.d. per axis; 2 cm at
    the first waypoint), growing faster than linearly because heading errors bend the path.
    """

    turn_sd: float = 0.01
    turn_rel_sd: float = 0.03
    heading_sd: float = 0.004
    speed_sd: float = 0.02

    def __post_init__(self) -> None:
        for name in ("turn_sd", "turn_rel_sd", "heading_sd", "speed_sd"):
            value = float(getattr(self, name))
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a non-negative number, got {value!r}")
            object.__setattr__(self, name, value)

    @classmethod
    def zero(cls) -> DiffDriveNoise:
        return cls(0.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Draws:
    """Standard-normal draws for ``runs`` executions: ``turn`` (runs, S), ``heading``
    (runs, m), ``speed`` (runs, S).  One set drives both the unassisted and every assisted
    run (common random numbers)."""

    turn: FloatArray
    heading: FloatArray
    speed: FloatArray

    @property
    def runs(self) -> int:
        return len(self.heading)


def draw(rng: np.random.Generator, runs: int, course: Course) -> Draws:
    """Fresh draws for ``runs`` executions of ``course``."""
    segments = len(course.segment_steps)
    return Draws(
        rng.standard_normal((runs, segments)),
        rng.standard_normal((runs, course.m)),
        rng.standard_normal((runs, segments)),
    )


def simulate(
    course: Course, noise: DiffDriveNoise, draws: Draws, relocate_at: int | None = None
) -> FloatArray:
    """Positions after each sample, (runs, m+1, 2) in m, row 0 the start.

    ``relocate_at = i`` (an interior waypoint, 1 ≤ i ≤ S−1): on reaching waypoint i (step
    ``l = waypoint_steps[i]``) the robot is put exactly on it with the heading of the segment
    it just finished, and goes on with the same draws — so steps before l equal the
    unassisted run's, and only the errors made before l are undone.
    """
    seg = course.step_segment
    starts = course.waypoint_steps[:-1]
    turn_sd = np.hypot(noise.turn_sd, noise.turn_rel_sd * np.abs(course.turn_angles))
    # Heading error increments per step: the turn before a segment lands on its first step.
    d_heading = noise.heading_sd * draws.heading
    d_heading[:, starts] += turn_sd * draws.turn
    error = np.cumsum(d_heading, axis=1)  # heading error during step k = 1…m
    origin = course.waypoints[0]
    if relocate_at is not None:
        i = int(relocate_at)
        if not 1 <= i <= len(starts) - 1:
            raise ValueError(f"relocation needs an interior waypoint 1…{len(starts) - 1}, got {i}")
        l = int(course.waypoint_steps[i])
        # The heading error accumulated up to l is undone; the turn at waypoint i and all
        # later noise are kept.
        error[:, l:] -= error[:, l - 1 : l]
    theta = course.headings[seg] + error
    length = course.step_length * (1.0 + noise.speed_sd * draws.speed[:, seg])
    steps = length[..., None] * np.stack([np.cos(theta), np.sin(theta)], axis=-1)
    x = np.empty((draws.runs, course.m + 1, 2))
    x[:, 0] = origin
    x[:, 1:] = origin + np.cumsum(steps, axis=1)
    if relocate_at is not None:
        x[:, l:] += course.waypoints[i] - x[:, l : l + 1]
    return x


def position_errors(course: Course, positions: ArrayLike) -> FloatArray:
    """``x_k − p_k`` (runs, m+1, 2) in m against the planned samples."""
    return np.asarray(positions, dtype=np.float64) - course.planned_points()[None]
