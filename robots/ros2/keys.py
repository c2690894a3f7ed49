"""rmw_zenoh's Zenoh key expressions: where a topic's samples go, and the liveliness tokens
by which nodes and their publishers/subscriptions appear in the ROS graph.

Data key (one per topic, type and hash; no wildcards on rmw_zenoh's side)::

    <domain>/<topic without one leading and one trailing '/'>/<dds type>/<type hash>

e.g. ``0/robot1/plan/nav_msgs::msg::dds_::Path_/RIHS01_1957…334b``: the topic's inner
slashes stay, so it spans several key chunks.

Liveliness tokens (each name "mangled": every ``/`` becomes ``%``, so one name is one chunk;
the empty namespace and the default enclave are ``/``, hence ``%``)::

    @ros2_lv/<domain>/<zid>/<nid>/<nid>/NN/<enclave>/<namespace>/<node>
    @ros2_lv/<domain>/<zid>/<nid>/<eid>/<MP|MS>/<enclave>/<namespace>/<node>/<topic>/
             <dds type>/<type hash>/<qos>            (one key: the line break is not in it)

``zid`` is the Zenoh session id (``str(session.info.zid())``), ``nid``/``eid`` decimal ids
from one counter per session (a node's token carries its own id twice).  In tokens the topic
keeps its leading slash (``/plan`` → ``%plan``); in data keys it does not.

Malformed input raises :class:`KeyFormatError` (a ``ValueError``) saying what is wrong.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Final, Literal, NamedTuple, cast, get_args

from robots.ros2.distros import Distro, dds_type_name, ros_type_name
from robots.ros2.distros import type_hash as distro_type_hash

#: The admin space chunk all liveliness tokens live under.
LIVELINESS_ROOT: Final = "@ros2_lv"
#: Token kinds: node, message publisher, message subscription, service server, service client.
TokenKind = Literal["NN", "MP", "MS", "SS", "SC"]
EndpointKind = Literal["MP", "MS"]
#: rmw_zenoh's default history depth: a token leaves the depth out when it equals this.
DEFAULT_DEPTH: Final = 42

_TOKEN_KINDS: Final[tuple[TokenKind, ...]] = get_args(TokenKind)
_NAME = re.compile(r"^[A-Za-z0-9_]+$")
#: A fully qualified name: ``/a/b`` (a trailing slash tolerated, as rmw_zenoh strips one).
_FQ_NAME = re.compile(r"^(/[A-Za-z0-9_]+)+/?$")
_ZID = re.compile(r"^[0-9a-f]{1,32}$")
_HASH = re.compile(r"^(TypeHashNotSupported|RIHS01_[0-9a-f]{64})$")
_DECIMAL = re.compile(r"^(0|[1-9][0-9]*)$")
#: Chunks of a node token and of an endpoint token.  Rolling may append a 14th chunk to an
#: endpoint token (buffer back-ends); it is accepted and ignored.
_NODE_CHUNKS: Final = 9
_ENDPOINT_CHUNKS: Final = 13


class KeyFormatError(ValueError):
    """A key, token or name that does not have rmw_zenoh's form."""


class TopicKey(NamedTuple):
    """A parsed data key.  ``topic`` is fully qualified again (``/robot1/plan``), so it can be
    passed back to :func:`topic_key`."""

    domain: int
    topic: str
    dds_type: str
    type_hash: str


@dataclass(frozen=True)
class Token:
    """A parsed liveliness token, names unmangled (``%robot1`` → ``/robot1``; ``%`` → ``/``).

    ``eid`` equals ``nid`` for a node (kind ``NN``); ``topic``, ``dds_type``, ``type_hash`` and
    ``qos`` are ``None`` for a node and set for every other kind."""

    domain: int
    zid: str
    nid: int
    eid: int
    kind: TokenKind
    enclave: str
    namespace: str
    node: str
    topic: str | None = None
    dds_type: str | None = None
    type_hash: str | None = None
    qos: str | None = None

    @property
    def ros_type(self) -> str | None:
        """``dds_type`` as a ROS type name (``nav_msgs/msg/Path``); ``None`` for a node.
        ``KeyFormatError`` if the DDS name is not of rmw_zenoh's form."""
        if self.dds_type is None:
            return None
        try:
            return ros_type_name(self.dds_type)
        except ValueError as e:
            raise KeyFormatError(str(e)) from None


def liveliness_prefix(domain: int) -> str:
    """``@ros2_lv/<domain>``: every token of the domain is under it (subscribe to
    ``liveliness_prefix(domain) + "/**"`` to see its graph)."""
    return f"{LIVELINESS_ROOT}/{_domain(domain)}"


