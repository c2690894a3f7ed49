"""``voa nav2-sim``: a simulated ROS 2 / Nav2 robot speaking rmw_zenoh, for tests and demos.

It drives our robot model (:class:`~robots.sim.simulator.SimRobot`: a waypoint path, Gaussian
motion noise, a growing belief) but talks as a Nav2 robot over rmw_zenoh does: the plan as a
``nav_msgs/msg/Path`` on ``<ns>/plan`` (again every few seconds, as Nav2 re-plans), its
estimate as ``geometry_msgs/msg/PoseWithCovarianceStamped`` on ``<ns>/amcl_pose``, every
sample with rmw_zenoh's attachment on the key of its distro's type hash, and liveliness
tokens for its node (``amcl``), its publishers and its ``initialpose`` subscription.  A pose
on ``<ns>/initialpose`` resets its estimate as AMCL does: to the given position with zero
covariance (localization), or fused with it for a covariance that is not zero.

Its ground truth goes out on our own ``robots/<id>/truth`` key (what a simulated helper
measures, and the evaluation records read), never on ROS topics.
"""

from __future__ import annotations

import argparse
import logging
import secrets
import signal
import sys
import threading
import time
from typing import Annotated, Any

import numpy as np
from pydantic import Field

from robots.ros2.attachment import decode_attachment, encode_attachment, gid_of
from robots.ros2.distros import Distro, type_hash
from robots.ros2.keys import endpoint_token, node_token, qos_string, topic_key
from robots.ros2.messages import MessageError, decode_pose, encode_path, encode_pose
from robots.wire.bus import BusOptions
from robots.wire.config import Metavar, add_options, load

log = logging.getLogger("voa.nav2sim")

PATH_TYPE = "nav_msgs/msg/Path"
POSE_TYPE = "geometry_msgs/msg/PoseWithCovarianceStamped"


class Nav2SimSettings(BusOptions):
    robot_id: Annotated[str, Field(pattern=r"^[A-Za-z0-9_-]{1,64}$"), Metavar("ID")] = Field(
        "nav1", description="the robot's id in our fleet (its truth key)"
    )
    namespace: Annotated[str, Metavar("NS")] = Field("/nav1", description="ROS namespace")
    domain: Annotated[int, Field(ge=0, le=232), Metavar("N")] = Field(0, description="ROS domain")
    distro: Distro = Field("jazzy", description="ROS 2 distro (its type hashes)")
    node: Annotated[str, Metavar("NAME")] = Field("amcl", description="the node's name")
    waypoints: Annotated[list[float], Metavar("X,Y,...")] = Field(
        default_factory=lambda: [10.0, 25.0, 60.0, 25.0], description="the path, map metres"
    )
    step_length: Annotated[float, Field(gt=0, allow_inf_nan=False), Metavar("M")] = 1.0
    speed: Annotated[float, Field(gt=0, allow_inf_nan=False), Metavar("M/S")] = 0.5
    q: Annotated[tuple[float, float, float], Metavar("XX,XY,YY")] = Field(
        (0.2, 0.0, 0.2), description="motion noise per step, m²"
    )
    map: Annotated[str, Metavar("SPEC")] = Field("paper:0", description="cost map (truth cost)")
    seed: int = Field(0, description="random seed")
    time_scale: Annotated[float, Field(gt=0, allow_inf_nan=False), Metavar("F")] = 1.0
    rate: Annotated[float, Field(gt=0, le=100, allow_inf_nan=False), Metavar("HZ")] = Field(
        5.0, description="poses per wall second"
    )
    replan_every: Annotated[float, Field(gt=0, allow_inf_nan=False), Metavar("SECONDS")] = Field(
        2.0, description="the path again every so many wall seconds"
    )


