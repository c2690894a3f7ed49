"""One ROS 2 robot in our protocol: Nav2 paths → plans, pose estimates → beliefs, our
assists → AMCL's ``initialpose`` (pure: bytes and messages in, messages out, no session).

- **Plan.** A ``nav_msgs/msg/Path`` (metres, map frame) resampled at the configured step
  length is the robot's plan; its id is a hash of the resampled points.  Nav2 re-plans about
  once a second with paths that differ by centimetres, and each new plan would cost the robot
  its VOA table, so a path replaces the plan only when it leaves it by more than
  ``replan_tolerance_m`` or ends elsewhere.
- **Belief.** A ``geometry_msgs/msg/PoseWithCovarianceStamped``: the mean is the pose's x, y,
  the covariance the x/y block of its 6×6, the step the robot's progress along the plan
  (:class:`~robots.ros2.progress.Progress`: nearest step ahead, monotone), the stamp the
  message's own clock since the robot's first pose.  After a localization the robot is
  ``correcting`` until its pose is back within tolerance of the assisted step's point.
- **Assist.** Localization (and approx_localization) is delivered the way Nav2 takes it: a
  pose on ``initialpose`` at the position the helper measured (the assist's ``fix``), with the
  helper's fix covariance (zero for localization), once the robot has reached the assisted
  step.  Relocation is refused unless the robot accepts it (then: initialpose at ``p_l``,
  zero covariance — someone has put the robot back on its plan).
"""

from __future__ import annotations

import copy
import hashlib
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from pydantic import ValidationError

from robots.model.motion import Plan
from robots.ros2.config import Ros2Robot
from robots.ros2.messages import MessageError, decode_path, decode_pose, encode_pose
from robots.ros2.progress import Progress
from robots.wire.protocol import AssistMsg, BeliefMsg, NoiseMsg, PlanMsg

FloatArray = NDArray[np.float64]
#: PlanMsg holds at most this many waypoints: a longer path is resampled more coarsely.
MAX_WAYPOINTS = 1000


@dataclass(frozen=True)
class InitialPose:
    """What to put on the robot's ``initialpose`` topic: the CDR payload, and why."""

    payload: bytes
    decision_id: str
    kind: str
    step: int


