"""``voa record`` and ``voa replay``: the fleet's bus to an MCAP file Foxglove opens, and a
recording's robots back onto a bus.

``voa record --out FILE.mcap [--duration S]`` subscribes to every key of the fleet
(``<fleet>/**``: plans, beliefs, truths, assists, decisions, drone telemetry; liveliness
tokens are not samples and are not recorded) and writes each sample as one MCAP message:

- one channel per Zenoh key, its topic the key (``voa/default/robots/r1/belief``), its
  message encoding ``json`` (the payload as it was on the bus);
- one schema per message schema, named by its id (``voa.belief/1``), encoding
  ``jsonschema``, its data the pydantic model's ``model_json_schema()``;
- ``log_time`` the receive time (unix ns), ``publish_time`` the message's own ``stamp`` when
  it has one (ns; a belief's or truth's is simulated seconds of its robot, a drone's unix
  seconds) and the receive time otherwise.

A payload whose schema is unknown or which does not decode (``protocol.decode``) is counted by
reason and skipped.  At start the recorder also asks the robots for their plans (the plan
queryable), so a recording begun after the robots still has them.  It stops at
``--duration`` or at SIGINT/SIGTERM, and then finishes the file (summary and indexes).

``voa replay FILE.mcap [--speed X]`` puts a recording's robot side back on a bus, at the
recorded times scaled by ``1/X``: plans, beliefs and truths on their keys under ``--fleet``
(the keys are rebuilt from each message's ``robot_id``, so a recording plays on any fleet),
each robot's plan queryable answered with the latest plan replayed for it, and each robot's
liveliness token ``alive/robots/<id>`` declared at its first message and undeclared
:data:`OFFLINE_AFTER_S` recorded seconds after its last one (or at the recording's end if that
comes first; a robot silent for longer and back later goes offline and online again).
Decisions, assists and drone telemetry are not replayed: a coordinator listening makes its own.

The pure part (schemas, stamps, the replay's schedule) comes first; the two processes after.
"""

from __future__ import annotations

import argparse
import json
import logging
import queue
import signal
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Annotated, Any, Literal

from pydantic import Field, model_validator

from robots.wire.bus import BusOptions
from robots.wire.config import ConfigError, Metavar, add_options, load
from robots.wire.protocol import SCHEMAS, Keys, ProtocolError, decode

log = logging.getLogger("voa.record")

#: Messages of the robot side: what ``voa replay`` puts back, and the key each goes on.
ROBOT_KEYS: dict[str, Callable[[Keys, str], str]] = {
    "voa.plan/1": Keys.plan,
    "voa.belief/1": Keys.belief,
    "voa.truth/1": Keys.truth,
}
#: A robot whose recording is silent this long (recorded seconds) is gone: robots send a
#: belief at least every 1 / ``--belief-rate`` s (0.2 s by default).
OFFLINE_AFTER_S = 1.0
#: Seconds between progress lines on stderr.
PROGRESS_S = 5.0
#: How long the recorder waits for the robots' plans at start, seconds.
PLAN_QUERY_TIMEOUT_S = 2.0
MCAP_PROFILE = ""
MCAP_LIBRARY = "voa record"

# --- pure: what a sample is, and when to replay what -------------------------------------------


def schema_of(encoding: str, payload: bytes) -> str | None:
    """The schema id of a sample: from its Zenoh encoding (``application/json;voa.belief/1``),
    else from the payload's ``"schema"`` (None: neither names one)."""
    _, sep, suffix = encoding.partition(";")
    if sep and suffix:
        return suffix
    try:
        doc = json.loads(payload)
    except ValueError:
        return None
    schema = doc.get("schema") if isinstance(doc, dict) else None
    return schema if isinstance(schema, str) else None


def publish_time_ns(msg: Any, received_ns: int) -> int:
    """A message's own ``stamp`` (seconds) in ns when it has one, else ``received_ns``."""
    stamp = getattr(msg, "stamp", None)
    if isinstance(stamp, float | int):
        return max(0, round(stamp * 1e9))
    return received_ns


def json_schema(schema: str) -> bytes:
    """The JSON Schema of message schema ``schema`` (a key of ``protocol.SCHEMAS``)."""
    return json.dumps(SCHEMAS[schema].model_json_schema()).encode()


@dataclass(frozen=True)
class Recorded:
    """One message of a recording: receive time (unix ns), topic (the key), schema, payload."""

    log_time_ns: int
    topic: str
    schema: str
    data: bytes


