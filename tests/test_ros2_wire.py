"""robots/ros2: rmw_zenoh's keys, liveliness tokens and attachment, Nav2's CDR messages, and
the progress along a plan a ROS robot's poses give, against the published strings and bytes
(rmw_zenoh's design document, Zenoh's own serialiser, REP-2011 hashes from rosbags)."""

from __future__ import annotations

import hashlib
import math
import sys
from typing import Any

import numpy as np
import pytest
import zenoh
from hypothesis import given
from hypothesis import strategies as st
from rosbags.typesys import Stores, get_typestore
from zenoh.ext import Int64, z_serialize

from robots.model.motion import ModelError, Plan
from robots.ros2.attachment import (
    ATTACHMENT_SIZE,
    LEGACY_ATTACHMENT_SIZE,
    Attachment,
    AttachmentError,
    decode_attachment,
    encode_attachment,
    gid_of,
)
from robots.ros2.distros import (
    DISTROS,
    HUMBLE_TYPE_HASH,
    dds_type_name,
    ros_type_name,
    type_hash,
    typestore,
)
from robots.ros2.keys import (
    KeyFormatError,
    Token,
    TopicKey,
    endpoint_token,
    liveliness_prefix,
    node_token,
    parse_token,
    parse_topic_key,
    qos_string,
    topic_key,
    topic_key_any_hash,
)
from robots.ros2.messages import (
    MessageError,
    PathMsg,
    decode_path,
    decode_pose,
    encode_path,
    encode_pose,
)
from robots.ros2.progress import Progress

pytestmark = pytest.mark.unit

STRING = "std_msgs/msg/String"
PATH = "nav_msgs/msg/Path"
POSE = "geometry_msgs/msg/PoseWithCovarianceStamped"
STRING_HASH = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
PATH_HASH = "RIHS01_1957a5bb3cee5da65c4e52e52b65a93df227efce4c20f8458b36e73066ca334b"
POSE_HASH = "RIHS01_26432f9803e43727d3c8f668d1fdb3c630f548af631e2f4e31382371bfea3b6e"
#: rmw_zenoh's docs/design.md: a listener node, and a talker's publisher of depth 7.
DESIGN_NODE = "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener"
DESIGN_PUBLISHER = (
    "@ros2_lv/2/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/"
    f"std_msgs::msg::dds_::String_/{STRING_HASH}/::,7:,:,:,,"
)
DESIGN_TOPIC_KEY = f"0/chatter/std_msgs::msg::dds_::String_/{STRING_HASH}"
#: seq 42, ts 1793854588123456789, gid i·7 for i < 16, as Zenoh's serialiser writes it.
ATTACHMENT_HEX = "2a0000000000000015a5cd5f3e0de5181000070e151c232a31383f464d545b6269"
SEQ, STAMP, GID = 42, 1_793_854_588_123_456_789, bytes(i * 7 for i in range(16))


# --- distros ------------------------------------------------------------------------------


def test_type_hashes_per_distro() -> None:
    assert type_hash("jazzy", STRING) == STRING_HASH
    assert type_hash("kilted", STRING) == STRING_HASH
    assert type_hash("humble", STRING) == HUMBLE_TYPE_HASH == "TypeHashNotSupported"
    for distro in ("jazzy", "kilted"):
        assert type_hash(distro, PATH) == PATH_HASH
        assert type_hash(distro, POSE) == POSE_HASH
    # Straight from rosbags, not through the cache.
    assert type_hash("jazzy", PATH) == get_typestore(Stores.ROS2_JAZZY).hash_rihs01(PATH)


@pytest.mark.parametrize("distro", DISTROS)
def test_an_unknown_type_or_distro_is_refused(distro: Any) -> None:
    with pytest.raises(ValueError, match="defines no type"):
        type_hash(distro, "nav_msgs/msg/Paht")
    with pytest.raises(ValueError, match="not a ROS type name"):
        type_hash(distro, "nav_msgs/Path")
    with pytest.raises(ValueError, match="unknown ROS 2 distro"):
        typestore("rolling")  # type: ignore[arg-type]


