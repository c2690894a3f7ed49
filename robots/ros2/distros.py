"""ROS 2 distributions an rmw_zenoh robot may run, and what differs between them on the wire:
the type hash in every key and token, and the message definitions (the typestore).

rmw_zenoh on Humble writes the literal ``TypeHashNotSupported`` where Jazzy and Kilted write
the REP-2011 hash ``RIHS01_<sha256 hex>`` of the type's description.  Keys must match
exactly, so a node of one kind never hears a node of the other.
"""

from __future__ import annotations

import re
from functools import cache
from typing import Final, Literal, get_args

from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.store import Typestore

Distro = Literal["humble", "jazzy", "kilted"]
#: Every :data:`Distro`, e.g. for a command line's choices.
DISTROS: Final[tuple[Distro, ...]] = get_args(Distro)
#: What rmw_zenoh on Humble puts in the type-hash slot of keys and tokens.
HUMBLE_TYPE_HASH: Final = "TypeHashNotSupported"

_STORES: Final[dict[Distro, Stores]] = {
    "humble": Stores.ROS2_HUMBLE,
    "jazzy": Stores.ROS2_JAZZY,
    "kilted": Stores.ROS2_KILTED,
}
_PART = r"[A-Za-z][A-Za-z0-9_]*"
_ROS_TYPE = re.compile(rf"^({_PART})/(msg|srv|action)/({_PART})$")
_DDS_TYPE = re.compile(rf"^({_PART})::(msg|srv|action)::dds_::({_PART})_$")


def typestore(distro: Distro) -> Typestore:
    """The rosbags typestore holding ``distro``'s standard message definitions (loaded once).

    Raises ``ValueError`` for a name that is not a :data:`Distro`."""
    if distro not in _STORES:
        raise ValueError(f"unknown ROS 2 distro {distro!r}: one of {', '.join(DISTROS)}")
    return _load(_STORES[distro])


def type_hash(distro: Distro, ros_type: str) -> str:
    """The type hash rmw_zenoh on ``distro`` writes for ``ros_type`` (``pkg/msg/Name``).

    Returns
    -------
    ``"TypeHashNotSupported"`` on Humble; on Jazzy and Kilted ``"RIHS01_"`` + 64 lowercase hex
    digits, computed from that distro's definition of the type (cached).

    Raises ``ValueError`` for an unknown distro, a malformed type name, or a type the distro's
    typestore does not define (on Humble too, so a misspelt type fails on every distro).  A
    robot built with patched message definitions has other hashes: take them from its
    liveliness tokens (``keys.parse_token``) instead."""
    store = typestore(distro)
    dds_type_name(ros_type)  # refuses a malformed name
    if ros_type not in store.types:
        raise ValueError(f"{distro} defines no type {ros_type!r}")
    if distro == "humble":
        return HUMBLE_TYPE_HASH
    return _rihs01(_STORES[distro], ros_type)


def dds_type_name(ros_type: str) -> str:
    """The DDS name rmw_zenoh uses for a ROS type in keys and tokens:
    ``nav_msgs/msg/Path`` → ``nav_msgs::msg::dds_::Path_``.  ``ValueError`` unless
    ``ros_type`` is ``pkg/msg/Name`` (or ``srv``/``action``)."""
    match = _ROS_TYPE.match(ros_type)
    if match is None:
        raise ValueError(f"not a ROS type name (pkg/msg/Name): {ros_type!r}")
    package, kind, name = match.groups()
    return f"{package}::{kind}::dds_::{name}_"


def ros_type_name(dds_type: str) -> str:
    """The inverse of :func:`dds_type_name`: ``nav_msgs::msg::dds_::Path_`` →
    ``nav_msgs/msg/Path``.  ``ValueError`` for any other shape."""
    match = _DDS_TYPE.match(dds_type)
    if match is None:
        raise ValueError(f"not a DDS type name (pkg::msg::dds_::Name_): {dds_type!r}")
    package, kind, name = match.groups()
    return f"{package}/{kind}/{name}"


@cache
def _load(store: Stores) -> Typestore:
    return get_typestore(store)


@cache
def _rihs01(store: Stores, ros_type: str) -> str:
    return _load(store).hash_rihs01(ros_type)
