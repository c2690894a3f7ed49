"""Recordings: ``voa record`` writes the fleet's bus to MCAP (a channel per key, a schema per
message schema, JSON), ``voa replay`` plays a recording's robots back, and a fresh
coordinator fed the replay makes the decisions the recorded one made; the coordinator's drone
telemetry (``<fleet>/drones/<id>``, ``voa.drone/1``) on the bus.

The pure parts run in process; the rest as real processes on 127.0.0.1, every wait bounded.
"""

from __future__ import annotations

import io
import json
import signal
import threading
import time
import types
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader
from processes import Api, Fleet, voa, wait_for

from coordinator.cli.record import (
    OFFLINE_AFTER_S,
    Cue,
    McapSink,
    Recorded,
    publish_time_ns,
    read_recording,
    replay_cues,
    schema_of,
)
from coordinator.service.event_feed import DroneTelemetry, drone_message
from coordinator.settings import CoordinatorSettings
from robots.wire.protocol import (
    SCHEMAS,
    BeliefMsg,
    DroneMsg,
    Keys,
    PlanMsg,
    decode,
    encode,
    encoding_of,
)

PLAN = PlanMsg(
    robot_id="r1",
    plan_id="p1",
    waypoints=[(0.0, 0.0), (4.0, 0.0)],
    noise={"q": ((0.1, 0), (0, 0.1))},
)


def belief(rid: str, seq: int, stamp: float) -> BeliefMsg:
    return BeliefMsg(
        robot_id=rid,
        plan_id="p1",
        seq=seq,
        stamp=stamp,
        step=seq,
        mean=(float(seq), 0.0),
        cov=((0.1, 0.0), (0.0, 0.1)),
    )


def at(t: float, msg: Any, topic: str = "") -> Recorded:
    return Recorded(round(1e9 * (1000.0 + t)), topic, msg.schema_, encode(msg))


#: A status document as the dispatcher gives it (``GET /drones/{id}`` before availability).
DRONE_DOC = {
    "id": "d1",
    "url": "tcp:127.0.0.1:5760",
    "link": True,
    "mode": "GUIDED",
    "armed": True,
    "position": {"x": 3.0, "y": 4.0, "alt": 10.0},
    "battery_pct": 87.0,
    "link_error": None,
    "job": {
        "decision_id": "d-1",
        "robot_id": "r1",
        "kind": "relocation",
        "step": 9,
        "phase": "en_route",
    },
    "home": {"x": 0.0, "y": 0.0},
    "charging": False,
    "available_in_s": None,
}


# --- in process ---------------------------------------------------------------------------------


def test_schema_from_the_encoding_or_else_the_payload() -> None:
    b = encode(belief("r1", 0, 0.0))
    assert schema_of("application/json;voa.belief/1", b"{}") == "voa.belief/1"
    assert schema_of("zenoh/bytes", b) == "voa.belief/1"
    assert schema_of("zenoh/bytes", b"not json") is None
    assert schema_of("application/json", b"[1]") is None


def test_publish_time_is_the_message_stamp_else_the_receive_time() -> None:
    assert publish_time_ns(belief("r1", 0, 2.5), 7) == 2_500_000_000
    assert publish_time_ns(PLAN, 7) == 7


def test_replay_cues_bring_robots_online_at_their_first_message_and_offline_after_the_last() -> (
    None
):
    recorded = [
        at(0.0, PLAN),
        at(0.1, belief("r1", 0, 0.0)),
        at(0.2, DroneMsg(id="d1", link=True, stamp=1.0)),  # not the robots' side: left out
        at(0.5, belief("r2", 0, 0.0)),
        at(0.6, belief("r1", 1, 1.0)),
        at(3.0, belief("r1", 2, 2.0)),  # r1 silent for 2.4 s: offline, then back
        at(3.2, belief("r2", 1, 1.0)),  # r2 silent for 2.7 s as well
        at(3.3, belief("r2", 2, 2.0)),
    ]
    cues = replay_cues(recorded, offline_after_s=1.0)
    assert [(round(c.at, 6), c.action, c.robot_id, c.schema) for c in cues] == [
        (0.0, "online", "r1", ""),
        (0.0, "put", "r1", "voa.plan/1"),
        (0.1, "put", "r1", "voa.belief/1"),
        (0.5, "online", "r2", ""),
        (0.5, "put", "r2", "voa.belief/1"),
        (0.6, "put", "r1", "voa.belief/1"),
        (1.5, "offline", "r2", ""),  # a second after its last message
        (1.6, "offline", "r1", ""),
        (3.0, "online", "r1", ""),  # back
        (3.0, "put", "r1", "voa.belief/1"),
        (3.2, "online", "r2", ""),
        (3.2, "put", "r2", "voa.belief/1"),
        (3.3, "put", "r2", "voa.belief/1"),
        (3.3, "offline", "r1", ""),  # at the recording's end: sooner than 3.0 + 1
        (3.3, "offline", "r2", ""),
    ]
    assert cues[1].data == encode(PLAN)
    assert replay_cues([]) == []
    assert OFFLINE_AFTER_S == 1.0  # the default: 5 of voa robot's belief heartbeats
    assert replay_cues([at(0.0, PLAN)]) == [
        Cue(0.0, "online", "r1"),
        Cue(0.0, "put", "r1", "voa.plan/1", encode(PLAN)),
        Cue(0.0, "offline", "r1"),
    ]