def test_each_distro_has_its_own_typestore() -> None:
    assert DISTROS == ("humble", "jazzy", "kilted")
    assert typestore("jazzy") is typestore("jazzy")
    # Type descriptions (REP-2011) arrived with Jazzy: Humble's store has none.
    described = "type_description_interfaces/msg/TypeDescription"
    assert described not in typestore("humble").types
    assert described in typestore("jazzy").types and described in typestore("kilted").types


def test_dds_type_names() -> None:
    assert dds_type_name(PATH) == "nav_msgs::msg::dds_::Path_"
    assert dds_type_name(POSE) == "geometry_msgs::msg::dds_::PoseWithCovarianceStamped_"
    assert ros_type_name("nav_msgs::msg::dds_::Path_") == PATH
    assert ros_type_name(dds_type_name("a_b/srv/C_d")) == "a_b/srv/C_d"
    for bad in ("Path", "nav_msgs/msg/", "/nav_msgs/msg/Path", "nav_msgs/msg/Pa th"):
        with pytest.raises(ValueError):
            dds_type_name(bad)
    for bad in ("nav_msgs::msg::Path_", "nav_msgs::msg::dds_::Path", "nav_msgs/msg/Path"):
        with pytest.raises(ValueError):
            ros_type_name(bad)


# --- data keys ----------------------------------------------------------------------------


def test_topic_key_is_the_design_example() -> None:
    assert topic_key(0, "/chatter", STRING, "jazzy") == DESIGN_TOPIC_KEY
    assert topic_key(0, "/chatter", STRING, "humble") == (
        "0/chatter/std_msgs::msg::dds_::String_/TypeHashNotSupported"
    )


def test_topic_key_keeps_inner_slashes_and_strips_one_at_each_end() -> None:
    key = f"3/robot1/plan/nav_msgs::msg::dds_::Path_/{PATH_HASH}"
    assert topic_key(3, "/robot1/plan", PATH, "kilted") == key
    assert topic_key(3, "/robot1/plan/", PATH, "kilted") == key
    assert parse_topic_key(key) == TopicKey(
        3, "/robot1/plan", "nav_msgs::msg::dds_::Path_", PATH_HASH
    )
    assert topic_key(*parse_topic_key(key)[:2], PATH, "kilted") == key


def test_a_given_type_hash_overrides_the_distros() -> None:
    learned = "RIHS01_" + "ab" * 32
    assert topic_key(0, "/plan", PATH, "jazzy", type_hash=learned).endswith("/" + learned)
    assert topic_key(0, "/plan", PATH, "jazzy", HUMBLE_TYPE_HASH).endswith("/TypeHashNotSupported")
    for bad in ("RIHS01_abc", "RIHS01_" + "AB" * 32, "*", "a/b", ""):
        with pytest.raises(KeyFormatError, match="type hash"):
            topic_key(0, "/plan", PATH, "jazzy", type_hash=bad)


def test_any_hash_key_receives_every_hash_of_the_topic_only() -> None:
    wildcard = zenoh.KeyExpr(topic_key_any_hash(0, "/robot1/plan", PATH))
    assert str(wildcard) == "0/robot1/plan/nav_msgs::msg::dds_::Path_/*"
    for distro in DISTROS:
        assert wildcard.intersects(zenoh.KeyExpr(topic_key(0, "/robot1/plan", PATH, distro)))
    assert not wildcard.intersects(zenoh.KeyExpr(topic_key(0, "/robot2/plan", PATH, "jazzy")))
    assert not wildcard.intersects(zenoh.KeyExpr(topic_key(1, "/robot1/plan", PATH, "jazzy")))
    assert not wildcard.intersects(zenoh.KeyExpr(topic_key(0, "/robot1/plan", STRING, "jazzy")))


