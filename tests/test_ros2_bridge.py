"""robots/ros2: the adapter's configuration file and one robot's bridge (Nav2 paths → plans
with a replan tolerance, pose estimates → beliefs with progress, assists → AMCL's
``initialpose`` once the robot reaches the step), from CDR built by the messages module."""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pydantic import ValidationError

from robots.ros2.bridge import InitialPose, RobotBridge
from robots.ros2.config import AdapterConfig, ConfigFileError, Ros2Robot, Topics, load_config
from robots.ros2.distros import Distro, typestore
from robots.ros2.messages import MessageError, PoseEstimate, decode_pose, encode_path, encode_pose
from robots.wire.protocol import AssistMsg, BeliefMsg, PlanMsg, decode, encode

pytestmark = pytest.mark.unit

DISTRO: Distro = "jazzy"
PATH = "nav_msgs/msg/Path"
POSE = "geometry_msgs/msg/PoseWithCovarianceStamped"
RUN = "run-7f3a"
RID = "tb3_1"
#: The robot's clock at its first pose (ns since its epoch).
T0 = 1_700_000_000 * 1_000_000_000
COV = ((0.04, 0.01), (0.01, 0.09))
ZERO = ((0.0, 0.0), (0.0, 0.0))
#: The plan of every test: straight along x from (0, 0) to (5, 0); at the default step length
#: 0.25 m its points are p_k = (0.25 k, 0), k = 0…20.
M = 20


def _robot(**kw: Any) -> Ros2Robot:
    kw.setdefault("q", (0.0025, 0.0, 0.0025))
    return Ros2Robot(id=RID, **kw)


def _bridge(**kw: Any) -> RobotBridge:
    return RobotBridge(_robot(**kw), RUN)


def _line(a: tuple[float, float], b: tuple[float, float], spacing: float = 0.05) -> np.ndarray:
    """Points from a to b every ``spacing`` m (a and b included), as a Nav2 planner samples."""
    n = max(1, round(math.dist(a, b) / spacing))
    t = np.linspace(0.0, 1.0, n + 1)[:, None]
    return np.asarray(a) + t * (np.asarray(b) - np.asarray(a))


def _polyline(*corners: tuple[float, float]) -> np.ndarray:
    parts = [_line(a, b) for a, b in itertools.pairwise(corners)]
    return np.concatenate([parts[0], *(p[1:] for p in parts[1:])])


def _path(points: Any, stamp_ns: int = T0) -> bytes:
    return encode_path(np.asarray(points, dtype=np.float64), "map", stamp_ns, DISTRO)


STRAIGHT = _line((0.0, 0.0), (5.0, 0.0))


def _shifted(dy: float) -> np.ndarray:
    """The straight path moved ``dy`` m sideways (its goal too)."""
    return STRAIGHT + np.array([0.0, dy])


def _pose(x: float, y: float = 0.0, yaw: float = 0.0, cov: Any = COV, t: float = 0.0) -> bytes:
    """A pose estimate ``t`` seconds after T0."""
    return encode_pose(x, y, yaw, cov, "map", T0 + round(t * 1e9), DISTRO)


def _types() -> tuple[Any, Any]:
    store = typestore(DISTRO)
    return store, store.types