def test_an_mcap_file_has_a_channel_per_key_and_a_json_schema_per_message_schema() -> None:
    keys = Keys("test/mcap")
    out = io.BytesIO()
    sink = McapSink(out, keys.fleet)
    msgs = [(keys.plan("r1"), PLAN), (keys.belief("r1"), belief("r1", 0, 1.5))]
    msgs += [(keys.belief("r2"), belief("r2", 0, 0.5)), (keys.belief("r1"), belief("r1", 1, 2.5))]
    for i, (key, msg) in enumerate(msgs):
        sink.write(key, msg.schema_, encode(msg), 10 + i, publish_time_ns(msg, 10 + i))
    sink.finish()
    assert (sink.written, sink.channels) == (4, 3)
    reader = make_reader(io.BytesIO(out.getvalue()))
    summary = reader.get_summary()
    assert summary is not None and summary.statistics is not None
    assert summary.statistics.message_count == 4
    assert {s.name for s in summary.schemas.values()} == {"voa.plan/1", "voa.belief/1"}
    for s in summary.schemas.values():
        assert s.encoding == "jsonschema"
        assert json.loads(s.data) == SCHEMAS[s.name].model_json_schema()
    assert sorted(c.topic for c in summary.channels.values()) == sorted(
        [keys.plan("r1"), keys.belief("r1"), keys.belief("r2")]
    )
    assert {c.message_encoding for c in summary.channels.values()} == {"json"}
    got = [(c.topic, m.log_time, m.publish_time, m.sequence) for _s, c, m in reader.iter_messages()]
    assert got == [
        (keys.plan("r1"), 10, 10, 0),
        (keys.belief("r1"), 11, 1_500_000_000, 0),
        (keys.belief("r2"), 12, 500_000_000, 0),
        (keys.belief("r1"), 13, 2_500_000_000, 1),
    ]
    metadata = list(reader.iter_metadata())
    assert [(m.name, m.metadata) for m in metadata] == [("voa", {"fleet": "test/mcap"})]


def test_a_drone_status_as_the_bus_message() -> None:
    msg = drone_message(dict(DRONE_DOC), 1767225600.0)
    again = decode(encode(msg), DroneMsg)
    assert again == msg and encoding_of(msg) == "application/json;voa.drone/1"
    doc = json.loads(encode(msg))
    assert set(doc) == {
        "schema", "id", "link", "mode", "armed", "position", "battery_pct", "job", "home",
        "charging", "stamp",
    }  # fmt: skip
    assert doc["position"] == {"x": 3.0, "y": 4.0, "alt": 10.0} and doc["job"]["step"] == 9
    # Without a link: what the vehicle has not reported is null.
    bare = drone_message({"id": "d2", "link": False, "mode": None, "position": None}, 1.0)
    assert (bare.link, bare.position, bare.home, bare.charging) == (False, None, None, None)
    assert Keys("f").drone("d1") == "f/drones/d1" and Keys("f").all_drones() == "f/drones/*"


def test_the_drone_message_of_docs_protocol_md_is_valid() -> None:
    text = (Path(__file__).resolve().parents[1] / "docs" / "protocol.md").read_text()
    example = text.split("### `voa.drone/1`", 1)[1].split("```json", 1)[1].split("```", 1)[0]
    msg = decode(example.strip(), DroneMsg)
    assert msg.id == "d1" and msg.job is not None and msg.job.phase == "en_route"