@pytest.mark.parametrize("topic", ["chatter", "/a//b", "//", "/", "", "/a b", "/a/*", "/a%b"])
def test_a_topic_not_fully_qualified_is_refused(topic: str) -> None:
    with pytest.raises(KeyFormatError, match="fully qualified"):
        topic_key(0, topic, STRING, "jazzy")


def test_bad_key_arguments_are_refused() -> None:
    with pytest.raises(KeyFormatError, match="domain"):
        topic_key(-1, "/chatter", STRING, "jazzy")
    with pytest.raises(KeyFormatError, match="domain"):
        topic_key(True, "/chatter", STRING, "jazzy")
    with pytest.raises(KeyFormatError, match="ROS type"):
        topic_key_any_hash(0, "/chatter", "String")


@pytest.mark.parametrize(
    "key",
    [
        "0/chatter/std_msgs::msg::dds_::String_",  # no hash
        "x/chatter/std_msgs::msg::dds_::String_/TypeHashNotSupported",  # domain
        "0//std_msgs::msg::dds_::String_/TypeHashNotSupported",  # empty topic chunk
        "0/chatter/String/TypeHashNotSupported",  # not a DDS type name
        "0/chatter/std_msgs::msg::dds_::String_/",  # empty hash
    ],
)
def test_malformed_topic_keys_are_refused(key: str) -> None:
    with pytest.raises(KeyFormatError):
        parse_topic_key(key)


# --- liveliness tokens --------------------------------------------------------------------


def test_tokens_are_the_design_examples() -> None:
    zid = "aac3178e146ba6f1fc6e6a4085e77f21"
    assert node_token(2, zid, 0, "/", "/", "listener") == DESIGN_NODE
    # rcl passes the root namespace as "/": an empty enclave or namespace is the same.
    assert node_token(2, zid, 0, "", "", "listener") == DESIGN_NODE
    publisher = endpoint_token(
        2,
        "8b20917502ee955ac4476e0266340d5c",
        0,
        10,
        "MP",
        "",
        "",
        "talker",
        "/chatter",
        STRING,
        type_hash("jazzy", STRING),
        qos_string(depth=7),
    )
    assert publisher == DESIGN_PUBLISHER
    assert DESIGN_NODE.startswith(liveliness_prefix(2) + "/")
    assert liveliness_prefix(0) == "@ros2_lv/0"


def test_names_are_mangled_with_percent() -> None:
    token = endpoint_token(
        0,
        "1f",
        4,
        7,
        "MS",
        "/fleet/secure",
        "/robot1",
        "amcl",
        "/robot1/initialpose",
        POSE,
        HUMBLE_TYPE_HASH,
        qos_string(transient_local=True, depth=1),
    )
    assert token == (
        "@ros2_lv/0/1f/4/7/MS/%fleet%secure/%robot1/amcl/%robot1%initialpose/"
        "geometry_msgs::msg::dds_::PoseWithCovarianceStamped_/TypeHashNotSupported/:1:,1:,:,:,,"
    )
    assert parse_token(token) == Token(
        domain=0,
        zid="1f",
        nid=4,
        eid=7,
        kind="MS",
        enclave="/fleet/secure",
        namespace="/robot1",
        node="amcl",
        topic="/robot1/initialpose",
        dds_type="geometry_msgs::msg::dds_::PoseWithCovarianceStamped_",
        type_hash=HUMBLE_TYPE_HASH,
        qos=":1:,1:,:,:,,",
    )