def resample(points: FloatArray, spacing: float) -> FloatArray:
    """``points`` (n, 2) as waypoints about ``spacing`` apart along the polyline (the first
    and the last kept), at most :data:`MAX_WAYPOINTS`."""
    seg = np.hypot(*np.diff(points, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    total = float(s[-1])
    if not total > 0:
        raise MessageError("short_path", "the path has no length")
    spacing = max(spacing, total / (MAX_WAYPOINTS - 1))
    at = np.append(np.arange(0.0, total, spacing), total)
    if at.size >= 2 and at[-1] - at[-2] < 1e-9:
        at = at[:-1]
    x = np.interp(at, s, points[:, 0])
    y = np.interp(at, s, points[:, 1])
    return np.column_stack([x, y])


def _distance_to_polyline(p: FloatArray, line: FloatArray) -> FloatArray:
    """Distance of each point of ``p`` (k, 2) to the polyline ``line`` (n, 2)."""
    a, b = line[:-1], line[1:]
    ab = b - a
    ap = p[:, None, :] - a[None, :, :]
    den = np.maximum((ab * ab).sum(axis=1), 1e-18)
    t = np.clip((ap * ab[None]).sum(axis=2) / den[None], 0.0, 1.0)
    closest = a[None] + t[..., None] * ab[None]
    return np.asarray(np.hypot(*(p[:, None, :] - closest).transpose(2, 0, 1)).min(axis=1))


class RobotBridge:
    """The adapter's state of one robot: its plan, progress, beliefs' sequence and the
    assist it holds until the robot reaches the step."""

    def __init__(self, config: Ros2Robot, run_id: str) -> None:
        self.config = config
        self.run_id = run_id
        self.plan: PlanMsg | None = None
        self._points: FloatArray | None = None
        self._progress: Progress | None = None
        self._seq = 0
        self._t0_ns: int | None = None
        self._last_stamp = 0.0
        #: The assist waiting for the robot to reach its step, and the one delivered last
        #: (the robot corrects towards the plan after it).
        self._pending: AssistMsg | None = None
        self._correcting_at: int | None = None
        self._acted: set[str] = set()
        #: The heading of the latest pose: the initialpose keeps it (the helper measures a
        #: position, not a heading).
        self._yaw = 0.0

    # --- plans -------------------------------------------------------------------------------

    def on_path(self, raw: bytes) -> PlanMsg | None:
        """A Nav2 path: the new plan, or None when it keeps the current one.  MessageError
        (its ``reason`` the counter's label) for one that is not used."""
        path = decode_path(raw, self.config.distro)  # finite, at least one pose
        points = np.asarray(path.points, dtype=np.float64).reshape(-1, 2)
        if points.shape[0] < 2:
            raise MessageError("short_path", f"{points.shape[0]} pose(s)")
        waypoints = resample(points, self.config.step_length)
        if self._points is not None and self._same_plan(waypoints):
            return None
        digest = hashlib.sha256(np.round(waypoints, 4).tobytes()).hexdigest()[:12]
        c = self.config
        xx, xy, yy = c.q
        self.plan = PlanMsg(
            schema="voa.plan/1",
            robot_id=c.id,
            plan_id=f"ros-{digest}",
            waypoints=[(float(x), float(y)) for x, y in waypoints],
            step_length=c.step_length,
            noise=NoiseMsg(q=((xx, xy), (xy, yy))),
            speed=c.speed,
            sensing=None,
            measured_fix=True,
        )
        plan = Plan.from_waypoints(self.plan.waypoints, c.step_length)
        self._points = np.asarray(plan.points, dtype=np.float64)
        self._progress = Progress(self._points, c.progress_tolerance_m, c.progress_window)
        self._pending, self._correcting_at = None, None
        return self.plan

    def _same_plan(self, waypoints: FloatArray) -> bool:
        assert self._points is not None
        tol = self.config.replan_tolerance_m
        if math.dist(tuple(waypoints[-1]), tuple(self._points[-1])) > tol:
            return False  # another goal
        return bool(_distance_to_polyline(waypoints, self._points).max() <= tol)

    # --- beliefs -----------------------------------------------------------------------------

    def on_pose(self, raw: bytes) -> tuple[BeliefMsg, InitialPose | None]:
        """A pose estimate: the belief it gives, and the initialpose due now (the robot
        reached the step of the assist it holds), if any.  MessageError for one that is not
        used."""
        pose = decode_pose(raw, self.config.distro)  # finite position and x/y block
        if self.plan is None or self._progress is None or self._points is None:
            raise MessageError("no_plan", "a pose before any path")
        cov = np.asarray(pose.cov_xy, dtype=np.float64)
        if self._t0_ns is None:
            self._t0_ns = pose.stamp_ns
        stamp = max(self._last_stamp, (pose.stamp_ns - self._t0_ns) / 1e9)
        # Worked out on copies, kept only once the belief is valid: a rejected pose changes
        # nothing.
        progress, correcting_at, correcting = copy.copy(self._progress), self._correcting_at, False
        if correcting_at is not None:
            # Back to the plan after a localization: the step stays where the fix was until
            # the robot is near that point again (its progress is not moved by the detour).
            target = self._points[min(correcting_at, len(self._points) - 1)]
            off = math.dist((pose.x, pose.y), (float(target[0]), float(target[1])))
            if off > self.config.progress_tolerance_m:
                correcting = True
            else:
                correcting_at = None
        step = progress.step if correcting else progress.update(pose.x, pose.y)
        c = cov.tolist()
        try:
            belief = BeliefMsg(
                schema="voa.belief/1",
                robot_id=self.config.id,
                plan_id=self.plan.plan_id,
                seq=self._seq,
                stamp=stamp,
                step=step,
                mean=(pose.x, pose.y),
                cov=((c[0][0], c[0][1]), (c[1][0], c[1][1])),
                correcting=correcting,
                fixed=False,
                run_id=self.run_id,
            )
        except ValidationError as exc:  # the wire's own rule (symmetric PSD within tolerance)
            raise MessageError("non_psd", exc.errors()[0]["msg"]) from None
        self._progress, self._correcting_at = progress, correcting_at
        self._last_stamp = stamp
        self._yaw = pose.yaw
        self._seq += 1
        return belief, self._due(step, pose.stamp_ns, pose.frame_id)

    # --- assists -----------------------------------------------------------------------------

    def on_assist(self, msg: AssistMsg) -> str:
        """Hold ``msg`` until the robot reaches its step: ``accepted``/``pending``, or the
        reason it is refused (``relocation_refused``, ``wrong_plan``, ``no_fix``, …)."""
        c = self.config
        if msg.robot_id != c.id:
            return "wrong_robot"
        if self.plan is None or msg.plan_id not in (None, self.plan.plan_id):
            return "wrong_plan"
        if msg.run_id is not None and msg.run_id != self.run_id:
            return "wrong_run"
        if msg.decision_id in self._acted:
            return "replayed"
        if msg.kind == "relocation" and not c.accept_relocation:
            return "relocation_refused"
        if msg.kind != "relocation" and msg.fix is None:
            return "no_fix"  # AMCL needs the position the helper measured
        assert self._progress is not None and self._points is not None
        if msg.step >= len(self._points) - 1:
            return "beyond_plan"
        if msg.step < self._progress.step:
            return "passed"
        if self._pending is not None and self._pending.decision_id == msg.decision_id:
            self._pending = msg  # sent again: the newest measurement
            return "pending"
        self._pending = msg
        return "accepted"

    def _due(self, step: int, stamp_ns: int, frame_id: str) -> InitialPose | None:
        msg = self._pending
        if msg is None or step < msg.step:
            return None
        self._pending = None
        self._acted.add(msg.decision_id)
        c = self.config
        if msg.kind == "relocation":
            assert self._points is not None
            x, y = (float(v) for v in self._points[min(msg.step, len(self._points) - 1)])
            cov = ((0.0, 0.0), (0.0, 0.0))
        else:
            assert msg.fix is not None
            x, y = float(msg.fix[0]), float(msg.fix[1])
            cov = msg.fix_cov if msg.fix_cov is not None else ((0.0, 0.0), (0.0, 0.0))
            self._correcting_at = msg.step
        payload = encode_pose(
            x,
            y,
            self._yaw,
            cov,
            frame_id or "map",
            stamp_ns,
            c.distro,
            yaw_var=c.initialpose_yaw_var,
        )
        return InitialPose(payload, msg.decision_id, msg.kind, msg.step)