@dataclass(frozen=True)
class Cue:
    """One thing the replay does ``at`` seconds (recorded time) after its start: put a robot's
    message (``schema``, ``data``), or bring the robot ``online`` / ``offline``."""

    at: float
    action: Literal["online", "put", "offline"]
    robot_id: str
    schema: str = ""
    data: bytes = b""


def replay_cues(
    recorded: Iterable[Recorded], offline_after_s: float = OFFLINE_AFTER_S
) -> list[Cue]:
    """The replay of ``recorded`` (in log-time order): its robot side's messages at their
    offsets from the first, each robot online just before its first message and offline
    ``offline_after_s`` after its last — or at the last message's time if that is sooner —
    and offline then online again around a longer silence.  Messages of other schemas, and
    robot messages without a ``robot_id``, are left out."""
    cues: list[Cue] = []
    last: dict[str, float] = {}
    t0: int | None = None
    for r in recorded:
        if r.schema not in ROBOT_KEYS:
            continue
        try:
            rid = json.loads(r.data).get("robot_id")
        except (ValueError, AttributeError):
            continue
        if not isinstance(rid, str):
            continue
        t0 = r.log_time_ns if t0 is None else t0
        at = (r.log_time_ns - t0) / 1e9
        previous = last.get(rid)
        if previous is not None and at - previous > offline_after_s:
            cues.append(Cue(previous + offline_after_s, "offline", rid))
        if previous is None or at - previous > offline_after_s:
            cues.append(Cue(at, "online", rid))
        cues.append(Cue(at, "put", rid, r.schema, r.data))
        last[rid] = at
    end = max(last.values(), default=0.0)
    cues += [Cue(min(t + offline_after_s, end), "offline", rid) for rid, t in last.items()]
    # Stable: at one time, in the order written (an offline cue at the end comes after the
    # puts of its time).
    return sorted(cues, key=lambda c: c.at)


# --- I/O: MCAP files ---------------------------------------------------------------------------


class McapSink:
    """An MCAP file being written: a channel per key, a schema per message schema."""

    def __init__(self, out: IO[bytes], fleet: str) -> None:
        from mcap.writer import Writer

        self._writer = Writer(out)
        self._writer.start(profile=MCAP_PROFILE, library=MCAP_LIBRARY)
        self._writer.add_metadata("voa", {"fleet": fleet})
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._sequence: Counter[int] = Counter()
        self.written = 0

    @property
    def channels(self) -> int:
        return len(self._channels)

    def write(self, topic: str, schema: str, data: bytes, log_ns: int, publish_ns: int) -> None:
        sid = self._schemas.get(schema)
        if sid is None:
            sid = self._writer.register_schema(schema, "jsonschema", json_schema(schema))
            self._schemas[schema] = sid
        cid = self._channels.get(topic)
        if cid is None:
            cid = self._writer.register_channel(topic, "json", sid)
            self._channels[topic] = cid
        self._writer.add_message(
            cid, log_ns, data, publish_ns, sequence=self._sequence[cid] & 0xFFFFFFFF
        )
        self._sequence[cid] += 1
        self.written += 1

    def finish(self) -> None:
        """The summary and indexes: the file is complete."""
        self._writer.finish()


def read_recording(path: str | Path) -> Iterator[Recorded]:
    """The messages of an MCAP file in log-time order."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=True):
            name = schema.name if schema is not None else ""
            yield Recorded(message.log_time, channel.topic, name, message.data)


# --- I/O: voa record ---------------------------------------------------------------------------


class RecordSettings(BusOptions):
    """``voa record``'s configuration: options over ``VOA_*`` variables over defaults."""

    out: Annotated[str | None, Metavar("FILE.mcap")] = Field(
        None, description="the MCAP file to write; required"
    )
    duration: Annotated[float | None, Field(gt=0, allow_inf_nan=False), Metavar("SECONDS")] = Field(
        None, description="stop after this many seconds; without it, at SIGINT or SIGTERM"
    )

    @model_validator(mode="after")
    def _out_given(self) -> RecordSettings:
        if not self.out:
            raise ValueError("--out FILE.mcap (VOA_OUT) is required")
        return self


def add_record_arguments(parser: argparse.ArgumentParser) -> None:
    add_options(parser, RecordSettings)


@dataclass
class _Sample:
    received_ns: int
    key: str
    encoding: str
    payload: bytes