def test_design_tokens_parse() -> None:
    node = parse_token(DESIGN_NODE)
    assert (node.domain, node.zid, node.nid, node.eid, node.kind) == (
        2,
        "aac3178e146ba6f1fc6e6a4085e77f21",
        0,
        0,
        "NN",
    )
    assert (node.enclave, node.namespace, node.node) == ("/", "/", "listener")
    assert (node.topic, node.dds_type, node.type_hash, node.qos, node.ros_type) == (None,) * 5
    publisher = parse_token(DESIGN_PUBLISHER)
    assert (publisher.kind, publisher.nid, publisher.eid, publisher.node) == ("MP", 0, 10, "talker")
    assert (publisher.topic, publisher.ros_type, publisher.type_hash) == (
        "/chatter",
        STRING,
        STRING_HASH,
    )
    assert publisher.qos == "::,7:,:,:,,"


def test_a_rolling_token_with_a_backends_chunk_parses() -> None:
    token = parse_token(DESIGN_PUBLISHER + "/backends:cuda:x")
    assert token.qos == "::,7:,:,:,," and token.topic == "/chatter"


@pytest.mark.parametrize(
    "key",
    [
        DESIGN_NODE.replace("@ros2_lv", "@ros_lv"),
        DESIGN_NODE.replace("/NN/", "/XX/"),
        DESIGN_NODE.replace("/0/0/", "/0/x/"),
        DESIGN_NODE.replace("@ros2_lv/2/", "@ros2_lv/-2/"),
        DESIGN_NODE + "/%chatter",  # a node token with an endpoint's chunks
        DESIGN_PUBLISHER.rsplit("/", 1)[0],  # an endpoint without its QoS
        DESIGN_NODE.replace("/listener", "/"),
        "@ros2_lv/2",
    ],
)
def test_malformed_tokens_are_refused(key: str) -> None:
    with pytest.raises(KeyFormatError):
        parse_token(key)


def test_bad_token_arguments_are_refused() -> None:
    zid = "aac3178e146ba6f1fc6e6a4085e77f21"
    for bad_zid in ("AAC3", "", "g0", "a" * 33):
        with pytest.raises(KeyFormatError, match="zid"):
            node_token(0, bad_zid, 0, "/", "/", "n")
    with pytest.raises(KeyFormatError, match="namespace"):
        node_token(0, zid, 0, "/", "robot1", "n")
    with pytest.raises(KeyFormatError, match="namespace"):
        node_token(0, zid, 0, "/", "/robot1/", "n")
    with pytest.raises(KeyFormatError, match="node name"):
        node_token(0, zid, 0, "/", "/", "a/b")
    with pytest.raises(KeyFormatError, match="nid"):
        node_token(0, zid, -1, "/", "/", "n")
    args: dict[str, Any] = dict(
        domain=0, zid=zid, nid=0, eid=1, kind="MP", enclave="/", namespace="/", node="n",
        topic="/t", ros_type=STRING, type_hash=STRING_HASH, qos=qos_string(),
    )  # fmt: skip
    assert endpoint_token(**args).endswith(
        "/n/%t/std_msgs::msg::dds_::String_/" + STRING_HASH + "/::,10:,:,:,,"
    )
    with pytest.raises(KeyFormatError, match="kind"):
        endpoint_token(**{**args, "kind": "SS"})
    with pytest.raises(KeyFormatError, match="QoS"):
        endpoint_token(**{**args, "qos": "::,10"})


_SEGMENT = st.text("abcXYZ019_", min_size=1, max_size=8)
_SCOPE = st.lists(_SEGMENT, max_size=3).map(lambda parts: "/" + "/".join(parts))


@given(_SCOPE, _SCOPE, _SEGMENT, st.lists(_SEGMENT, min_size=1, max_size=4))
def test_tokens_round_trip(enclave: str, namespace: str, node: str, topic: list[str]) -> None:
    fq_topic = "/" + "/".join(topic)
    zid = "359406995179e9c6b464293be8890073"
    parsed = parse_token(node_token(5, zid, 3, enclave, namespace, node))
    assert (parsed.enclave, parsed.namespace, parsed.node, parsed.eid) == (
        enclave,
        namespace,
        node,
        3,
    )
    key = endpoint_token(
        5, zid, 3, 9, "MP", enclave, namespace, node, fq_topic, PATH, PATH_HASH, qos_string()
    )
    got = parse_token(key)
    assert (got.enclave, got.namespace, got.node, got.topic) == (enclave, namespace, node, fq_topic)
    assert (got.ros_type, got.type_hash, got.eid) == (PATH, PATH_HASH, 9)
    assert parse_topic_key(topic_key(5, fq_topic, PATH, "jazzy")).topic == fq_topic