class Nav2Sim:
    def __init__(self, bus: Any, s: Nav2SimSettings) -> None:
        from robots.model.mapfiles import load_map
        from robots.model.motion import MotionNoise, Plan
        from robots.model.sensing import as_cov
        from robots.sim.simulator import SimRobot

        self.bus, self.s = bus, s
        pts = np.asarray(s.waypoints, dtype=np.float64)
        if pts.size < 4 or pts.size % 2:
            raise ValueError("--waypoints needs at least two x,y pairs")
        plan = Plan.from_waypoints(pts.reshape(-1, 2).tolist(), s.step_length)
        self.robot = SimRobot(
            s.robot_id,
            plan,
            MotionNoise(as_cov(s.q, "noise q")),
            load_map(s.map),
            seed=s.seed,
            plan_id="nav2",
            speed=s.speed,
        )
        self.lock = threading.Lock()
        zid = str(bus.session.info.zid())
        ns = s.namespace if s.namespace.startswith("/") else "/" + s.namespace
        self.ns = "" if ns == "/" else ns
        d = s.domain
        qos = qos_string(depth=10)
        tokens = [node_token(d, zid, 0, "/", self.ns or "/", s.node)]
        self.gids: dict[str, bytes] = {}
        self.seqs: dict[str, int] = {}
        for eid, (topic, ros_type, kind) in enumerate(
            [
                ("plan", PATH_TYPE, "MP"),
                ("amcl_pose", POSE_TYPE, "MP"),
                ("initialpose", POSE_TYPE, "MS"),
            ],
            start=1,
        ):
            tok = endpoint_token(
                d,
                zid,
                0,
                eid,
                kind,  # type: ignore[arg-type]
                "/",
                self.ns or "/",
                s.node,
                f"{self.ns}/{topic}",
                ros_type,
                type_hash(s.distro, ros_type),
                qos,
            )
            tokens.append(tok)
            self.gids[topic] = gid_of(tok)
            self.seqs[topic] = 0
        for tok in tokens:
            bus.token(tok)
        self.plan_key = topic_key(d, f"{self.ns}/plan", PATH_TYPE, s.distro)
        self.pose_key = topic_key(d, f"{self.ns}/amcl_pose", POSE_TYPE, s.distro)
        bus.subscribe(
            topic_key(d, f"{self.ns}/initialpose", POSE_TYPE, s.distro), self._on_initialpose
        )
        self._truth_key = bus.keys.truth(s.robot_id)
        self._truth_seq = 0
        self.initialposes = 0
        self.t0_ns = time.time_ns()

    def _put(self, topic: str, key: str, payload: bytes) -> None:
        self.seqs[topic] += 1
        att = encode_attachment(self.seqs[topic], time.time_ns(), self.gids[topic])
        self.bus.session.put(key, payload, attachment=att)

    def _stamp_ns(self) -> int:
        return self.t0_ns + int(self.robot.time * 1e9)

    def publish_path(self) -> None:
        with self.lock:
            points = self.robot.plan.points[self.robot.step :]
            if len(points) < 2:
                return
            raw = encode_path(points, "map", self._stamp_ns(), self.s.distro)
        self._put("plan", self.plan_key, raw)

    def publish_pose(self) -> None:
        from robots.wire.protocol import TruthMsg, encode, encoding_of

        with self.lock:
            b, t = self.robot.belief(), self.robot.truth()
            yaw = 0.0
            raw = encode_pose(
                float(b.mean[0]), float(b.mean[1]), yaw, b.cov, "map", self._stamp_ns(),
                self.s.distro,
            )  # fmt: skip
            truth = TruthMsg(
                schema="voa.truth/1",
                robot_id=self.s.robot_id,
                plan_id="nav2",
                seq=self._truth_seq,
                stamp=self.robot.time,
                step=t.step,
                position=(float(t.position[0]), float(t.position[1])),
                executed_cost=t.executed_cost,
                finished=t.finished,
            )
            self._truth_seq += 1
        self._put("amcl_pose", self.pose_key, raw)
        self.bus.session.put(self._truth_key, encode(truth), encoding=encoding_of(truth))

    def _on_initialpose(self, sample: Any) -> None:
        try:
            if sample.attachment is None:
                raise ValueError("no attachment")
            decode_attachment(sample.attachment.to_bytes())
            pose = decode_pose(sample.payload.to_bytes(), self.s.distro)
        except (MessageError, ValueError) as exc:
            log.warning("initialpose refused: %s", exc)
            return
        cov = np.asarray(pose.cov_xy, dtype=np.float64)
        with self.lock:
            step = self.robot.step
            if float(np.abs(cov).max()) == 0.0:
                outcome = self.robot.request_assist("localization", step)
            else:
                outcome = self.robot.request_assist(
                    "approx_localization", step, fix_cov=cov, fix=(pose.x, pose.y)
                )
            self.initialposes += 1
        log.info(
            "initialpose (%.3f, %.3f) cov %s at step %d: %s (%s)",
            pose.x,
            pose.y,
            cov.tolist(),
            step,
            outcome.reason,
            outcome.detail,
        )

    def run(self, stop: threading.Event) -> None:
        t0 = time.monotonic()
        last_path = -1e9
        period = 1.0 / self.s.rate
        while not stop.is_set():
            wall = time.monotonic()
            now = (wall - t0) * self.s.time_scale
            with self.lock:
                while not self.robot.finished and self.robot.next_time <= now:
                    for event in self.robot.advance():
                        log.info("%s: %s", self.s.robot_id, event)
            if wall - last_path >= self.s.replan_every:
                self.publish_path()
                last_path = wall
            self.publish_pose()
            stop.wait(period)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_options(parser, Nav2SimSettings)


def run(args: argparse.Namespace) -> int:
    from robots.wire.bus import open_session

    logging.basicConfig(
        level=logging.INFO, stream=sys.stderr, format="%(asctime)s %(name)s %(message)s"
    )
    try:
        settings = load(Nav2SimSettings, args)
        bus_settings = settings.bus(identity=f"robots-{settings.robot_id}")
    except ValueError as exc:
        print(f"voa: error: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    with open_session(bus_settings) as bus:
        sim = Nav2Sim(bus, settings)
        log.info(
            "nav2-sim %s up: %s %s, m=%d steps (%s)",
            settings.robot_id,
            settings.distro,
            sim.ns or "/",
            sim.robot.plan.m,
            secrets.token_hex(3),
        )
        sim.run(stop)
    return 0