class BusRecorder:
    """Samples off the bus (zenoh's threads: only queued) into an MCAP file (one thread)."""

    def __init__(self, sink: McapSink, keys: Keys) -> None:
        self.sink = sink
        self.alive_prefix = f"{keys.fleet}/alive/"
        self.skipped: Counter[str] = Counter()
        self._queue: queue.SimpleQueue[_Sample] = queue.SimpleQueue()

    def on_sample(self, sample: Any) -> None:
        import zenoh

        if sample.kind != zenoh.SampleKind.PUT:
            return
        self._queue.put(
            _Sample(
                time.time_ns(),
                str(sample.key_expr),
                str(sample.encoding),
                sample.payload.to_bytes(),
            )
        )

    def on_reply(self, reply: Any) -> None:
        if reply.ok is not None:
            self.on_sample(reply.ok)

    def drain(self, timeout: float) -> None:
        """Write what is queued, waiting up to ``timeout`` s for the first sample."""
        try:
            item = self._queue.get(timeout=timeout) if timeout > 0 else self._queue.get_nowait()
        except queue.Empty:
            return
        while True:
            self._write(item)
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                return

    def _write(self, s: _Sample) -> None:
        if s.key.startswith(self.alive_prefix):
            return
        schema = schema_of(s.encoding, s.payload)
        model = SCHEMAS.get(schema or "")
        if schema is None or model is None:
            self.skipped["unknown_schema"] += 1
            return
        try:
            msg = decode(s.payload, model)
        except ProtocolError as exc:
            self.skipped[exc.reason] += 1
            return
        self.sink.write(
            s.key, schema, s.payload, s.received_ns, publish_time_ns(msg, s.received_ns)
        )

    def counts(self) -> str:
        skipped = sum(self.skipped.values())
        reasons = ", ".join(f"{k} {v}" for k, v in sorted(self.skipped.items()))
        return (
            f"{self.sink.written} messages on {self.sink.channels} channels, "
            f"{skipped} skipped" + (f" ({reasons})" if reasons else "")
        )


def _stop_on_signals(stop: threading.Event) -> None:
    def on_signal(signum: int, _frame: Any) -> None:
        log.info("signal %s: stopping", signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)


def _logging() -> None:
    logging.basicConfig(
        level=logging.INFO, stream=sys.stderr, format="%(asctime)s %(name)s %(message)s"
    )


def run_record(args: argparse.Namespace) -> int:
    from robots.wire.bus import open_session
    from robots.wire.security import OBSERVER

    _logging()
    try:
        config = load(RecordSettings, args)
        settings = config.bus(identity=OBSERVER)
    except ConfigError as exc:
        print(f"voa: error: {exc}", file=sys.stderr)
        return 2
    assert config.out is not None  # the validator's
    import zenoh

    stop = threading.Event()
    _stop_on_signals(stop)
    started = time.monotonic()
    deadline = None if config.duration is None else started + config.duration
    try:
        out = open(config.out, "wb")
    except OSError as exc:
        print(f"voa: error: --out {config.out}: {exc}", file=sys.stderr)
        return 2
    with out:
        sink = McapSink(out, settings.fleet)
        recorder = BusRecorder(sink, settings.keys)
        try:
            with open_session(settings) as bus:
                bus.subscribe(f"{settings.fleet}/**", recorder.on_sample)
                bus.session.get(
                    settings.keys.all_plans(), recorder.on_reply, timeout=PLAN_QUERY_TIMEOUT_S
                )
                log.info("recording fleet %s to %s", settings.fleet, config.out)
                next_progress = started + PROGRESS_S
                while not stop.is_set():
                    now = time.monotonic()
                    if deadline is not None and now >= deadline:
                        break
                    recorder.drain(min(0.2, max(0.0, (deadline or now + 1) - now)))
                    if now >= next_progress:
                        print(f"record: {recorder.counts()}", file=sys.stderr, flush=True)
                        next_progress += PROGRESS_S
        except zenoh.ZError as exc:  # e.g. no router within connect/timeout_ms
            log.error("bus failure: %s", exc)
            sink.finish()
            return 1
        recorder.drain(0)  # the session is closed: nothing more comes
        sink.finish()
    elapsed = time.monotonic() - started
    print(f"record: done, {recorder.counts()} in {elapsed:.1f} s to {config.out}", file=sys.stderr)
    return 0


# --- I/O: voa replay ---------------------------------------------------------------------------