def test_qos_strings() -> None:
    assert qos_string() == "::,10:,:,:,,"
    assert qos_string(depth=7) == "::,7:,:,:,,"
    assert qos_string(reliable=False) == "2::,10:,:,:,,"
    assert qos_string(transient_local=True, depth=1) == ":1:,1:,:,:,,"
    assert qos_string(False, True, 5) == "2:1:,5:,:,:,,"
    assert qos_string(depth=42) == "::,:,:,:,,"  # rmw_zenoh's default depth is left out
    for bad in (0, -1, True):
        with pytest.raises(KeyFormatError, match="depth"):
            qos_string(depth=bad)


# --- attachment ---------------------------------------------------------------------------


def test_attachment_is_zenohs_serialisation() -> None:
    raw = encode_attachment(SEQ, STAMP, GID)
    assert raw.hex() == ATTACHMENT_HEX
    assert len(raw) == ATTACHMENT_SIZE == 33
    assert raw == z_serialize((Int64(SEQ), Int64(STAMP), GID)).to_bytes()
    assert decode_attachment(raw) == Attachment(SEQ, STAMP, GID, legacy=False)
    assert decode_attachment(bytes.fromhex(ATTACHMENT_HEX)).source_timestamp_ns == STAMP


@given(
    st.integers(-(2**63), 2**63 - 1),
    st.integers(-(2**63), 2**63 - 1),
    st.binary(min_size=16, max_size=16),
)
def test_attachment_round_trip(seq: int, stamp: int, gid: bytes) -> None:
    assert decode_attachment(encode_attachment(seq, stamp, gid)) == Attachment(seq, stamp, gid)


def test_legacy_keyed_attachment_decodes() -> None:
    legacy = z_serialize(
        ("sequence_number", Int64(SEQ), "source_timestamp", Int64(STAMP), "source_gid", GID)
    ).to_bytes()
    assert len(legacy) == LEGACY_ATTACHMENT_SIZE == 77
    assert legacy.hex().startswith("0f73657175656e63655f6e756d626572")
    assert decode_attachment(legacy) == Attachment(SEQ, STAMP, GID, legacy=True)
    wrong_key = legacy.replace(b"source_timestamp", b"source_timestump")
    with pytest.raises(AttachmentError, match="source_timestamp"):
        decode_attachment(wrong_key)


def test_malformed_attachments_are_refused() -> None:
    raw = encode_attachment(SEQ, STAMP, GID)
    for bad in (b"", raw[:-1], raw + b"\0", b"\x0f" + bytes(75)):
        with pytest.raises(AttachmentError, match="33 bytes"):
            decode_attachment(bad)
    with pytest.raises(AttachmentError, match="GID length byte"):
        decode_attachment(raw[:16] + b"\x0f" + raw[17:])
    with pytest.raises(AttachmentError, match="16 bytes"):
        encode_attachment(SEQ, STAMP, GID[:15])
    with pytest.raises(AttachmentError, match="int64"):
        encode_attachment(2**63, STAMP, GID)
    with pytest.raises(AttachmentError, match="integer"):
        encode_attachment(SEQ, 1.5, GID)  # type: ignore[arg-type]


def test_gid_is_a_deterministic_hash_of_the_token(monkeypatch: pytest.MonkeyPatch) -> None:
    gid = gid_of(DESIGN_PUBLISHER)
    assert len(gid) == 16 and gid == gid_of(DESIGN_PUBLISHER)
    assert gid != gid_of(DESIGN_NODE)
    monkeypatch.setitem(sys.modules, "xxhash", None)  # as if not installed
    assert gid_of(DESIGN_NODE) == hashlib.blake2b(DESIGN_NODE.encode(), digest_size=16).digest()


