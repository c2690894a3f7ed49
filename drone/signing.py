"""MAVLink 2 message signing on a pymavlink connection: one shared secret, from a passphrase.

Both ends of the drone link use it: ``voa drone-sim`` signs what it sends and drops what is not
signed with its key, as ArduPilot does once it has one; the dispatcher's pilot signs its
commands and checks the vehicle's replies.  The signatures, timestamps and replay rules are
pymavlink's own (``mav.signing``, ``mavfile.setup_signing``); this module adds what pymavlink
leaves to its user:

- the key: 32 bytes, SHA-256 of a passphrase — what MAVProxy's ``signing key PASSPHRASE``
  derives, so a ground station given the same passphrase talks to the same vehicle — read from
  a file holding the passphrase on one line (:func:`read_key_file`);
- a clock: pymavlink starts a link's timestamp at the wall clock and then only adds one per
  message sent, so a long-lived link falls behind and a vehicle that restarts takes its
  messages for a stale stream; :func:`advance_clock` moves it up to the wall clock, as
  ArduPilot does from its GPS time;
- one replay record per vehicle: the links of one vehicle share their stream timestamps, so a
  message recorded on one link cannot be played back on another (ArduPilot's rule);
- a failed check leaves no trace: pymavlink records a packet's timestamp for its stream
  *before* it compares the signature, so a single forged packet carrying a legitimate
  sender's ids and a timestamp far ahead would lock that sender out until its own clock caught
  up.  The MAVLink C library (ArduPilot's) checks the signature first; :func:`enable_signing` wraps
  pymavlink's check to restore the stream's record when the packet is refused;
- counts of what was refused (:class:`Rejections`), split into unsigned, badly signed and
  replayed (or stale) packets, for the vehicle's log.
"""

from __future__ import annotations

import hashlib
import struct
import threading
from collections.abc import Callable
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

#: The passphrase file's name inside a ``--security`` directory.
KEY_FILE_NAME = "mavlink-signing.key"
#: MAVLink signing timestamps count 10 µs units from 2015-01-01 00:00 UTC.
EPOCH_2015 = 1420070400
TICKS_PER_S = 100_000
#: A new stream whose timestamp is this far behind ours is refused (pymavlink's and the C
#: library's rule), in timestamp units.
NEW_STREAM_WINDOW = 60 * TICKS_PER_S
_SIGNATURE_LEN = 13  # link id (1), timestamp (6), signature (6)


class SigningKeyError(ValueError):
    """A key file that cannot be used; the message names the file and what is wrong."""


def key_from_passphrase(passphrase: str) -> bytes:
    """The 32-byte secret key MAVProxy derives from ``passphrase`` (SHA-256 of its UTF-8)."""
    return hashlib.sha256(passphrase.encode("utf-8")).digest()


def key_file_in(security_dir: str | Path) -> Path:
    """Where the passphrase lives inside a security directory."""
    return Path(security_dir) / KEY_FILE_NAME


def read_key_file(path: str | Path) -> bytes:
    """The secret key of the passphrase in ``path`` (its first line, surrounding blanks and the
    line end left out); :class:`SigningKeyError` when the file is missing, unreadable, empty or
    holds more than one line."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise SigningKeyError(f"cannot read the MAVLink signing key file {path}: {exc}") from exc
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    if not lines:
        raise SigningKeyError(f"the MAVLink signing key file {path} holds no passphrase")
    if len(lines) > 1:
        raise SigningKeyError(
            f"the MAVLink signing key file {path} must hold one line (a passphrase), "
            f"not {len(lines)}"
        )
    return key_from_passphrase(lines[0])


def signing_timestamp(unix_time: float) -> int:
    """``unix_time`` as a MAVLink signing timestamp (10 µs units since 2015-01-01)."""
    return int(max(unix_time - EPOCH_2015, 0.0) * TICKS_PER_S)


@dataclass
class Rejections:
    """Incoming packets refused on the links that share it."""

    bad_signature: int = 0
    replayed: int = 0  # a good signature's timestamp not newer than its stream's, or stale
    refused: int = 0  # every refusal, unsigned ones included
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False, compare=False)

    @property
    def unsigned(self) -> int:
        """Unsigned (and MAVLink 1) packets: pymavlink asks the same callback about them and
        about signed packets it refused, which the signature check has counted already."""
        return self.refused - self.bad_signature - self.replayed

    def describe(self) -> str:
        return (
            f"{self.unsigned} unsigned, {self.bad_signature} bad-signature, "
            f"{self.replayed} replayed messages"
        )

    def count(self, kind: str) -> None:
        with self._lock:
            setattr(self, kind, getattr(self, kind) + 1)


@dataclass
class SigningState:
    """What the links of one end share: the key, the replay record and the counts."""

    key: bytes
    streams: dict[tuple[int, int, int], int] = field(default_factory=dict)
    rejections: Rejections = field(default_factory=Rejections)


def enable_signing(
    conn: Any,
    state: SigningState,
    link_id: int,
    unix_time: float,
    lock: AbstractContextManager[Any] | None = None,
) -> None:
    """Sign everything ``conn`` (a pymavlink ``mavfile``) sends and accept only packets signed
    with ``state.key``: unsigned ones and MAVLink 1 are dropped (no callback lets them through),
    badly signed or replayed ones too.  ``lock``, when given, is held while an incoming
    signature is checked: pymavlink raises the link's outgoing timestamp there, which must not
    race a sender on another thread (a repeated timestamp would be refused as a replay)."""
    conn.setup_signing(
        state.key,
        sign_outgoing=True,
        allow_unsigned_callback=_refuse_unsigned(state.rejections),
        initial_timestamp=signing_timestamp(unix_time),
        link_id=link_id,
    )
    mav = conn.mav
    mav.signing.stream_timestamps = state.streams
    mav.check_signature = _checked_first(mav, state.rejections, lock or nullcontext())


def advance_clock(conn: Any, unix_time: float) -> None:
    """Move ``conn``'s outgoing signing timestamp up to the wall clock (never back)."""
    signing = conn.mav.signing
    signing.timestamp = max(signing.timestamp, signing_timestamp(unix_time))


def _refuse_unsigned(rejections: Rejections) -> Callable[[Any, int], bool]:
    """pymavlink asks this about every unsigned packet and every refused signed one."""

    def refuse(mav: Any, msg_id: int) -> bool:
        rejections.count("refused")
        return False

    return refuse


def _checked_first(
    mav: Any, rejections: Rejections, lock: AbstractContextManager[Any]
) -> Callable[[bytearray, int, int], bool]:
    """pymavlink's signature check, leaving the stream record as it was when it refuses."""
    check = mav.check_signature  # the bound method, before this replaces it on the instance

    def checked(msgbuf: bytearray, src_system: int, src_component: int) -> bool:
        sig = msgbuf[-_SIGNATURE_LEN:]
        link_id = sig[0]
        (timestamp,) = struct.unpack("<Q", bytes(sig[1:7]) + b"\0\0")
        key = (link_id, src_system, src_component)
        with lock:
            before = mav.signing.stream_timestamps.get(key)
            ours = mav.signing.timestamp
            ok = bool(check(msgbuf, src_system, src_component))
            if ok:
                return True
            if before is None:
                mav.signing.stream_timestamps.pop(key, None)
            else:
                mav.signing.stream_timestamps[key] = before
        old = timestamp <= before if before is not None else timestamp + NEW_STREAM_WINDOW < ours
        rejections.count("replayed" if old else "bad_signature")
        return False

    return checked
