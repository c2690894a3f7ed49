"""The attachment rmw_zenoh puts on every sample it publishes, and requires on every sample it
receives (a sample without one, or with a malformed one, is dropped).

The current layout (rmw_zenoh humble ≥ 0.1.2, jazzy ≥ 0.2.4, every kilted) is Zenoh's
serialisation of ``(int64, int64, uint8[16])``, 33 bytes::

    offset  size  content
    0       8     sequence number, int64 little endian (1 for a publisher's first sample)
    8       8     source timestamp, int64 little endian, ns since the UNIX epoch
    16      1     0x10: the length of the GID that follows (LEB128)
    17      16    the publisher's GID

Older releases wrote a keyed layout of 77 bytes: the strings ``sequence_number``,
``source_timestamp`` and ``source_gid``, each before its value and each prefixed by its length
(so the first byte is 0x0f).  :func:`decode_attachment` reads both; :func:`encode_attachment`
writes the current one.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Final

#: Bytes of a GID (every distro, Humble included).
GID_SIZE: Final = 16
#: Bytes of the current attachment layout and of the legacy keyed one.
ATTACHMENT_SIZE: Final = 8 + 8 + 1 + GID_SIZE
LEGACY_ATTACHMENT_SIZE: Final = 77

_INT64 = (-(2**63), 2**63 - 1)
_LEGACY_KEYS: Final = (b"sequence_number", b"source_timestamp", b"source_gid")


class AttachmentError(ValueError):
    """An attachment that is neither of rmw_zenoh's layouts, or values that do not fit one."""


@dataclass(frozen=True)
class Attachment:
    """A sample's metadata.  ``legacy``: it came in the keyed 77-byte layout."""

    sequence_number: int
    source_timestamp_ns: int
    source_gid: bytes
    legacy: bool = False


def encode_attachment(sequence_number: int, source_timestamp_ns: int, source_gid: bytes) -> bytes:
    """The 33-byte attachment of a sample.

    Parameters
    ----------
    sequence_number : the publisher's count of its samples, from 1 (int64).
    source_timestamp_ns : wall-clock time of publication, ns since the UNIX epoch (int64).
    source_gid : the publisher's 16-byte GID (:func:`gid_of` its token)."""
    for name, value in (("sequence number", sequence_number), ("timestamp", source_timestamp_ns)):
        if isinstance(value, bool) or not isinstance(value, int):
            raise AttachmentError(f"{name} must be an integer, got {value!r}")
        if not _INT64[0] <= value <= _INT64[1]:
            raise AttachmentError(f"{name} {value} does not fit in an int64")
    gid = bytes(source_gid)
    if len(gid) != GID_SIZE:
        raise AttachmentError(f"a GID has {GID_SIZE} bytes, got {len(gid)}")
    return (
        sequence_number.to_bytes(8, "little", signed=True)
        + source_timestamp_ns.to_bytes(8, "little", signed=True)
        + bytes([GID_SIZE])
        + gid
    )


def decode_attachment(raw: bytes) -> Attachment:
    """Read an attachment of either layout (told apart by length and first byte).

    Raises :class:`AttachmentError` naming the problem: a length that is neither 33 nor 77, a
    GID length byte other than 0x10, or (legacy) a key other than the expected one."""
    data = bytes(raw)
    if len(data) == ATTACHMENT_SIZE:
        if data[16] != GID_SIZE:
            raise AttachmentError(
                f"GID length byte at offset 16 is 0x{data[16]:02x}, expected 0x{GID_SIZE:02x}"
            )
        return Attachment(_int64(data, 0), _int64(data, 8), data[17:])
    if len(data) == LEGACY_ATTACHMENT_SIZE and data[0] == len(_LEGACY_KEYS[0]):
        return _decode_legacy(data)
    raise AttachmentError(
        f"an rmw_zenoh attachment has {ATTACHMENT_SIZE} bytes (or {LEGACY_ATTACHMENT_SIZE} in "
        f"the legacy keyed layout, first byte 0x0f), got {len(data)}"
    )


def gid_of(token_key: str) -> bytes:
    """A 16-byte GID for the entity whose liveliness token is ``token_key``, the same for the
    same key on every call.

    rmw_zenoh takes the XXH3-128 hash of the token (low 64 bits then high 64, little endian);
    this does the same when the optional ``xxhash`` package is installed and otherwise takes
    BLAKE2b-128.  Either will do: receivers do not check a GID against the token, they only
    report it (message info, endpoint info)."""
    key = token_key.encode()
    try:
        from xxhash import xxh3_128_intdigest
    except ImportError:
        return hashlib.blake2b(key, digest_size=GID_SIZE).digest()
    return int(xxh3_128_intdigest(key)).to_bytes(GID_SIZE, "little")


def _int64(data: bytes, offset: int) -> int:
    return int.from_bytes(data[offset : offset + 8], "little", signed=True)


def _decode_legacy(data: bytes) -> Attachment:
    """``[len key value]`` three times: two int64 values, then the GID as a sequence."""
    values: list[bytes] = []
    at = 0
    for key, size in zip(_LEGACY_KEYS, (8, 8, 1 + GID_SIZE), strict=True):
        got = data[at + 1 : at + 1 + len(key)]
        if data[at] != len(key) or got != key:
            raise AttachmentError(
                f"legacy attachment: expected key {key.decode()!r} at offset {at}, got {got!r}"
            )
        at += 1 + len(key)
        values.append(data[at : at + size])
        at += size
    seq, stamp, gid = values
    if gid[0] != GID_SIZE:
        raise AttachmentError(f"legacy attachment: GID length byte 0x{gid[0]:02x}, expected 0x10")
    return Attachment(_int64(seq, 0), _int64(stamp, 0), gid[1:], legacy=True)