# --- messages -----------------------------------------------------------------------------


@pytest.mark.parametrize("distro", DISTROS)
def test_pose_round_trip(distro: Any) -> None:
    cov = ((0.04, 0.01), (0.01, 0.09))
    raw = encode_pose(1.5, -2.25, 2.5, cov, "map", 1_700_000_000_123_456_789, distro, yaw_var=0.3)
    assert raw[:4] == b"\x00\x01\x00\x00"
    pose = decode_pose(raw, distro)
    assert (pose.frame_id, pose.stamp_ns) == ("map", 1_700_000_000_123_456_789)
    assert (pose.x, pose.y) == (1.5, -2.25)
    assert pose.yaw == pytest.approx(2.5, abs=1e-12)
    assert pose.cov_xy == cov
    msg: Any = typestore(distro).deserialize_cdr(raw, POSE)
    covariance = np.asarray(msg.pose.covariance).reshape(6, 6)
    expected = np.zeros((6, 6))
    expected[:2, :2] = cov
    expected[5, 5] = 0.3
    np.testing.assert_array_equal(covariance, expected)
    backwards = encode_pose(0, 0, -3.0, cov, "map", 0, distro)
    assert decode_pose(backwards, distro).yaw == pytest.approx(-3.0)
    default: Any = typestore(distro).deserialize_cdr(
        encode_pose(0, 0, 0, cov, "m", 0, distro), POSE
    )
    assert default.pose.covariance[35] == 0.0  # the default yaw variance


