"""CDR payloads of the two Nav2 messages the adapter reads, and of those it writes, as plain
dataclasses (rosbags' message objects stay inside this module).

- ``nav_msgs/msg/Path``: the plan a Nav2 planner publishes (``/plan``), read by
  :func:`decode_path`; :func:`encode_path` writes one for a simulated Nav2 robot.
- ``geometry_msgs/msg/PoseWithCovarianceStamped``: the pose estimate AMCL publishes
  (``/amcl_pose``), read by :func:`decode_pose`; :func:`encode_pose` writes one, as AMCL takes
  it on ``/initialpose``.

Payloads are ROS 2's CDR with its 4-byte encapsulation header (``00 01 00 00`` little endian,
``00 00`` big endian also read).  Positions are in metres in the message's ``frame_id``,
stamps ns since the epoch of the robot's clock.  Anything that cannot be used raises
:class:`MessageError` with a ``reason`` a receiver can count.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Final

import numpy as np
from numpy.typing import ArrayLike
from rosbags.serde import SerdeError

from robots.ros2.distros import Distro, typestore

PATH: Final = "nav_msgs/msg/Path"
POSE_WITH_COVARIANCE_STAMPED: Final = "geometry_msgs/msg/PoseWithCovarianceStamped"

_NS: Final = 1_000_000_000
_INT32_MAX: Final = 2**31 - 1
#: The x/y block's entries in the row-major 6×6 covariance (x, y, z, roll, pitch, yaw).
_XX, _XY, _YX, _YY, _YAWYAW = 0, 1, 6, 7, 35

Matrix2 = tuple[tuple[float, float], tuple[float, float]]


class MessageError(ValueError):
    """A payload that is refused.  ``reason`` is the counter label: ``malformed`` (truncated,
    bad CDR header, garbage), ``non_finite`` (NaN/inf), ``empty_path``, ``bad_orientation``
    (a zero quaternion), ``bad_value`` (arguments to an encoder that do not fit the message)."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


@dataclass(frozen=True)
class PathMsg:
    """A Nav2 path: the header's frame and stamp (ns), and the poses' (x, y) in metres.  The
    poses' own headers, z and orientations are not kept."""

    frame_id: str
    stamp_ns: int
    points: list[tuple[float, float]]


@dataclass(frozen=True)
class PoseEstimate:
    """A planar pose estimate: position (m), yaw (rad, in (−π, π]) and ``cov_xy``, the x/y
    block of the 6×6 covariance (m²; row-major entries 0, 1, 6, 7)."""

    frame_id: str
    stamp_ns: int
    x: float
    y: float
    yaw: float
    cov_xy: Matrix2


def decode_path(raw: bytes, distro: Distro) -> PathMsg:
    """Read a ``nav_msgs/msg/Path``.  ``MessageError``: ``malformed``, ``empty_path`` (no
    poses), ``non_finite`` (a pose's x or y)."""
    msg = _deserialize(raw, PATH, distro)
    points = [(float(p.pose.position.x), float(p.pose.position.y)) for p in msg.poses]
    if not points:
        raise MessageError("empty_path", "the path has no poses")
    if not all(math.isfinite(x) and math.isfinite(y) for x, y in points):
        raise MessageError("non_finite", "a pose of the path is NaN or infinite")
    return PathMsg(str(msg.header.frame_id), _stamp_ns(msg.header.stamp), points)


def decode_pose(raw: bytes, distro: Distro) -> PoseEstimate:
    """Read a ``geometry_msgs/msg/PoseWithCovarianceStamped`` as a planar estimate.

    ``yaw = atan2(2(wz + xy), w² + x² − y² − z²)`` of the orientation quaternion (unchanged by
    its scale).  ``MessageError``: ``malformed``; ``non_finite`` (x, y, the quaternion or the
    x/y covariance block; other entries are not read); ``bad_orientation`` (a zero
    quaternion).  The covariance block is returned as sent: whether it is symmetric positive
    semi-definite is for the receiver to check."""
    msg = _deserialize(raw, POSE_WITH_COVARIANCE_STAMPED, distro)
    position, q = msg.pose.pose.position, msg.pose.pose.orientation
    cov = np.asarray(msg.pose.covariance, dtype=np.float64)
    x, y = float(position.x), float(position.y)
    qx, qy, qz, qw = float(q.x), float(q.y), float(q.z), float(q.w)
    block = cov[[_XX, _XY, _YX, _YY]]
    if not (all(map(math.isfinite, (x, y, qx, qy, qz, qw))) and np.isfinite(block).all()):
        raise MessageError("non_finite", "the pose or its x/y covariance is NaN or infinite")
    if qx == qy == qz == qw == 0.0:
        raise MessageError("bad_orientation", "the orientation quaternion is zero")
    yaw = math.atan2(2.0 * (qw * qz + qx * qy), qw * qw + qx * qx - qy * qy - qz * qz)
    a, b, c, d = (float(v) for v in block)
    return PoseEstimate(
        str(msg.header.frame_id), _stamp_ns(msg.header.stamp), x, y, yaw, ((a, b), (c, d))
    )


