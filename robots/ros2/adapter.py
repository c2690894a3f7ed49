"""``voa ros2-adapter --config FILE``: ROS 2 / Nav2 robots in our fleet, over the same router.

Since rmw_zenoh a ROS 2 system's topics are Zenoh keys with CDR payloads, so one process can
serve many ROS robots without a bridge of DDS: for each robot of its configuration
(:mod:`robots.ros2.config`) it subscribes to the robot's Nav2 path and pose-with-covariance
topics (``<domain>/<topic>/<dds type>/<type hash>``), turns them into our plans and beliefs
(:mod:`robots.ros2.bridge`), declares the robot's ``alive/robots/<id>`` token while the
robot's node holds its rmw_zenoh liveliness token (``@ros2_lv/<domain>/…/NN/…/<node>``), and
delivers our localization assists on the robot's ``initialpose`` topic, as Nav2 takes them.

Every ROS sample needs rmw_zenoh's attachment (sequence number, timestamp, GID) and the type
hash of the robot's distro; a sample without one, of another hash, with CDR that does not
decode, or a covariance that is not PSD is rejected: logged (the first of each kind per
robot, then every hundredth) and counted.  The counts, each robot's state and what it
received go out every ``--status-interval`` seconds on ``<fleet>/adapters/<name>`` (JSON,
schema ``voa.adapter/1``) and in the log at exit.

The adapter takes part in the ROS graph too: a node ``voa_ros2_adapter`` with a subscription
token per topic it reads and a publisher token per ``initialpose`` it writes, so ``ros2 node
info`` shows it beside the robots.
"""

from __future__ import annotations

import argparse
import json
import logging
import secrets
import signal
import sys
import threading
import time
from collections import Counter
from typing import Annotated, Any

from pydantic import Field

from robots.ros2.attachment import AttachmentError, decode_attachment, encode_attachment, gid_of
from robots.ros2.bridge import RobotBridge
from robots.ros2.config import AdapterConfig, ConfigFileError, Ros2Robot, load_config
from robots.ros2.distros import type_hash
from robots.ros2.keys import (
    KeyFormatError,
    endpoint_token,
    liveliness_prefix,
    node_token,
    parse_token,
    parse_topic_key,
    qos_string,
    topic_key,
    topic_key_any_hash,
)
from robots.ros2.messages import MessageError
from robots.wire.bus import BusOptions
from robots.wire.config import Metavar, add_options, load
from robots.wire.protocol import AssistMsg, ProtocolError, decode, encode, encoding_of

log = logging.getLogger("voa.ros2")

PATH_TYPE = "nav_msgs/msg/Path"
POSE_TYPE = "geometry_msgs/msg/PoseWithCovarianceStamped"
ADAPTER_SCHEMA = "voa.adapter/1"
#: The adapter's own node in the ROS graph.
ADAPTER_NODE = "voa_ros2_adapter"


class AdapterSettings(BusOptions):
    config: Annotated[str | None, Metavar("FILE")] = Field(
        None, description="the ROS 2 robots to serve (YAML or JSON, see docs/ros2.md); required"
    )
    name: Annotated[str, Field(pattern=r"^[A-Za-z0-9_-]{1,64}$"), Metavar("NAME")] = Field(
        "ros2", description="this adapter's name: its status key <fleet>/adapters/NAME"
    )
    status_interval: Annotated[
        float, Field(gt=0, le=3600, allow_inf_nan=False), Metavar("SECONDS")
    ] = Field(2.0, description="how often the status document goes out")


class _Robot:
    """One ROS robot's link: its bridge, keys, our publishers and its liveliness."""

    def __init__(self, config: Ros2Robot, bridge: RobotBridge) -> None:
        self.config = config
        self.bridge = bridge
        d = config.distro
        self.plan_hash = type_hash(d, PATH_TYPE)
        self.pose_hash = type_hash(d, POSE_TYPE)
        self.initialpose_key = topic_key(
            config.domain, config.topic(config.topics.initialpose), POSE_TYPE, d
        )
        #: Liveliness tokens of the robot's node seen alive (keys), and our token for it.
        self.alive: set[str] = set()
        self.token: Any = None
        self.seq = 0
        self.gid = b""