# --- processes ---------------------------------------------------------------------------------

#: The fleet recorded: its robots' best assists lie between steps 16 and 36 of 71–78-step
#: plans, so the one helper is given to several of them in turn (five decisions, three
#: robots, when this was written) before the missions end, about 16 s after they start at 5×.
ROBOTS = ("--robots", "3", "--seed", "2", "--map", "paper:1", "--time-scale", "5")
COORDINATOR_ENV = {"VOA_MAP": "paper:1"}
RECORD_S = 22.0


def decided(api: Api) -> list[tuple[str, str, int, str]]:
    """The decisions a coordinator made, oldest first, as (robot, kind, step, plan id)."""
    page = api.get("/decisions", params={"limit": 1000, "full": True}).json()
    items = sorted(page["items"], key=lambda d: d["created_at"])
    return [(d["robot_id"], d["kind"], d["step"], d["record"]["plan_id"]) for d in items]


def wait_log(path: Path, text: str, timeout: float) -> None:
    wait_for(lambda: path.exists() and text in path.read_text(), timeout, f"{text!r} in {path}")


@pytest.mark.process
@pytest.mark.timeout(300)
def test_a_replayed_recording_makes_a_fresh_coordinator_decide_as_the_recorded_one(
    tmp_path: Path,
) -> None:
    out = tmp_path / "fleet.mcap"
    first = Fleet(tmp_path / "recorded", "test/rec")
    first.tmp.mkdir()
    log = first.tmp / "record.log"
    with first.router(), first.coordinator(first.tmp / "voa.db", **COORDINATOR_ENV) as (_c, api):
        args = ("--connect", first.endpoint, "--fleet", first.fleet)
        with voa("record", *args, "--out", str(out), "--duration", str(RECORD_S), log=log) as rec:
            wait_log(log, "recording fleet", 20)
            with voa("robot", *args, *ROBOTS, log=first.tmp / "robot.log"):
                assert rec.wait(timeout=RECORD_S + 30) == 0
        made = decided(api)
    assert "record: done" in log.read_text() and "0 skipped" in log.read_text()

    # The file: a channel per key with its schema's name, every message one of our models.
    keys = first.keys
    with out.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        channels = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        for rid in ("r1", "r2", "r3"):
            assert channels[keys.plan(rid)] == "voa.plan/1"
            assert channels[keys.belief(rid)] == "voa.belief/1"
            assert channels[keys.truth(rid)] == "voa.truth/1"
        assert channels[keys.decisions] == "voa.decision/1"
        assert not any("/alive/" in topic for topic in channels)
        count = 0
        for schema, channel, message in reader.iter_messages():
            assert schema is not None and channel.message_encoding == "json"
            msg = decode(message.data, SCHEMAS[schema.name])
            stamp = getattr(msg, "stamp", None)
            expected = message.log_time if stamp is None else round(stamp * 1e9)
            assert message.publish_time == expected
            count += 1
        assert summary.statistics is not None and summary.statistics.message_count == count
    recorded: dict[str, tuple[str, str, int, str]] = {}
    for r in read_recording(out):
        if r.topic == keys.decisions:
            d = json.loads(r.data)
            recorded.setdefault(
                d["id"], (d["robot_id"], d["kind"], d["step"], d["record"]["plan_id"])
            )
    sequence = list(recorded.values())
    assert sequence, "the recorded coordinator decided nothing"
    assert sequence == made

    # A fresh router and coordinator (new store, another fleet prefix), fed the replay.
    second = Fleet(tmp_path / "replayed", "test/replayed")
    second.tmp.mkdir()
    with second.router(), second.coordinator(second.tmp / "voa.db", **COORDINATOR_ENV) as (_, api):
        rlog = second.tmp / "replay.log"
        args = ("--connect", second.endpoint, "--fleet", second.fleet, "--speed", "1")
        with voa("replay", str(out), *args, log=rlog) as rep:
            assert rep.wait(timeout=RECORD_S + 30) == 0
        assert "replay: done" in rlog.read_text()
        wait_for(lambda: api.get("/health").json()["robots_online"] == 0, 5, "robots offline")
        again = decided(api)
    assert again == sequence, f"recorded {sequence}, replayed {again}"