def encode_pose(
    x: float,
    y: float,
    yaw: float,
    cov_xy: ArrayLike,
    frame_id: str,
    stamp_ns: int,
    distro: Distro,
    yaw_var: float = 0.0,
) -> bytes:
    """CDR of a ``geometry_msgs/msg/PoseWithCovarianceStamped`` at (x, y) m, heading ``yaw``
    rad (z = 0, rotation about z only).

    The 6×6 covariance is zero but for the x/y block (``cov_xy``, 2×2, m²) and the yaw
    variance ``yaw_var`` (rad², entry 35).  Its default 0.0 states the heading exactly: sent
    to AMCL's ``initialpose`` it sets every particle to ``yaw``, so pass the robot's own
    yaw variance (AMCL's usual initial value is 0.0685) to leave the heading as uncertain as
    it was.  ``MessageError`` ``non_finite`` / ``bad_value`` for arguments that do not fit
    (a negative yaw variance, a stamp before the epoch or past int32 seconds)."""
    cov = np.asarray(cov_xy, dtype=np.float64)
    if cov.shape != (2, 2):
        raise MessageError("bad_value", f"cov_xy must be 2×2, got shape {cov.shape}")
    if not (all(map(math.isfinite, (x, y, yaw, yaw_var))) and np.isfinite(cov).all()):
        raise MessageError("non_finite", "the pose, yaw variance or covariance is NaN or infinite")
    if yaw_var < 0:
        raise MessageError("bad_value", f"yaw variance must be ≥ 0, got {yaw_var}")
    store = typestore(distro)
    t = store.types
    covariance = np.zeros(36, dtype=np.float64)
    covariance[[_XX, _XY, _YX, _YY]] = cov.reshape(4)
    covariance[_YAWYAW] = yaw_var
    msg = t[POSE_WITH_COVARIANCE_STAMPED](
        header=_header(t, frame_id, stamp_ns),
        pose=t["geometry_msgs/msg/PoseWithCovariance"](
            pose=_pose(t, float(x), float(y), float(yaw)), covariance=covariance
        ),
    )
    return bytes(store.serialize_cdr(msg, POSE_WITH_COVARIANCE_STAMPED))


def encode_path(points: ArrayLike, frame_id: str, stamp_ns: int, distro: Distro) -> bytes:
    """CDR of a ``nav_msgs/msg/Path`` through ``points`` ((n, 2) m), as a Nav2 planner would
    publish it: every pose stamped and framed like the path, heading towards the next point
    (the last keeps the heading of the one before).  ``MessageError`` ``empty_path``,
    ``non_finite`` or ``bad_value`` (not (n, 2); a stamp that does not fit)."""
    p = np.asarray(points, dtype=np.float64)
    if p.size == 0:
        raise MessageError("empty_path", "a path needs at least one point")
    if p.ndim != 2 or p.shape[1] != 2:
        raise MessageError("bad_value", f"points must be (n, 2), got shape {p.shape}")
    if not np.isfinite(p).all():
        raise MessageError("non_finite", "a point of the path is NaN or infinite")
    d = np.diff(p, axis=0)
    headings = np.arctan2(d[:, 1], d[:, 0]) if len(d) else np.zeros(0)
    yaws = np.append(headings, headings[-1] if len(headings) else 0.0)
    store = typestore(distro)
    t = store.types
    header = _header(t, frame_id, stamp_ns)
    poses = [
        t["geometry_msgs/msg/PoseStamped"](header=header, pose=_pose(t, float(x), float(y), yaw))
        for (x, y), yaw in zip(p.tolist(), yaws.tolist(), strict=True)
    ]
    return bytes(store.serialize_cdr(t[PATH](header=header, poses=poses), PATH))


def _deserialize(raw: bytes, typename: str, distro: Distro) -> Any:
    try:
        return typestore(distro).deserialize_cdr(bytes(raw), typename)
    except (SerdeError, ValueError, IndexError, TypeError) as e:
        raise MessageError("malformed", f"not a CDR {typename}: {e}") from None


def _stamp_ns(stamp: Any) -> int:
    return int(stamp.sec) * _NS + int(stamp.nanosec)


def _header(types: dict[str, Any], frame_id: str, stamp_ns: int) -> Any:
    if not isinstance(frame_id, str):
        raise MessageError("bad_value", f"frame_id must be a string, got {frame_id!r}")
    if isinstance(stamp_ns, bool) or not isinstance(stamp_ns, int):
        raise MessageError("bad_value", f"stamp must be integer ns, got {stamp_ns!r}")
    sec, nanosec = divmod(stamp_ns, _NS)
    if not 0 <= sec <= _INT32_MAX:
        raise MessageError("bad_value", f"stamp {stamp_ns} ns is outside int32 seconds ≥ 0")
    stamp = types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec)
    return types["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id)


def _pose(types: dict[str, Any], x: float, y: float, yaw: float) -> Any:
    position = types["geometry_msgs/msg/Point"](x=x, y=y, z=0.0)
    orientation = types["geometry_msgs/msg/Quaternion"](
        x=0.0, y=0.0, z=math.sin(yaw / 2.0), w=math.cos(yaw / 2.0)
    )
    return types["geometry_msgs/msg/Pose"](position=position, orientation=orientation)