class ReplaySettings(BusOptions):
    """``voa replay``'s configuration: options over ``VOA_*`` variables over defaults."""

    speed: Annotated[float, Field(gt=0, allow_inf_nan=False), Metavar("X")] = Field(
        1.0, description="replay X times as fast as recorded"
    )
    identity: Annotated[str | None, Metavar("NAME")] = Field(
        None,
        description="with --security: the robot process NAME of voa security init whose "
        "robots the recording holds",
    )


def add_replay_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", metavar="FILE.mcap", help="a recording of voa record")
    add_options(parser, ReplaySettings)


class Replayer:
    """A recording's robots on a bus: their messages, tokens and plan queryables."""

    def __init__(self, bus: Any) -> None:
        self.bus = bus
        self.keys: Keys = bus.keys
        self.put = 0
        self._lock = threading.Lock()
        self._plans: dict[str, bytes] = {}
        self._present: dict[str, tuple[Any, Any]] = {}  # robot → (token, plan queryable)

    def cue(self, c: Cue) -> None:
        from robots.wire.protocol import encoding_of

        if c.action == "online" and c.robot_id not in self._present:
            session = self.bus.session
            token = session.liveliness().declare_token(self.keys.alive_robot(c.robot_id))
            plans = session.declare_queryable(
                self.keys.plan(c.robot_id), self._plan_replier(c.robot_id)
            )
            self._present[c.robot_id] = (token, plans)
            log.info("robot %s online", c.robot_id)
        elif c.action == "offline":
            self._offline(c.robot_id)
        elif c.action == "put":
            if c.schema == "voa.plan/1":
                with self._lock:
                    self._plans[c.robot_id] = c.data
            key = ROBOT_KEYS[c.schema](self.keys, c.robot_id)
            self.bus.session.put(key, c.data, encoding=encoding_of(c.schema))
            self.put += 1

    def _plan_replier(self, rid: str) -> Callable[[Any], None]:
        from robots.wire.protocol import encoding_of

        key = self.keys.plan(rid)

        def reply(query: Any) -> None:
            with self._lock:
                plan = self._plans.get(rid)
            if plan is not None:
                query.reply(key, plan, encoding=encoding_of("voa.plan/1"))

        return reply

    def _offline(self, rid: str) -> None:
        present = self._present.pop(rid, None)
        if present is None:
            return
        token, plans = present
        plans.undeclare()
        token.undeclare()
        log.info("robot %s offline", rid)

    def close(self) -> None:
        for rid in list(self._present):
            self._offline(rid)


def run_replay(args: argparse.Namespace) -> int:
    from robots.wire.bus import ROBOT_LEASE_MS, open_session
    from robots.wire.security import robots_identity

    _logging()
    try:
        config = load(ReplaySettings, args)
        if config.security and not config.identity:
            raise ConfigError("--security needs --identity NAME (the robot process it certifies)")
        identity = robots_identity(config.identity) if config.identity else None
        settings = config.bus(identity=identity, lease_ms=ROBOT_LEASE_MS)
    except (ConfigError, ValueError) as exc:
        print(f"voa: error: {exc}", file=sys.stderr)
        return 2
    try:
        cues = replay_cues(read_recording(args.file))
    except Exception as exc:  # not there, not MCAP, truncated: mcap's errors have no common base
        print(f"voa: error: {args.file}: cannot read the recording ({exc})", file=sys.stderr)
        return 2
    import zenoh

    stop = threading.Event()
    _stop_on_signals(stop)
    total = sum(c.action == "put" for c in cues)
    length = cues[-1].at if cues else 0.0
    log.info(
        "replaying %s: %d messages of %d robots over %.1f s at speed %g",
        args.file,
        total,
        len({c.robot_id for c in cues}),
        length,
        config.speed,
    )
    try:
        with open_session(settings) as bus:
            replayer = Replayer(bus)
            try:
                started = time.monotonic()
                next_progress = started + PROGRESS_S
                for c in cues:
                    due = started + c.at / config.speed
                    while not stop.is_set() and time.monotonic() < due:
                        stop.wait(min(due - time.monotonic(), PROGRESS_S))
                        if time.monotonic() >= next_progress:
                            print(f"replay: {replayer.put} of {total} messages", file=sys.stderr)
                            next_progress += PROGRESS_S
                    if stop.is_set():
                        break
                    replayer.cue(c)
            finally:
                replayer.close()
    except zenoh.ZError as exc:
        log.error("bus failure: %s", exc)
        return 1
    print(f"replay: done, {replayer.put} of {total} messages", file=sys.stderr)
    return 0