class Adapter:
    """The imperative shell: zenoh callbacks in, our protocol and ROS topics out."""

    def __init__(self, bus: Any, config: AdapterConfig, name: str) -> None:
        self.bus = bus
        self.keys = bus.keys
        self.name = name
        self.run_id = f"run-{secrets.token_hex(6)}"
        self.lock = threading.Lock()
        self.received: Counter[tuple[str, str]] = Counter()
        self.rejected: Counter[tuple[str, str, str]] = Counter()
        self.assists: Counter[tuple[str, str]] = Counter()
        self.robots: dict[str, _Robot] = {}
        self._belief_encoding = encoding_of("voa.belief/1")
        self._plan_encoding = encoding_of("voa.plan/1")
        zid = str(bus.session.info.zid())
        self._zid = zid
        self._next_eid = 1  # 0 is the adapter's node
        domains = sorted({r.domain for r in config.robots})
        for domain in domains:
            bus.token(node_token(domain, zid, 0, "/", "/", ADAPTER_NODE))
        for rc in config.robots:
            robot = _Robot(rc, RobotBridge(rc, self.run_id))
            self.robots[rc.id] = robot
            self._declare(robot)
        for domain in domains:
            bus.subscribe_liveliness(f"{liveliness_prefix(domain)}/**", self._on_token)

    def _eid(self) -> int:
        eid, self._next_eid = self._next_eid, self._next_eid + 1
        return eid

    def _declare(self, robot: _Robot) -> None:
        rc, bus, keys = robot.config, self.bus, self.keys
        rid = rc.id
        for topic, ros_type, kind in (
            (rc.topics.plan, PATH_TYPE, "plan"),
            (rc.topics.pose, POSE_TYPE, "pose"),
        ):
            fq = rc.topic(topic)
            bus.subscribe(topic_key_any_hash(rc.domain, fq, ros_type), self._receiver(robot, kind))
            bus.token(
                endpoint_token(
                    rc.domain,
                    self._zid,
                    0,
                    self._eid(),
                    "MS",
                    "/",
                    "/",
                    ADAPTER_NODE,
                    fq,
                    ros_type,
                    type_hash(rc.distro, ros_type),
                    qos_string(depth=10),
                )
            )
        pub_token = endpoint_token(
            rc.domain,
            self._zid,
            0,
            self._eid(),
            "MP",
            "/",
            "/",
            ADAPTER_NODE,
            rc.topic(rc.topics.initialpose),
            POSE_TYPE,
            robot.pose_hash,
            qos_string(depth=10),
        )
        bus.token(pub_token)
        robot.gid = gid_of(pub_token)
        bus.queryable(keys.plan(rid), self._plan_replier(robot))
        bus.subscribe(keys.assist(rid), self._assist_receiver(robot))
        log.info(
            "robot %s: ROS %s domain %d namespace %s, node %s",
            rid,
            rc.distro,
            rc.domain,
            rc.namespace or "/",
            rc.node,
        )

    # --- ROS → our protocol ------------------------------------------------------------------

    def _receiver(self, robot: _Robot, kind: str) -> Any:
        def receive(sample: Any) -> None:
            try:
                self._on_ros(robot, kind, sample)
            except Exception:  # a bug must not end zenoh's callback thread
                log.exception("robot %s: %s sample failed", robot.config.id, kind)

        return receive

    def _on_ros(self, robot: _Robot, kind: str, sample: Any) -> None:
        rid = robot.config.id
        with self.lock:
            self.received[(rid, kind)] += 1
            try:
                want = robot.plan_hash if kind == "plan" else robot.pose_hash
                try:
                    got = parse_topic_key(str(sample.key_expr)).type_hash
                except KeyFormatError as exc:
                    raise MessageError("key", str(exc)) from None
                if got != want:
                    raise MessageError("type_hash", f"{got}, {robot.config.distro} has {want}")
                raw = sample.attachment
                if raw is None:
                    raise MessageError("attachment", "no rmw_zenoh attachment")
                try:
                    decode_attachment(raw.to_bytes())
                except AttachmentError as exc:
                    raise MessageError("attachment", str(exc)) from None
                payload = sample.payload.to_bytes()
                if kind == "plan":
                    plan = robot.bridge.on_path(payload)
                    if plan is not None:
                        self._put_plan(robot)
                        log.info(
                            "robot %s: plan %s, %d waypoints",
                            rid,
                            plan.plan_id,
                            len(plan.waypoints),
                        )
                    return
                belief, due = robot.bridge.on_pose(payload)
            except MessageError as exc:
                self._reject(rid, kind, exc)
                return
            self.bus.session.put(
                self.keys.belief(rid), encode(belief), encoding=self._belief_encoding
            )
            if due is not None:
                robot.seq += 1
                self.bus.session.put(
                    robot.initialpose_key,
                    due.payload,
                    attachment=encode_attachment(robot.seq, time.time_ns(), robot.gid),
                )
                log.info(
                    "robot %s: %s of decision %s delivered at step %d (initialpose)",
                    rid,
                    due.kind,
                    due.decision_id,
                    due.step,
                )

    def _reject(self, rid: str, kind: str, exc: MessageError) -> None:
        """Caller holds the lock."""
        key = (rid, kind, exc.reason)
        self.rejected[key] += 1
        n = self.rejected[key]
        if n == 1 or n % 100 == 0:
            log.warning("robot %s: %s rejected: %s (%d so far)", rid, kind, exc, n)

    def _put_plan(self, robot: _Robot) -> None:
        plan = robot.bridge.plan
        if plan is not None:
            self.bus.session.put(
                self.keys.plan(robot.config.id), encode(plan), encoding=self._plan_encoding
            )

    def _plan_replier(self, robot: _Robot) -> Any:
        def reply(query: Any) -> None:
            with self.lock:
                plan = robot.bridge.plan
            if plan is not None:
                query.reply(
                    self.keys.plan(robot.config.id), encode(plan), encoding=self._plan_encoding
                )

        return reply

    # --- our assists → ROS ---------------------------------------------------------------------

    def _assist_receiver(self, robot: _Robot) -> Any:
        def receive(sample: Any) -> None:
            rid = robot.config.id
            try:
                msg = decode(sample.payload.to_bytes(), AssistMsg)
            except ProtocolError as exc:
                with self.lock:
                    self.assists[(rid, exc.reason)] += 1
                log.warning("robot %s: assist rejected: %s (%s)", rid, exc.reason, exc.detail)
                return
            with self.lock:
                outcome = robot.bridge.on_assist(msg)
                self.assists[(rid, outcome)] += 1
            level = logging.INFO if outcome in ("accepted", "pending") else logging.WARNING
            if outcome != "pending":
                why = (
                    "relocation is refused: this robot is not configured to accept it "
                    "(accept_relocation)"
                    if outcome == "relocation_refused"
                    else outcome
                )
                log.log(
                    level,
                    "robot %s: assist %s %s at step %d: %s",
                    rid,
                    msg.decision_id,
                    msg.kind,
                    msg.step,
                    why,
                )

        return receive

    # --- liveliness ---------------------------------------------------------------------------

    def _on_token(self, sample: Any) -> None:
        import zenoh

        key = str(sample.key_expr)
        try:
            token = parse_token(key)
        except KeyFormatError:
            return  # not ours to judge: other tools put tokens there too
        if token.kind != "NN" or token.zid == self._zid:
            return
        alive = sample.kind == zenoh.SampleKind.PUT
        with self.lock:
            for robot in self.robots.values():
                rc = robot.config
                if (
                    token.domain != rc.domain
                    or token.node != rc.node
                    or token.namespace.rstrip("/") != rc.namespace
                ):
                    continue
                was = bool(robot.alive)
                if alive:
                    robot.alive.add(key)
                else:
                    robot.alive.discard(key)
                if bool(robot.alive) != was:
                    self._set_online(robot, bool(robot.alive))

    def _set_online(self, robot: _Robot, online: bool) -> None:
        """Caller holds the lock."""
        rid = robot.config.id
        if online:
            robot.token = self.bus.session.liveliness().declare_token(self.keys.alive_robot(rid))
            self._put_plan(robot)
            log.info("robot %s: online (its node %s is up)", rid, robot.config.node)
        elif robot.token is not None:
            robot.token.undeclare()
            robot.token = None
            log.info("robot %s: offline (its node %s is gone)", rid, robot.config.node)

    # --- status --------------------------------------------------------------------------------

    def status(self) -> dict[str, Any]:
        with self.lock:
            robots = {}
            for rid, robot in self.robots.items():
                plan = robot.bridge.plan
                robots[rid] = {
                    "online": bool(robot.alive),
                    "plan_id": None if plan is None else plan.plan_id,
                    "received": {k: n for (r, k), n in self.received.items() if r == rid},
                    "rejected": {
                        f"{k}/{why}": n for (r, k, why), n in self.rejected.items() if r == rid
                    },
                    "assists": {o: n for (r, o), n in self.assists.items() if r == rid},
                }
            return {
                "schema": ADAPTER_SCHEMA,
                "name": self.name,
                "run_id": self.run_id,
                "stamp": time.time(),
                "robots": robots,
                "rejected_total": sum(self.rejected.values()),
            }

    def publish_status(self) -> None:
        self.bus.session.put(
            f"{self.keys.fleet}/adapters/{self.name}",
            json.dumps(self.status()).encode(),
            encoding="application/json",
        )

    def close(self) -> None:
        with self.lock:
            for robot in self.robots.values():
                if robot.token is not None:
                    robot.token.undeclare()
                    robot.token = None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_options(parser, AdapterSettings)


def run(args: argparse.Namespace) -> int:
    from robots.wire.bus import open_session
    from robots.wire.security import robots_identity

    logging.basicConfig(
        level=logging.INFO, stream=sys.stderr, format="%(asctime)s %(name)s %(message)s"
    )
    try:
        settings = load(AdapterSettings, args)
        if not settings.config:
            raise ConfigFileError("give the robots to serve: --config FILE (VOA_CONFIG)")
        config = load_config(settings.config)
        bus_settings = settings.bus(identity=robots_identity(settings.name))
    except (ConfigFileError, ValueError) as exc:
        print(f"voa: error: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    with open_session(bus_settings) as bus:
        adapter = Adapter(bus, config, settings.name)
        log.info(
            "ros2-adapter %s up: %d robot(s) via %s",
            settings.name,
            len(adapter.robots),
            ",".join(settings.connect),
        )
        try:
            while not stop.wait(settings.status_interval):
                adapter.publish_status()
        finally:
            adapter.publish_status()
            adapter.close()
            log.info("ros2-adapter %s stopped: %s", settings.name, json.dumps(adapter.status()))
    return 0