def _header(t: Any) -> Any:
    stamp = t["builtin_interfaces/msg/Time"](sec=T0 // 1_000_000_000, nanosec=0)
    return t["std_msgs/msg/Header"](stamp=stamp, frame_id="map")


def _ros_pose(t: Any, x: float, y: float) -> Any:
    return t["geometry_msgs/msg/Pose"](
        position=t["geometry_msgs/msg/Point"](x=x, y=y, z=0.0),
        orientation=t["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
    )


def _raw_path(points: list[tuple[float, float]]) -> bytes:
    """A Path CDR of any points, NaN or none included (encode_path refuses those)."""
    store, t = _types()
    h = _header(t)
    poses = [
        t["geometry_msgs/msg/PoseStamped"](header=h, pose=_ros_pose(t, x, y)) for x, y in points
    ]
    return bytes(store.serialize_cdr(t[PATH](header=h, poses=poses), PATH))


def _raw_pose(x: float, y: float, covariance: np.ndarray) -> bytes:
    """A PoseWithCovarianceStamped CDR with the whole 6×6 ``covariance`` as given."""
    store, t = _types()
    msg = t[POSE](
        header=_header(t),
        pose=t["geometry_msgs/msg/PoseWithCovariance"](
            pose=_ros_pose(t, x, y), covariance=np.asarray(covariance, dtype=np.float64)
        ),
    )
    return bytes(store.serialize_cdr(msg, POSE))


def _planned(**kw: Any) -> tuple[RobotBridge, PlanMsg]:
    bridge = _bridge(**kw)
    plan = bridge.on_path(_path(STRAIGHT))
    assert plan is not None
    return bridge, plan


def _drive(
    bridge: RobotBridge, steps: range | list[int], t0: float = 0.0
) -> list[tuple[BeliefMsg, InitialPose | None]]:
    """Poses exactly at the plan points p_k for k in ``steps``, 0.1 s apart from ``t0``."""
    return [bridge.on_pose(_pose(0.25 * k, t=t0 + 0.1 * i)) for i, k in enumerate(steps)]


def _assist(plan: PlanMsg, step: int = 8, **kw: Any) -> AssistMsg:
    fields: dict[str, Any] = {
        "robot_id": RID,
        "decision_id": "d-1",
        "kind": "localization",
        "step": step,
        "plan_id": plan.plan_id,
        "run_id": RUN,
        "fix": (2.1, 0.3),
    }
    fields.update(kw)
    return AssistMsg(**fields)


def _decoded(due: InitialPose | None) -> PoseEstimate:
    assert due is not None
    return decode_pose(due.payload, DISTRO)


# --- configuration ------------------------------------------------------------------------


def _write(tmp_path: Path, text: str, name: str = "robots.yaml") -> Path:
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


MINIMAL = "robots:\n  - id: tb3_1\n    q: [0.0025, 0.0, 0.0025]\n"


def test_a_minimal_config_has_the_documented_defaults(tmp_path: Path) -> None:
    config = load_config(_write(tmp_path, MINIMAL))
    assert isinstance(config, AdapterConfig) and len(config.robots) == 1
    r = config.robots[0]
    assert r.id == "tb3_1"
    assert r.q == (0.0025, 0.0, 0.0025)
    assert (r.namespace, r.domain, r.distro, r.node) == ("", 0, "jazzy", "amcl")
    assert (r.step_length, r.speed) == (0.25, 0.26)
    assert r.topics == Topics(plan="plan", pose="amcl_pose", initialpose="initialpose")
    assert r.accept_relocation is False
    assert (r.progress_tolerance_m, r.progress_window) == (1.0, 40)
    assert r.replan_tolerance_m == 0.5
    assert r.initialpose_yaw_var == 0.068
    # No namespace: relative topics sit at the root.
    assert r.topic(r.topics.pose) == "/amcl_pose"


@pytest.mark.parametrize(
    ("given", "expected"),
    [("tb3", "/tb3"), ("/tb3", "/tb3"), ("/", ""), ("", ""), (" fleet/tb3 ", "/fleet/tb3")],
)
def test_namespace_is_normalised(given: str, expected: str) -> None:
    assert _robot(namespace=given).namespace == expected


@pytest.mark.parametrize("bad", ["tb3/", "/tb3/", "a//b"])
def test_a_namespace_with_a_trailing_or_double_slash_is_refused(bad: str) -> None:
    with pytest.raises(ValidationError, match="slash"):
        _robot(namespace=bad)


def test_topic_names_relative_to_the_namespace_or_absolute() -> None:
    r = _robot(namespace="tb3", topics={"plan": "plan", "pose": "/amcl_pose"})
    assert r.topic("plan") == "/tb3/plan"
    assert r.topic(r.topics.plan) == "/tb3/plan"
    assert r.topic(r.topics.pose) == "/amcl_pose"  # absolute: the namespace is not added
    assert r.topic(r.topics.initialpose) == "/tb3/initialpose"
    assert r.topic("/tb3_2/plan") == "/tb3_2/plan"


def test_a_full_config_is_read(tmp_path: Path) -> None:
    text = """
robots:
  - id: tb3_1
    namespace: tb3_1
    domain: 7
    distro: humble
    node: amcl_node
    step_length: 0.5
    speed: 0.2
    q: [0.004, 0.001, 0.002]
    topics: {plan: plan, pose: /localization/pose, initialpose: initialpose}
    accept_relocation: true
    replan_tolerance_m: 0.3
  - id: tb3_2
    q: [0.01, 0, 0.01]
"""
    a, b = load_config(_write(tmp_path, text)).robots
    assert (a.namespace, a.domain, a.distro, a.node) == ("/tb3_1", 7, "humble", "amcl_node")
    assert (a.step_length, a.speed, a.q) == (0.5, 0.2, (0.004, 0.001, 0.002))
    assert a.accept_relocation is True and a.replan_tolerance_m == 0.3
    assert a.topic(a.topics.pose) == "/localization/pose"
    assert a.topic(a.topics.plan) == "/tb3_1/plan"
    assert b.id == "tb3_2" and b.distro == "jazzy" and b.namespace == ""


def test_json_is_accepted(tmp_path: Path) -> None:
    doc = {"robots": [{"id": "tb3_1", "q": [0.0025, 0.0, 0.0025], "namespace": "/tb3"}]}
    config = load_config(_write(tmp_path, json.dumps(doc), "robots.json"))
    assert config.robots[0].namespace == "/tb3"
    assert config.robots[0].q == (0.0025, 0.0, 0.0025)
    assert config == load_config(_write(tmp_path, MINIMAL.replace("q:", "namespace: tb3\n    q:")))


@pytest.mark.parametrize(
    ("text", "where", "why"),
    [
        (MINIMAL + "    colour: red\n", "robots.0.colour", "Extra inputs are not permitted"),
        (MINIMAL + "    topics: {plann: plan}\n", "robots.0.topics.plann", "Extra inputs"),
        (MINIMAL + "fleet: voa/default\n", "fleet", "Extra inputs are not permitted"),
        (MINIMAL + "    distro: iron\n", "robots.0.distro", "'humble', 'jazzy' or 'kilted'"),
        (MINIMAL + MINIMAL.replace("robots:\n", ""), "robots", "distinct: tb3_1 repeated"),
        (MINIMAL.replace("0.0, 0.0025", "0.1, 0.0025"), "robots.0.q", "positive semi-definite"),
        (MINIMAL.replace("    q: [0.0025, 0.0, 0.0025]\n", ""), "robots.0.q", "Field required"),
        ("robots: []\n", "robots", "at least 1"),
    ],
    ids=["extra", "extra_topic", "extra_top", "distro", "duplicate", "non_psd", "no_q", "none"],
)
def test_an_unusable_config_names_the_file_and_the_field(
    tmp_path: Path, text: str, where: str, why: str
) -> None:
    p = _write(tmp_path, text)
    with pytest.raises(ConfigFileError) as info:
        load_config(p)
    message = str(info.value)
    assert message.startswith(f"{p}: {where}: "), message
    assert why in message


def test_a_missing_file_is_named(tmp_path: Path) -> None:
    p = tmp_path / "nowhere.yaml"
    with pytest.raises(ConfigFileError, match="No such file") as info:
        load_config(p)
    assert str(info.value).startswith(f"{p}: ")


@pytest.mark.parametrize(
    ("name", "text", "what"),
    [
        ("robots.yaml", "robots: [\n  - id: a\n", "not valid yaml"),
        ("robots.json", '{"robots": [{"id": "a", "q": [0.01, 0, 0.01]}', "not valid json"),
    ],
)
def test_an_unparsable_file_is_named(tmp_path: Path, name: str, text: str, what: str) -> None:
    p = _write(tmp_path, text, name)
    with pytest.raises(ConfigFileError) as info:
        load_config(p)
    assert str(info.value).startswith(f"{p}: {what}: ")


# --- plans ---------------------------------------------------------------------------------


def test_a_nav2_path_is_resampled_at_the_step_length() -> None:
    bridge = _bridge()
    assert len(STRAIGHT) == 101  # every 0.05 m
    plan = bridge.on_path(_path(STRAIGHT))
    assert plan is not None and bridge.plan is plan
    w = np.asarray(plan.waypoints)
    assert w.shape == (M + 1, 2)
    assert tuple(w[0]) == (0.0, 0.0) and tuple(w[-1]) == pytest.approx((5.0, 0.0), abs=1e-12)
    assert np.hypot(*np.diff(w, axis=0).T) == pytest.approx(np.full(M, 0.25), abs=1e-9)
    assert np.abs(w[:, 1]).max() < 1e-12


def test_first_and_last_points_are_kept_when_the_length_is_no_multiple() -> None:
    pts = _polyline((1.0, 2.0), (3.0, 2.0), (3.0, 3.1))  # 3.1 m: 12 steps of 0.25 and 0.1
    plan = _bridge().on_path(_path(pts))
    assert plan is not None
    w = np.asarray(plan.waypoints)
    assert tuple(w[0]) == pytest.approx((1.0, 2.0)) and tuple(w[-1]) == pytest.approx((3.0, 3.1))
    gaps = np.hypot(*np.diff(w, axis=0).T)
    assert len(w) == 14
    assert gaps[:-1] == pytest.approx(np.full(12, 0.25), abs=1e-9)
    assert gaps[-1] == pytest.approx(0.1, abs=1e-9)
    assert (2.5, 2.0) in [
        (round(float(x), 9), round(float(y), 9)) for x, y in w
    ]  # on the first leg, exactly


def test_a_very_long_path_is_resampled_more_coarsely() -> None:
    pts = _line((0.0, 0.0), (400.0, 0.0), spacing=0.5)  # 1600 steps of 0.25 m
    plan = _bridge().on_path(_path(pts))
    assert plan is not None
    assert 2 <= len(plan.waypoints) <= 1000
    assert plan.waypoints[0] == (0.0, 0.0) and plan.waypoints[-1] == pytest.approx((400.0, 0.0))


def test_plan_message_fields() -> None:
    bridge = _bridge(step_length=0.5, speed=0.3, q=(0.004, 0.001, 0.002))
    plan = bridge.on_path(_path(STRAIGHT))
    assert plan is not None
    assert plan.schema_ == "voa.plan/1" and plan.robot_id == RID
    assert plan.step_length == 0.5 and plan.speed == 0.3
    assert len(plan.waypoints) == 11  # every 0.5 m
    assert plan.noise.q == ((0.004, 0.001), (0.001, 0.002))
    assert plan.noise.frame == "world"
    assert plan.measured_fix is True and plan.sensing is None
    assert plan.plan_id.startswith("ros-") and len(plan.plan_id) == len("ros-") + 12
    # It is a valid message on our wire, measured_fix included.
    assert decode(encode(plan), PlanMsg) == plan
    assert json.loads(encode(plan))["measured_fix"] is True


def test_plan_id_is_stable_for_the_same_path_and_differs_for_another() -> None:
    a = _bridge().on_path(_path(STRAIGHT))
    b = _bridge().on_path(_path(STRAIGHT, stamp_ns=T0 + 5_000_000_000))  # another stamp
    c = _bridge().on_path(_path(_line((0.0, 0.0), (5.0, 1.0))))
    assert a is not None and b is not None and c is not None
    assert a.plan_id == b.plan_id
    assert c.plan_id != a.plan_id and c.plan_id.startswith("ros-")


def test_the_same_path_sent_again_keeps_the_plan() -> None:
    bridge, plan = _planned()
    assert bridge.on_path(_path(STRAIGHT, stamp_ns=T0 + 1_000_000_000)) is None
    assert bridge.plan is plan


def test_a_path_jittered_by_centimetres_keeps_the_plan() -> None:
    bridge, plan = _planned()
    rng = np.random.default_rng(7)
    for i in range(5):  # Nav2 re-plans about once a second
        jittered = STRAIGHT + rng.uniform(-0.04, 0.04, STRAIGHT.shape)
        assert bridge.on_path(_path(jittered, stamp_ns=T0 + i * 1_000_000_000)) is None
    assert bridge.plan is plan


def test_the_remaining_part_of_the_path_keeps_the_plan_and_the_progress() -> None:
    bridge, plan = _planned()
    beliefs = _drive(bridge, range(7))
    assert beliefs[-1][0].step == 6
    remaining = _line((1.55, 0.02), (5.0, 0.0))  # from where the robot is now
    assert bridge.on_path(_path(remaining)) is None
    assert bridge.plan is plan
    belief, _ = bridge.on_pose(_pose(1.75, t=1.0))
    assert belief.plan_id == plan.plan_id and belief.step == 7


def test_a_parallel_path_within_the_tolerance_keeps_the_plan() -> None:
    bridge, plan = _planned()
    assert bridge.on_path(_path(_shifted(0.4))) is None  # 0.4 m < 0.5 m
    assert bridge.plan is plan


def test_a_path_to_another_goal_makes_a_new_plan() -> None:
    bridge, first = _planned()
    # Shorter, on the very same line: it ends 1 m before the plan's end.
    shorter = bridge.on_path(_path(_line((0.0, 0.0), (4.0, 0.0))))
    assert shorter is not None and shorter.plan_id != first.plan_id
    assert bridge.plan is shorter and shorter.waypoints[-1] == pytest.approx((4.0, 0.0))
    other = bridge.on_path(_path(_line((0.0, 0.0), (0.0, 3.0))))
    assert other is not None and other.plan_id not in (first.plan_id, shorter.plan_id)


def test_a_path_leaving_the_plan_by_more_than_the_tolerance_makes_a_new_plan() -> None:
    bridge, first = _planned()
    detour = _polyline((0.0, 0.0), (2.0, 0.0), (2.5, 1.0), (3.0, 0.0), (5.0, 0.0))
    plan = bridge.on_path(_path(detour))  # same goal, 1 m off in the middle
    assert plan is not None and plan.plan_id != first.plan_id
    assert max(y for _, y in plan.waypoints) > 0.5
    # Parallel 0.6 m away: beyond 0.5 m.
    assert bridge.on_path(_path(_shifted(0.6))) is not None


def test_the_replan_tolerance_is_the_configured_one() -> None:
    bridge, plan = _planned(replan_tolerance_m=0.2)
    assert bridge.on_path(_path(_shifted(0.15))) is None
    assert bridge.plan is plan
    assert bridge.on_path(_path(_shifted(0.3))) is not None


def test_a_new_plan_restarts_the_progress_and_drops_the_held_assist() -> None:
    bridge, first = _planned()
    _drive(bridge, range(7))
    assert bridge.on_assist(_assist(first, step=8)) == "accepted"
    second = bridge.on_path(_path(_line((1.5, 0.0), (1.5, 5.0))))
    assert second is not None
    belief, due = bridge.on_pose(_pose(1.5, 0.0, t=1.0))
    assert belief.plan_id == second.plan_id and belief.step == 0
    for i in range(1, 15):  # along the new plan, past its step 8: nothing is delivered
        belief, due = bridge.on_pose(_pose(1.5, 0.25 * i, t=1.0 + 0.1 * i))
        assert due is None
    assert belief.step == 14
    assert bridge.on_assist(_assist(first, decision_id="d-2", step=15)) == "wrong_plan"


@pytest.mark.parametrize(
    "raw",
    [b"", b"\x00\x01\x00\x00", b"\x00\x01\x00\x00" + b"\xff" * 8, _path(STRAIGHT)[:-7], b"garbage"],
    ids=["empty", "header_only", "garbage_body", "truncated", "garbage"],
)
def test_a_malformed_path_is_rejected(raw: bytes) -> None:
    bridge = _bridge()
    with pytest.raises(MessageError) as info:
        bridge.on_path(raw)
    assert info.value.reason == "malformed"
    assert bridge.plan is None


def test_a_path_of_one_pose_or_none_is_rejected() -> None:
    bridge = _bridge()
    with pytest.raises(MessageError) as info:
        bridge.on_path(_path([(1.0, 2.0)]))
    assert info.value.reason == "short_path"
    with pytest.raises(MessageError) as info:
        bridge.on_path(_raw_path([]))
    assert info.value.reason == "empty_path"
    with pytest.raises(MessageError) as info:  # poses, but no length
        bridge.on_path(_path([(1.0, 2.0), (1.0, 2.0), (1.0, 2.0)]))
    assert info.value.reason == "short_path"
    assert bridge.plan is None


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_a_non_finite_path_is_rejected(bad: float) -> None:
    bridge, plan = _planned()
    with pytest.raises(MessageError) as info:
        bridge.on_path(_raw_path([(0.0, 0.0), (1.0, bad), (2.0, 0.0)]))
    assert info.value.reason == "non_finite"
    assert bridge.plan is plan  # the plan held is kept


# --- beliefs -------------------------------------------------------------------------------


def test_a_pose_before_any_path_is_rejected() -> None:
    bridge = _bridge()
    with pytest.raises(MessageError) as info:
        bridge.on_pose(_pose(0.0))
    assert info.value.reason == "no_plan"


def test_a_malformed_pose_is_rejected() -> None:
    bridge, _ = _planned()
    for raw in (b"", _pose(1.0)[:-9], b"\x00\x01\x00\x00" + b"\x01" * 5):
        with pytest.raises(MessageError) as info:
            bridge.on_pose(raw)
        assert info.value.reason == "malformed"


def test_belief_fields() -> None:
    bridge, plan = _planned()
    belief, due = bridge.on_pose(_pose(0.52, -0.03, cov=COV))
    assert due is None
    assert belief.schema_ == "voa.belief/1"
    assert belief.robot_id == RID and belief.plan_id == plan.plan_id
    assert belief.seq == 0 and belief.stamp == 0.0
    assert belief.step == 2  # p_2 = (0.5, 0) is the nearest
    assert belief.mean == pytest.approx((0.52, -0.03))
    assert belief.cov == COV
    assert belief.correcting is False and belief.fixed is False
    assert belief.run_id == RUN
    assert decode(encode(belief), BeliefMsg) == belief


def test_the_belief_covariance_is_the_x_y_block_of_the_6x6() -> None:
    bridge, _ = _planned()
    full = np.diag([0.04, 0.09, 5.0, 6.0, 7.0, 8.0])
    full[0, 1] = full[1, 0] = 0.01
    full[0, 2] = full[2, 0] = 0.3  # x–z: not ours
    full[1, 5] = full[5, 1] = 0.2  # y–yaw: not ours
    belief, _ = bridge.on_pose(_raw_pose(1.0, 0.1, full.reshape(36)))
    assert belief.cov == ((0.04, 0.01), (0.01, 0.09))
    assert belief.mean == (1.0, 0.1)


def test_seq_increases_and_stamps_count_from_the_first_pose_never_backwards() -> None:
    bridge, _ = _planned()
    times = [0.0, 0.5, 0.2, 2.0, 2.0, 1.9, 3.25]  # the robot's own clock, with hiccups
    beliefs = [bridge.on_pose(_pose(0.1 * i, t=t))[0] for i, t in enumerate(times)]
    assert [b.seq for b in beliefs] == list(range(len(times)))
    stamps = [b.stamp for b in beliefs]
    assert stamps == pytest.approx([0.0, 0.5, 0.5, 2.0, 2.0, 2.0, 3.25])


def test_stamps_count_from_the_first_pose_across_plans() -> None:
    bridge, _ = _planned()
    bridge.on_pose(_pose(0.0, t=0.0))
    assert bridge.on_path(_path(_line((0.0, 0.0), (0.0, 4.0)))) is not None
    belief, _ = bridge.on_pose(_pose(0.0, 0.0, t=4.5))
    assert belief.seq == 1 and belief.stamp == pytest.approx(4.5)


def test_steps_follow_the_pose_along_the_plan_monotonically() -> None:
    bridge, _ = _planned()
    rng = np.random.default_rng(3)
    xs = [*np.arange(0.0, 2.51, 0.1), 2.3, 2.1, 2.2, *np.arange(2.5, 5.01, 0.1)]
    steps = []
    for i, x in enumerate(xs):
        y = float(rng.uniform(-0.05, 0.05))
        steps.append(bridge.on_pose(_pose(float(x), y, t=0.1 * i))[0].step)
    assert steps == sorted(steps)  # never back, even when the robot backs up
    assert steps[0] == 0 and steps[-1] == M
    # Where the robot drives on, the step is the nearest plan point.
    assert steps[10] == 4  # x = 1.0
    assert steps[25] == 10  # x = 2.5
    assert steps[26:29] == [10, 10, 10]  # backing up to 2.3, 2.1, 2.2: kept


def test_far_from_the_plan_the_step_stays() -> None:
    bridge, _ = _planned()
    _drive(bridge, range(5))
    belief, _ = bridge.on_pose(_pose(3.0, 2.0, t=1.0))  # 2 m off: progress_tolerance_m is 1
    assert belief.step == 4 and belief.correcting is False
    belief, _ = bridge.on_pose(_pose(1.5, 0.0, t=1.1))
    assert belief.step == 6


@pytest.mark.parametrize(
    "cov",
    [
        ((0.04, 0.02), (0.0, 0.04)),  # not symmetric
        ((0.04, 0.0), (0.02, 0.04)),
        ((0.01, 0.1), (0.1, 0.01)),  # symmetric, an eigenvalue −0.09
        ((-0.01, 0.0), (0.0, 0.01)),  # a negative variance
    ],
    ids=["upper", "lower", "indefinite", "negative"],
)
def test_a_non_psd_covariance_is_rejected(cov: Any) -> None:
    bridge, _ = _planned()
    with pytest.raises(MessageError) as info:
        bridge.on_pose(_pose(0.0, cov=cov))
    assert info.value.reason == "non_psd"
    belief, _ = bridge.on_pose(_pose(0.0))  # the rejected pose used no sequence number
    assert belief.seq == 0


@pytest.mark.parametrize(
    "cov",
    [
        ((0.01, 0.01 + 5e-10), (0.01, 0.01)),  # singular, off-diagonals differing by 5e-10
        ((1e-4, 1e-4), (1e-4, 1e-4 - 5e-13)),  # symmetric, smallest eigenvalue ≈ −2.5e-13
    ],
    ids=["nearly_symmetric", "slightly_indefinite"],
)
def test_a_covariance_the_bridge_admits_makes_a_valid_belief(cov: Any) -> None:
    bridge, _ = _planned()
    try:
        belief, _ = bridge.on_pose(_pose(0.0, cov=cov))
    except MessageError as exc:
        assert exc.reason == "non_psd"
    else:
        assert decode(encode(belief), BeliefMsg) == belief


@pytest.mark.parametrize("where", ["x", "cov"])
def test_a_non_finite_pose_is_rejected(where: str) -> None:
    bridge, _ = _planned()
    cov = np.zeros(36)
    cov[[0, 7]] = 0.01
    x = math.nan if where == "x" else 1.0
    if where == "cov":
        cov[1] = cov[6] = math.inf
    with pytest.raises(MessageError) as info:
        bridge.on_pose(_raw_pose(x, 0.0, cov))
    assert info.value.reason == "non_finite"


# --- assists -------------------------------------------------------------------------------


def test_relocation_is_refused_unless_accepted() -> None:
    bridge, plan = _planned()
    _drive(bridge, range(3))
    relocation = _assist(plan, step=7, kind="relocation", fix=None)
    assert bridge.on_assist(relocation) == "relocation_refused"
    for _, due in _drive(bridge, range(3, 12), t0=1.0):
        assert due is None


def test_an_accepted_relocation_puts_the_robot_at_p_l() -> None:
    bridge, plan = _planned(accept_relocation=True)
    _drive(bridge, range(3))
    relocation = _assist(plan, step=7, kind="relocation", fix=None, decision_id="r-1")
    assert bridge.on_assist(relocation) == "accepted"
    out = _drive(bridge, range(3, 8), t0=1.0)
    assert [due for _, due in out[:-1]] == [None] * 4
    belief, due = out[-1]
    assert belief.step == 7 and due is not None
    assert (due.decision_id, due.kind, due.step) == ("r-1", "relocation", 7)
    pose = _decoded(due)
    assert (pose.x, pose.y) == pytest.approx((1.75, 0.0), abs=1e-12)  # p_7
    assert pose.cov_xy == ZERO
    # Not a localization: the robot is on its plan, not correcting.
    belief, due = bridge.on_pose(_pose(1.75, t=2.0))
    assert belief.correcting is False and due is None


def test_a_localization_needs_a_fix() -> None:
    bridge, plan = _planned()
    assert bridge.on_assist(_assist(plan, fix=None)) == "no_fix"
    approx = _assist(plan, kind="approx_localization", fix=None, fix_cov=COV)
    assert bridge.on_assist(approx) == "no_fix"


def test_an_assist_for_another_plan_run_or_robot_is_refused() -> None:
    fresh = _bridge()
    bridge, plan = _planned()
    assert fresh.on_assist(_assist(plan, plan_id=None)) == "wrong_plan"  # no plan yet
    assert bridge.on_assist(_assist(plan, plan_id="ros-000000000000")) == "wrong_plan"
    assert bridge.on_assist(_assist(plan, run_id="run-before")) == "wrong_run"
    assert bridge.on_assist(_assist(plan, robot_id="tb3_2")) == "wrong_robot"
    # Without a plan or run id (an older sender) it is taken for this one.
    assert bridge.on_assist(_assist(plan, plan_id=None, run_id=None)) == "accepted"


@pytest.mark.parametrize("step", [M + 1, M + 50])
def test_an_assist_beyond_the_plan_is_refused(step: int) -> None:
    bridge, plan = _planned()
    assert bridge.on_assist(_assist(plan, step=step)) == "beyond_plan"
    assert bridge.on_assist(_assist(plan, step=M - 1)) == "accepted"


def test_an_assist_for_a_step_already_passed_is_refused() -> None:
    bridge, plan = _planned()
    _drive(bridge, range(11))
    assert bridge.on_assist(_assist(plan, step=9)) == "passed"
    assert bridge.on_assist(_assist(plan, step=1)) == "passed"
    # The step the robot is at is not passed: delivered with the next pose.
    assert bridge.on_assist(_assist(plan, step=10)) == "accepted"
    belief, due = bridge.on_pose(_pose(2.5, t=2.0))
    assert belief.step == 10 and due is not None and due.step == 10


def test_a_decision_sent_again_is_pending_and_the_newer_fix_kept() -> None:
    bridge, plan = _planned()
    _drive(bridge, range(3))
    assert bridge.on_assist(_assist(plan, fix=(2.1, 0.3))) == "accepted"
    assert bridge.on_assist(_assist(plan, fix=(1.9, -0.2))) == "pending"
    out = _drive(bridge, range(3, 9), t0=1.0)
    pose = _decoded(out[-1][1])
    assert (pose.x, pose.y) == pytest.approx((1.9, -0.2))


def test_the_initialpose_comes_with_the_first_pose_at_the_step() -> None:
    bridge, plan = _planned(initialpose_yaw_var=0.02)
    _drive(bridge, range(3))
    assert bridge.on_assist(_assist(plan, step=8, fix=(2.1, 0.3))) == "accepted"
    for belief, due in _drive(bridge, range(3, 8), t0=1.0):
        assert belief.step < 8 and due is None
    # At step 8, heading 0.3 rad (the earlier poses had 0).
    at_ns = T0 + 2_345_000_000
    raw = encode_pose(2.0, 0.0, 0.3, COV, "map", at_ns, DISTRO)
    belief, due = bridge.on_pose(raw)
    assert belief.step == 8 and belief.correcting is False
    assert due is not None
    assert (due.decision_id, due.kind, due.step) == ("d-1", "localization", 8)
    pose = _decoded(due)
    assert (pose.x, pose.y) == pytest.approx((2.1, 0.3))  # the helper's fix, not p_8
    assert pose.cov_xy == ZERO  # localization: exact
    assert pose.yaw == pytest.approx(0.3)  # the latest pose's heading
    assert pose.frame_id == "map" and pose.stamp_ns == at_ns
    msg: Any = typestore(DISTRO).deserialize_cdr(due.payload, POSE)
    assert msg.pose.covariance[35] == pytest.approx(0.02)  # the configured yaw variance
    # Once only.
    for _, due in _drive(bridge, range(8, 12), t0=3.0):
        assert due is None


def test_a_pose_past_the_step_delivers_the_initialpose() -> None:
    bridge, plan = _planned()
    _drive(bridge, range(3))
    assert bridge.on_assist(_assist(plan, step=5)) == "accepted"
    belief, due = bridge.on_pose(_pose(1.75, t=1.0))  # straight from step 2 to step 7
    assert belief.step == 7 and due is not None and due.step == 5


def test_an_approx_localization_carries_the_fix_covariance() -> None:
    bridge, plan = _planned()
    fix_cov = ((0.01, 0.002), (0.002, 0.02))
    approx = _assist(plan, kind="approx_localization", fix=(2.05, 0.1), fix_cov=fix_cov)
    assert bridge.on_assist(approx) == "accepted"
    due = _drive(bridge, range(9))[-1][1]
    assert due is not None and due.kind == "approx_localization"
    pose = _decoded(due)
    assert (pose.x, pose.y) == pytest.approx((2.05, 0.1))
    assert np.asarray(pose.cov_xy) == pytest.approx(np.asarray(fix_cov))


def test_a_decision_acted_on_and_sent_again_is_replayed() -> None:
    bridge, plan = _planned()
    assert bridge.on_assist(_assist(plan, step=2)) == "accepted"
    assert _drive(bridge, range(3))[-1][1] is not None
    assert bridge.on_assist(_assist(plan, step=2)) == "replayed"
    assert bridge.on_assist(_assist(plan, step=6)) == "replayed"  # even for a later step
    for _, due in _drive(bridge, range(3, 10), t0=1.0):
        assert due is None


def test_after_a_localization_the_robot_corrects_towards_p_l() -> None:
    bridge, plan = _planned()
    _drive(bridge, range(3))
    # The helper measured the robot 1.5 m off its plan at step 8 (p_8 = (2, 0)).
    assert bridge.on_assist(_assist(plan, step=8, fix=(2.0, 1.5))) == "accepted"
    out = _drive(bridge, range(3, 9), t0=1.0)
    assert out[-1][1] is not None and out[-1][0].correcting is False
    # AMCL now has the robot at the fix: 1.5 m from p_8, tolerance 1 m.
    poses = [(2.0, 1.5), (2.6, 1.3), (3.5, 1.05), (2.1, 0.6), (2.5, 0.0), (2.75, 0.0)]
    beliefs = [bridge.on_pose(_pose(x, y, t=2.0 + 0.1 * i))[0] for i, (x, y) in enumerate(poses)]
    assert [b.correcting for b in beliefs] == [True, True, True, False, False, False]
    assert [b.step for b in beliefs[:3]] == [8, 8, 8]  # held at l while correcting
    assert beliefs[3].step >= 8 and beliefs[4].step >= 10 and beliefs[5].step == 11
    assert [b.step for b in beliefs] == sorted(b.step for b in beliefs)


def test_a_fix_close_to_the_plan_needs_no_correction() -> None:
    bridge, plan = _planned()
    assert bridge.on_assist(_assist(plan, step=4, fix=(1.1, 0.3))) == "accepted"
    out = _drive(bridge, range(5))
    assert [due is not None for _, due in out] == [False] * 4 + [True]  # at step 4
    belief, _ = bridge.on_pose(_pose(1.1, 0.3, t=1.0))
    assert belief.correcting is False and belief.step == 4


def test_the_progress_does_not_advance_while_correcting() -> None:
    bridge, plan = _planned()
    _drive(bridge, range(3))
    assert bridge.on_assist(_assist(plan, step=8, fix=(2.0, 1.5))) == "accepted"
    assert _drive(bridge, range(3, 9), t0=1.0)[-1][1] is not None
    poses = [(2.0, 1.5), (3.5, 0.9), (2.1, 0.6), (2.25, 0.0)]
    beliefs = [bridge.on_pose(_pose(x, y, t=2.0 + 0.1 * i))[0] for i, (x, y) in enumerate(poses)]
    assert [b.correcting for b in beliefs] == [True, True, False, False]
    assert [b.step for b in beliefs] == [8, 8, 8, 9]