def topic_key(
    domain: int, fq_topic: str, ros_type: str, distro: Distro, type_hash: str | None = None
) -> str:
    """The data key of topic ``fq_topic`` (fully qualified, e.g. ``/robot1/plan``) carrying
    ``ros_type`` (``nav_msgs/msg/Path``) in ROS domain ``domain``.

    ``type_hash`` overrides the distro's own hash (:func:`robots.ros2.distros.type_hash`),
    e.g. with one learned from the robot's tokens; it must be ``TypeHashNotSupported`` or
    ``RIHS01_`` + 64 lowercase hex digits."""
    if type_hash is None:
        type_hash = distro_type_hash(distro, ros_type)
    return _topic_base(domain, fq_topic, ros_type) + "/" + _type_hash(type_hash)


def topic_key_any_hash(domain: int, fq_topic: str, ros_type: str) -> str:
    """:func:`topic_key` with ``*`` for the type hash: a subscription on it also receives
    samples of a robot whose hash differs from ours, which the adapter can then count
    (compare :func:`parse_topic_key`'s ``type_hash``) rather than never see."""
    return _topic_base(domain, fq_topic, ros_type) + "/*"


def parse_topic_key(key: str) -> TopicKey:
    """Split a data key into (domain, fully qualified topic, DDS type, type hash).

    The hash is returned as found (it is what the adapter compares); the domain must be
    decimal, the topic at least one chunk, the DDS type of rmw_zenoh's form."""
    chunks = str(key).split("/")
    if len(chunks) < 4 or any(not c for c in chunks):
        raise KeyFormatError(f"not an rmw_zenoh topic key (domain/topic/type/hash): {key!r}")
    domain, topic, dds_type, hash_ = chunks[0], chunks[1:-2], chunks[-2], chunks[-1]
    try:
        ros_type_name(dds_type)
    except ValueError as e:
        raise KeyFormatError(f"{e} in key {key!r}") from None
    return TopicKey(_decimal(domain, "domain"), "/" + "/".join(topic), dds_type, hash_)


def node_token(domain: int, zid: str, nid: int, enclave: str, namespace: str, node: str) -> str:
    """The liveliness token of a node.

    Parameters
    ----------
    domain : ROS domain id.
    zid : the Zenoh session id, lowercase hex (``str(session.info.zid())``).
    nid : the node's entity id (decimal in the token, twice).
    enclave, namespace : ``/`` or fully qualified (``/robot1``); ``""`` means ``/``.
    node : the node's name (no slashes)."""
    return "/".join(
        [
            liveliness_prefix(domain),
            _zid(zid),
            str(_id(nid, "nid")),
            str(_id(nid, "nid")),
            "NN",
            _mangle(_scope(enclave, "enclave")),
            _mangle(_scope(namespace, "namespace")),
            _node(node),
        ]
    )


def endpoint_token(
    domain: int,
    zid: str,
    nid: int,
    eid: int,
    kind: EndpointKind,
    enclave: str,
    namespace: str,
    node: str,
    topic: str,
    ros_type: str,
    type_hash: str,
    qos: str,
) -> str:
    """The liveliness token of a publisher (``kind="MP"``) or subscription (``"MS"``) of
    node ``nid`` on ``topic`` (fully qualified, mangled with its leading slash).

    ``eid`` is the endpoint's own entity id, ``ros_type`` ``pkg/msg/Name`` (written as its DDS
    name), ``type_hash`` as in :func:`topic_key`, ``qos`` from :func:`qos_string`; the rest as
    in :func:`node_token`."""
    if kind not in ("MP", "MS"):
        raise KeyFormatError(f"endpoint kind must be 'MP' or 'MS', got {kind!r}")
    return "/".join(
        [
            liveliness_prefix(domain),
            _zid(zid),
            str(_id(nid, "nid")),
            str(_id(eid, "eid")),
            kind,
            _mangle(_scope(enclave, "enclave")),
            _mangle(_scope(namespace, "namespace")),
            _node(node),
            _mangle(_fq_topic(topic)),
            _dds_type(ros_type),
            _type_hash(type_hash),
            _qos(qos),
        ]
    )