@pytest.mark.process
@pytest.mark.timeout(120)
def test_the_recorder_stops_at_sigterm_with_a_whole_file_and_counts_what_it_skipped(
    tmp_path: Path,
) -> None:
    fleet = Fleet(tmp_path, "test/rec-stop")
    out = tmp_path / "stop.mcap"
    log = tmp_path / "record.log"
    args = ("--connect", fleet.endpoint, "--fleet", fleet.fleet, "--out", str(out))
    plan = encode(PLAN)
    with fleet.router(), fleet.session() as bus:
        # A robot up before the recorder: its plan comes from the plan queryable.
        bus.queryable(fleet.keys.plan("r1"), lambda q: q.reply(fleet.keys.plan("r1"), plan))
        with voa("record", *args, log=log) as rec:
            wait_log(log, "recording fleet", 20)
            time.sleep(0.5)  # its subscription reaches the router
            b = belief("r1", 0, 1.0)
            bus.session.put(fleet.keys.belief("r1"), encode(b), encoding=encoding_of(b))
            bus.session.put(fleet.keys.belief("r2"), b"{not json")  # no schema at all
            bus.session.put(fleet.keys.decisions, b'{"schema": "voa.decision/1"}')  # invalid
            bus.session.put(f"{fleet.fleet}/other", b'{"schema": "x.unknown/9"}')
            time.sleep(1.0)
            rec.send_signal(signal.SIGTERM)
            assert rec.wait(timeout=10) == 0
    text = log.read_text()
    assert "record: done, 2 messages on 2 channels, 3 skipped (invalid 1, unknown_schema 2)" in text
    got = list(read_recording(out))
    assert [(r.topic, r.schema, r.data) for r in got] == [
        (fleet.keys.plan("r1"), "voa.plan/1", plan),
        (fleet.keys.belief("r1"), "voa.belief/1", encode(b)),
    ]
    with out.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    assert summary.statistics.message_count == 2


@pytest.mark.process
@pytest.mark.timeout(60)
def test_the_coordinator_puts_each_drones_status_on_the_bus_only_with_a_drone(
    tmp_path: Path,
) -> None:
    fleet = Fleet(tmp_path, "test/drone-telemetry")
    heard: list[tuple[str, str, bytes]] = []
    lock = threading.Lock()

    def on_sample(sample: Any) -> None:
        with lock:
            heard.append((str(sample.key_expr), str(sample.encoding), sample.payload.to_bytes()))

    flies = [False]
    docs = [dict(DRONE_DOC), dict(DRONE_DOC, id="d2", job=None, mode="LOITER")]
    shared: Any = types.SimpleNamespace(
        settings=CoordinatorSettings(connect=[fleet.endpoint], fleet=fleet.fleet),
        dispatcher=types.SimpleNamespace(has_drone=True, statuses=lambda: [dict(d) for d in docs]),
        flies_a_drone=lambda: flies[0],
        helpers=lambda: [],
        clock=time.time,
        standby=False,
    )
    telemetry = DroneTelemetry(shared)
    with fleet.router(), fleet.session() as bus, fleet.session() as service_bus:
        bus.subscribe(fleet.keys.all_drones(), on_sample)
        try:
            telemetry.publish()  # before the service's session is open: nothing sent
            assert telemetry.sent == 0 and not telemetry.has_session
            telemetry.bus = service_bus  # what the service does once its session is open
            telemetry.publish()  # no drone attached: nothing sent
            assert telemetry.sent == 0
            flies[0] = shared.standby = True
            telemetry.publish()  # a standby: the active coordinator flies (and reports) them
            assert telemetry.sent == 0
            shared.standby = False

            def heard_six() -> bool:
                # Published again at each poll, as the ticker does at 2 Hz: a put made before
                # the subscription reached the router is not delivered.
                telemetry.publish()
                with lock:
                    return len(heard) >= 6

            wait_for(heard_six, 10, "six drone messages")
        finally:
            telemetry.close()
    with lock:
        by_key = {key: (encoding, decode(payload, DroneMsg)) for key, encoding, payload in heard}
    assert set(by_key) == {fleet.keys.drone("d1"), fleet.keys.drone("d2")}
    for encoding, _msg in by_key.values():
        assert encoding == "application/json;voa.drone/1"
    assert by_key[fleet.keys.drone("d1")][1].job is not None
    assert by_key[fleet.keys.drone("d2")][1].mode == "LOITER"