def _rosbags_pose(covariance: Any, x: float = 1.0, q: tuple[float, ...] = (0, 0, 0, 1)) -> Any:
    """A PoseWithCovarianceStamped built with rosbags directly (not through the encoder)."""
    t = typestore("jazzy").types
    header = t["std_msgs/msg/Header"](
        stamp=t["builtin_interfaces/msg/Time"](sec=12, nanosec=34), frame_id="odom"
    )
    pose = t["geometry_msgs/msg/Pose"](
        position=t["geometry_msgs/msg/Point"](x=x, y=2.0, z=5.0),
        orientation=t["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]),
    )
    return t[POSE](
        header=header,
        pose=t["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=covariance),
    )


def test_pose_covariance_block_and_yaw_from_any_sender() -> None:
    store = typestore("jazzy")
    half = 0.4  # yaw 0.8 rad, written as a quaternion scaled by 3 (the yaw ignores the scale)
    q = (0.0, 0.0, 3 * math.sin(half), 3 * math.cos(half))
    for little_endian in (True, False):
        raw = bytes(
            store.serialize_cdr(
                _rosbags_pose(np.arange(36.0), q=q), POSE, little_endian=little_endian
            )
        )
        pose = decode_pose(raw, "jazzy")
        assert pose.cov_xy == ((0.0, 1.0), (6.0, 7.0))
        assert pose.yaw == pytest.approx(0.8, abs=1e-12)
        assert (pose.frame_id, pose.stamp_ns, pose.x, pose.y) == ("odom", 12_000_000_034, 1.0, 2.0)


def test_a_non_finite_pose_is_refused() -> None:
    store = typestore("jazzy")
    covariance = np.zeros(36)
    covariance[7] = np.inf
    for msg in (_rosbags_pose(covariance), _rosbags_pose(np.zeros(36), x=math.nan)):
        with pytest.raises(MessageError, match="non_finite") as caught:
            decode_pose(bytes(store.serialize_cdr(msg, POSE)), "jazzy")
        assert caught.value.reason == "non_finite"
    covariance = np.zeros(36)
    covariance[20] = np.nan  # not in the x/y block: not read
    raw = bytes(store.serialize_cdr(_rosbags_pose(covariance), POSE))
    assert decode_pose(raw, "jazzy").x == 1.0
    zero_q = _rosbags_pose(np.zeros(36), q=(0, 0, 0, 0))
    with pytest.raises(MessageError, match="bad_orientation"):
        decode_pose(bytes(store.serialize_cdr(zero_q, POSE)), "jazzy")
    cov = ((1.0, 0.0), (0.0, 1.0))
    for x, yaw, cov_xy in (
        (math.nan, 0.0, cov),
        (0.0, math.inf, cov),
        (0.0, 0.0, ((1, 0), (0, math.nan))),
    ):
        with pytest.raises(MessageError, match="non_finite"):
            encode_pose(x, 0.0, yaw, cov_xy, "map", 0, "jazzy")
    with pytest.raises(MessageError, match="non_finite"):
        encode_pose(0, 0, 0, cov, "map", 0, "jazzy", yaw_var=math.nan)
    with pytest.raises(MessageError, match="bad_value"):
        encode_pose(0, 0, 0, cov, "map", 0, "jazzy", yaw_var=-1.0)
    with pytest.raises(MessageError, match="bad_value"):
        encode_pose(0, 0, 0, ((1.0, 0.0, 0.0),), "map", 0, "jazzy")
    with pytest.raises(MessageError, match="bad_value"):
        encode_pose(0, 0, 0, cov, "map", -1, "jazzy")
    with pytest.raises(MessageError, match="bad_value"):
        encode_pose(0, 0, 0, cov, "map", 2**31 * 10**9, "jazzy")


@pytest.mark.parametrize("distro", DISTROS)
def test_path_round_trip(distro: Any) -> None:
    points = [(0.0, 0.0), (1.0, 0.0), (1.0, 2.5), (-0.5, 2.5)]
    raw = encode_path(points, "map", 5_000_000_001, distro)
    assert raw[:4] == b"\x00\x01\x00\x00"
    assert decode_path(raw, distro) == PathMsg("map", 5_000_000_001, points)
    msg: Any = typestore(distro).deserialize_cdr(raw, PATH)
    yaws = [2 * math.atan2(p.pose.orientation.z, p.pose.orientation.w) for p in msg.poses]
    assert yaws == pytest.approx([0.0, math.pi / 2, math.pi, math.pi])  # towards the next point
    assert {p.header.frame_id for p in msg.poses} == {"map"}
    plan = Plan.from_waypoints(decode_path(raw, distro).points, step_length=0.5)
    assert plan.m == 10


def test_an_empty_or_non_finite_path_is_refused() -> None:
    store = typestore("jazzy")
    t = store.types
    header = t["std_msgs/msg/Header"](
        stamp=t["builtin_interfaces/msg/Time"](sec=0, nanosec=0), frame_id="map"
    )
    with pytest.raises(MessageError, match="empty_path"):
        decode_path(bytes(store.serialize_cdr(t[PATH](header=header, poses=[]), PATH)), "jazzy")
    with pytest.raises(MessageError, match="empty_path"):
        encode_path([], "map", 0, "jazzy")
    with pytest.raises(MessageError, match="non_finite"):
        encode_path([(0, 0), (math.nan, 1)], "map", 0, "jazzy")
    with pytest.raises(MessageError, match="bad_value"):
        encode_path([(0, 0, 0)], "map", 0, "jazzy")
    msg: Any = store.deserialize_cdr(encode_path([(0, 0), (1, 1)], "map", 0, "jazzy"), PATH)
    msg.poses[1].pose.position.y = math.inf
    with pytest.raises(MessageError, match="non_finite"):
        decode_path(bytes(store.serialize_cdr(msg, PATH)), "jazzy")


def test_malformed_cdr_is_refused() -> None:
    path = encode_path([(0, 0), (1, 1)], "map", 0, "jazzy")
    pose = encode_pose(0, 0, 0, ((1, 0), (0, 1)), "map", 0, "jazzy")
    cases = {
        "empty": b"",
        "header only": path[:4],
        "truncated": path[:-10],
        "bad header": b"\x07\x07\x00\x00" + path[4:],
        "trailing garbage": path + bytes(8),
        "garbage": bytes(range(256)) * 2,
        "bad utf-8 frame": path.replace(b"map", b"\xffap"),
    }
    for name, raw in cases.items():
        with pytest.raises(MessageError, match="malformed") as caught:
            decode_path(raw, "jazzy")
        assert caught.value.reason == "malformed", name
    for raw in (pose[:-1], b"\x00\x01\x00\x00" + b"\xff" * 40):
        with pytest.raises(MessageError, match="malformed"):
            decode_pose(raw, "jazzy")


# --- progress -----------------------------------------------------------------------------


def _straight(m: int = 10) -> np.ndarray:
    return np.stack([np.arange(m + 1.0), np.zeros(m + 1)], axis=1)


def test_progress_is_monotone() -> None:
    progress = Progress(_straight(), tolerance_m=0.5)
    assert progress.step == 0 and progress.m == 10
    assert progress.update(0.1, 0.2) == 0
    assert progress.update(1.4, -0.1) == 1
    assert progress.update(5.2, 0.0) == 5
    assert progress.update(3.0, 0.0) == 5  # backwards: keeps the step
    assert progress.update(4.6, 0.0) == 5  # nearer step 5 than 4 anyway
    assert progress.update(10.3, 0.0) == 10
    assert progress.update(12.0, 0.0) == 10  # past the end, out of tolerance


def test_progress_does_not_jump_to_a_later_pass() -> None:
    # Out along y = 0 (steps 0..10) and back along y = 0.3 (steps 11..21).
    back = np.stack([np.arange(10.0, -1.0, -1.0), np.full(11, 0.3)], axis=1)
    plan = np.vstack([_straight(), back])
    near_return = (2.0, 0.25)  # 0.05 m from step 19, 0.25 m from step 2
    windowed = Progress(plan, tolerance_m=0.5, window=5, start_step=1)
    assert windowed.update(*near_return) == 2
    unwindowed = Progress(plan, tolerance_m=0.5, window=100, start_step=1)
    assert unwindowed.update(*near_return) == 19


def test_progress_keeps_its_step_out_of_tolerance_or_window() -> None:
    progress = Progress(_straight(), tolerance_m=0.5, window=3)
    assert progress.update(2.0, 0.0) == 2
    assert progress.update(4.0, 1.0) == 2  # off the plan by 1 m
    assert progress.update(8.0, 0.0) == 2  # on the plan, but beyond the window
    assert progress.update(5.0, 0.3) == 5  # at most `window` steps ahead
    assert Progress(_straight(), tolerance_m=5.0, window=3).update(8.0, 0.0) == 3
    assert Progress(_straight(), tolerance_m=0.5, start_step=9).update(1.0, 0.0) == 9


def test_progress_refuses_bad_arguments() -> None:
    with pytest.raises(ModelError, match="plan points"):
        Progress(np.zeros((3, 3)), 1.0)
    with pytest.raises(ModelError, match="plan points"):
        Progress(np.zeros((0, 2)), 1.0)
    with pytest.raises(ModelError, match="finite"):
        Progress([(0, 0), (math.nan, 1)], 1.0)
    for tolerance in (0.0, -1.0, math.inf, math.nan):
        with pytest.raises(ModelError, match="tolerance"):
            Progress(_straight(), tolerance)
    with pytest.raises(ModelError, match="window"):
        Progress(_straight(), 1.0, window=0)
    with pytest.raises(ModelError, match="start step"):
        Progress(_straight(), 1.0, start_step=11)
    with pytest.raises(ModelError, match="finite"):
        Progress(_straight(), 1.0).update(math.nan, 0.0)