def parse_token(key: str) -> Token:
    """Parse a liveliness token of any kind (``NN``, ``MP``, ``MS``, ``SS``, ``SC``) and
    unmangle its names.  Lenient like rmw_zenoh's own parser: names need only be non-empty;
    the domain and ids must be decimal and the kind known."""
    chunks = str(key).split("/")
    if chunks[0] != LIVELINESS_ROOT or len(chunks) < _NODE_CHUNKS or any(not c for c in chunks):
        raise KeyFormatError(f"not an rmw_zenoh liveliness token: {key!r}")
    kind = chunks[5]
    if kind not in _TOKEN_KINDS:
        raise KeyFormatError(f"unknown token kind {kind!r} in {key!r}")
    expected = (_NODE_CHUNKS,) if kind == "NN" else (_ENDPOINT_CHUNKS, _ENDPOINT_CHUNKS + 1)
    if len(chunks) not in expected:
        raise KeyFormatError(
            f"a {kind} token has {' or '.join(map(str, expected))} chunks, got {len(chunks)}: "
            f"{key!r}"
        )
    endpoint = kind != "NN"
    return Token(
        domain=_decimal(chunks[1], "domain"),
        zid=chunks[2],
        nid=_decimal(chunks[3], "nid"),
        eid=_decimal(chunks[4], "eid"),
        kind=cast(TokenKind, kind),
        enclave=_unmangle(chunks[6]),
        namespace=_unmangle(chunks[7]),
        node=_unmangle(chunks[8]),
        topic=_unmangle(chunks[9]) if endpoint else None,
        dds_type=_unmangle(chunks[10]) if endpoint else None,
        type_hash=_unmangle(chunks[11]) if endpoint else None,
        qos=chunks[12] if endpoint else None,
    )


def qos_string(reliable: bool = True, transient_local: bool = False, depth: int = 10) -> str:
    """The QoS chunk of an endpoint token for a KEEP_LAST endpoint of ``depth`` with the
    default deadline, lifespan and (automatic, infinite) liveliness.

    The chunk is ``R:D:H,depth:DLs,DLns:LSs,LSns:LV,LLs,LLns``; a field equal to rmw_zenoh's
    default (reliable, volatile, keep-last, depth 42, infinite, automatic) is left empty and
    any other is the decimal rmw enum value (best effort 2, transient local 1).  So
    ``qos_string()`` is ``::,10:,:,:,,`` and ``qos_string(False)`` ``2::,10:,:,:,,``."""
    if isinstance(depth, bool) or not isinstance(depth, int) or depth < 1:
        raise KeyFormatError(f"history depth must be a positive integer, got {depth!r}")
    reliability = "" if reliable else "2"
    durability = "1" if transient_local else ""
    history_depth = "" if depth == DEFAULT_DEPTH else str(depth)
    return f"{reliability}:{durability}:,{history_depth}:,:,:,,"


def _topic_base(domain: int, fq_topic: str, ros_type: str) -> str:
    topic = _fq_topic(fq_topic)[1:]
    if topic.endswith("/"):
        topic = topic[:-1]
    return f"{_domain(domain)}/{topic}/{_dds_type(ros_type)}"


def _id(value: int, what: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise KeyFormatError(f"{what} must be a non-negative integer, got {value!r}")
    return value


def _domain(domain: int) -> int:
    return _id(domain, "domain")


def _decimal(text: str, what: str) -> int:
    if not _DECIMAL.match(text):
        raise KeyFormatError(f"{what} must be a decimal number, got {text!r}")
    return int(text)


def _zid(zid: str) -> str:
    if not isinstance(zid, str) or not _ZID.match(zid):
        raise KeyFormatError(f"zid must be 1-32 lowercase hex digits, got {zid!r}")
    return zid


def _scope(name: str, what: str) -> str:
    """An enclave or namespace: ``""`` is ``/`` (as rcl passes the root namespace)."""
    if name in ("", "/"):
        return "/"
    if not isinstance(name, str) or not _FQ_NAME.match(name) or name.endswith("/"):
        raise KeyFormatError(f"{what} must be '/' or like '/robot1', got {name!r}")
    return name


def _node(name: str) -> str:
    if not isinstance(name, str) or not _NAME.match(name):
        raise KeyFormatError(f"node name must be letters, digits and '_', got {name!r}")
    return name


def _fq_topic(topic: str) -> str:
    if not isinstance(topic, str) or not _FQ_NAME.match(topic):
        raise KeyFormatError(f"topic must be fully qualified like '/robot1/plan', got {topic!r}")
    return topic


def _dds_type(ros_type: str) -> str:
    try:
        return dds_type_name(ros_type)
    except ValueError as e:
        raise KeyFormatError(str(e)) from None


def _type_hash(value: str) -> str:
    if not isinstance(value, str) or not _HASH.match(value):
        raise KeyFormatError(
            f"type hash must be 'TypeHashNotSupported' or 'RIHS01_' + 64 hex digits, got {value!r}"
        )
    return value


def _qos(qos: str) -> str:
    if not isinstance(qos, str) or "/" in qos or len(qos.split(":")) != 6:
        raise KeyFormatError(f"QoS chunk must have six ':'-separated parts, got {qos!r}")
    return qos


def _mangle(name: str) -> str:
    return name.replace("/", "%")


def _unmangle(chunk: str) -> str:
    return chunk.replace("%", "/")
