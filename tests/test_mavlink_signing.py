"""MAVLink 2 signing between the dispatcher and ``voa drone-sim`` (issue 14).

With a key the vehicle signs what it sends and drops, without an answer, what is not signed
with its key: an unsigned client, a client with another key and a replayed signed
COMMAND_LONG neither arm nor move it, while a client with the right key (the Pilot, the
dispatcher inside ``voa coordinator``) flies it.  The drops are counted in the vehicle's log.
Without a key nothing changes (the other drone tests run unsigned).  Real processes on
127.0.0.1 where it matters; pymavlink's parser in process for the replay-record rules.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from processes import (
    ROOT,
    Api,
    DroneSim,
    Fleet,
    clean_env,
    coordinator_args,
    free_port,
    operator_token,
    voa,
    wait_for,
)

from drone.client.mapframe import MapFrame
from drone.client.pilot import LinkLost, Pilot, PilotConfig
from drone.frames import Geodetic
from drone.signing import (
    KEY_FILE_NAME,
    SigningKeyError,
    SigningState,
    enable_signing,
    key_from_passphrase,
    read_key_file,
    signing_timestamp,
)

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

if mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":  # imported earlier without MAVLINK20
    mavutil.set_dialect("ardupilotmega")

HOME = Geodetic(-35.363261, 149.165230, 584.0)
PASSPHRASE = "correct horse battery staple"
ARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED
GUIDED = 4


@pytest.fixture
def security(tmp_path: Path) -> Path:
    """A security directory holding the passphrase file."""
    folder = tmp_path / "security"
    folder.mkdir()
    (folder / KEY_FILE_NAME).write_text(PASSPHRASE + "\n")
    return folder


# ----------------------------------------------------------------------- the key


def test_the_key_is_sha256_of_the_passphrase_line(tmp_path: Path) -> None:
    import hashlib

    path = tmp_path / "k"
    path.write_text(f"  {PASSPHRASE}\r\n\n")
    assert read_key_file(path) == hashlib.sha256(PASSPHRASE.encode()).digest()
    assert read_key_file(path) == key_from_passphrase(PASSPHRASE) and len(read_key_file(path)) == 32
    assert key_from_passphrase("other") != key_from_passphrase(PASSPHRASE)
    for text, why in (("", "no passphrase"), ("\n  \n", "no passphrase"), ("a\nb\n", "one line")):
        path.write_text(text)
        with pytest.raises(SigningKeyError, match=why) as refused:
            read_key_file(path)
        assert str(path) in str(refused.value)
    with pytest.raises(SigningKeyError, match="cannot read"):
        read_key_file(tmp_path / "missing")
    assert signing_timestamp(1420070400 + 1.5) == 150_000  # 10 µs units since 2015


def test_drone_sim_and_coordinator_refuse_an_unusable_key_file(tmp_path: Path) -> None:
    def voa_exit(*args: str) -> tuple[int, str]:
        done = subprocess.run(
            [sys.executable, "-m", "coordinator.cli.main", *args],
            cwd=ROOT,
            env=clean_env(),
            capture_output=True,
            text=True,
            timeout=60,
        )
        return done.returncode, done.stderr

    code, err = voa_exit("drone-sim", "--security", str(tmp_path))
    assert code == 2 and f"voa: error: cannot read the MAVLink signing key file {tmp_path}" in err
    empty = tmp_path / "empty.key"
    empty.write_text("\n")
    code, err = voa_exit("coordinator", "--mavlink-signing-key", str(empty), "--db", ":memory:")
    assert code == 2 and "holds no passphrase" in err, err


def test_the_coordinator_takes_the_key_from_its_security_directory_when_there(
    tmp_path: Path, security: Path, no_voa_environment: None, monkeypatch: pytest.MonkeyPatch
) -> None:
    from coordinator.api.process import mavlink_signing_key
    from coordinator.settings import CoordinatorSettings

    key = key_from_passphrase(PASSPHRASE)
    assert mavlink_signing_key(CoordinatorSettings()) is None
    # The directory serves other parts too: without the file the link stays unsigned.
    assert mavlink_signing_key(CoordinatorSettings(security=str(tmp_path))) is None
    assert mavlink_signing_key(CoordinatorSettings(security=str(security))) == key
    other = tmp_path / "other.key"
    other.write_text("another passphrase\n")
    explicit = CoordinatorSettings(security=str(security), mavlink_signing_key=str(other))
    assert mavlink_signing_key(explicit) == key_from_passphrase("another passphrase")
    monkeypatch.setenv("VOA_MAVLINK_SIGNING_KEY", str(other))
    assert CoordinatorSettings().mavlink_signing_key == str(other)


# ------------------------------------------------- pymavlink's replay record, in process


class _Wire:
    """A pymavlink ``file`` that keeps what was written."""

    def __init__(self) -> None:
        self.data = b""

    def write(self, data: bytes) -> None:
        self.data += data


class _Conn:
    """Enough of a ``mavfile`` for :func:`enable_signing`: a MAVLink object and setup_signing."""

    def __init__(self, system: int, component: int) -> None:
        self.wire = _Wire()
        self.mav = mavlink.MAVLink(self.wire, system, component)
        self.mav.robust_parsing = True

    def setup_signing(self, key: bytes, **kw: Any) -> None:
        mavutil.mavfile.setup_signing(self, key, **kw)  # type: ignore[arg-type]

    def frame(self, build: Callable[[Any], None]) -> bytes:
        self.wire.data = b""
        build(self.mav)
        return self.wire.data


def _heartbeat(mav: Any) -> None:
    mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)


def _parsed(receiver: _Conn, frame: bytes) -> str:
    msg = receiver.mav.parse_char(frame)
    return "nothing" if msg is None else str(msg.get_type())


def test_refused_packets_leave_the_replay_record_alone_and_are_counted() -> None:
    now = time.time()
    vehicle_state = SigningState(key_from_passphrase(PASSPHRASE))
    vehicle = _Conn(1, 1)
    enable_signing(vehicle, vehicle_state, link_id=0, unix_time=now)
    pilot = _Conn(200, 190)
    enable_signing(pilot, SigningState(key_from_passphrase(PASSPHRASE)), 0, now)
    first = pilot.frame(_heartbeat)
    assert _parsed(vehicle, first) == "HEARTBEAT"
    assert _parsed(vehicle, first) == "BAD_DATA"  # the same frame again: a replay
    # A forger with the pilot's ids and link, a clock a day ahead and the wrong key: pymavlink
    # alone would record that timestamp for the pilot's stream and refuse the pilot after it.
    forger = _Conn(200, 190)
    enable_signing(forger, SigningState(key_from_passphrase("guess")), 0, now + 86400)
    assert _parsed(vehicle, forger.frame(_heartbeat)) == "BAD_DATA"
    assert _parsed(vehicle, pilot.frame(_heartbeat)) == "HEARTBEAT"
    unsigned = _Conn(200, 190)
    assert _parsed(vehicle, unsigned.frame(_heartbeat)) == "BAD_DATA"
    refused = vehicle_state.rejections
    assert (refused.unsigned, refused.bad_signature, refused.replayed) == (1, 1, 1)
    assert refused.describe() == "1 unsigned, 1 bad-signature, 1 replayed messages"
    # A stream first heard more than a minute behind the vehicle's clock is stale.
    late = _Conn(201, 190)
    enable_signing(late, SigningState(key_from_passphrase(PASSPHRASE)), 0, now - 120)
    assert _parsed(vehicle, late.frame(_heartbeat)) == "BAD_DATA"
    assert refused.replayed == 2


# ----------------------------------------------------------- voa drone-sim, for real


@pytest.fixture
def signed_sim(tmp_path: Path, security: Path) -> Iterator[tuple[DroneSim, int, int]]:
    """A signed vehicle with two TCP links (ports returned): one for the client under test,
    one for an observer with the right key."""
    ports = free_port(), free_port()
    sim = DroneSim(
        tmp_path / "sim.log",
        *(f"tcpin:127.0.0.1:{p}" for p in ports),
        time_scale=5,
        args=("--security", str(security)),
    )
    try:
        yield sim, ports[0], ports[1]
    finally:
        sim.stop()


def _client(port: int, key: bytes | None, system: int = 245, trust_all: bool = False) -> Any:
    """A pymavlink client; with ``key`` it signs (and with ``trust_all`` still reads what it
    cannot verify, as an attacker would)."""
    m = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=system)
    if key is not None:
        m.setup_signing(
            key,
            sign_outgoing=True,
            allow_unsigned_callback=(lambda *_: True) if trust_all else None,
        )
    return m


def _recv(m: Any, kind: str, timeout: float, pred: Callable[[Any], bool] = lambda _: True) -> Any:
    deadline = time.monotonic() + timeout
    while (left := deadline - time.monotonic()) > 0:
        msg = m.recv_match(type=kind, blocking=True, timeout=min(left, 0.2))
        if msg is not None and pred(msg):
            return msg
    return None


def _ready(m: Any, timeout: float = 10.0) -> None:
    _command(m, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_SYS_STATUS, 100_000)
    prearm = mavlink.MAV_SYS_STATUS_PREARM_CHECK
    ok = _recv(m, "SYS_STATUS", timeout, lambda s: s.onboard_control_sensors_health & prearm)
    assert ok is not None, "the vehicle never became ready to arm (or ignored the request)"


def _command(m: Any, command: int, *params: float) -> bytes:
    """Send a COMMAND_LONG to the vehicle; the bytes that went on the wire."""
    msg = m.mav.command_long_encode(1, 1, command, 0, *params, *[0.0] * (7 - len(params)))
    m.mav.send(msg)
    return bytes(msg.get_msgbuf())


def _guided(m: Any) -> None:
    """Ask for GUIDED with DO_SET_MODE."""
    _command(m, mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED)


def _ack(m: Any, command: int, timeout: float = 2.0) -> int | None:
    ack = _recv(m, "COMMAND_ACK", timeout, lambda a: a.command == command)
    return None if ack is None else int(ack.result)


def _state(observer: Any) -> tuple[bool, int]:
    """(armed, mode number) from the next HEARTBEAT the observer verifies (those that
    arrived before are read and left behind first)."""
    while observer.recv_match(blocking=False) is not None:
        pass
    hb = _recv(observer, "HEARTBEAT", 3.0, lambda h: h.get_srcSystem() == 1)
    assert hb is not None, "the observer with the right key hears no HEARTBEAT"
    return bool(hb.base_mode & ARMED), int(hb.custom_mode)


def _stop_and_read(sim: DroneSim) -> str:
    assert sim.stop() < 5.0 and sim.proc.returncode == 0
    return sim.log_path.read_text()


@pytest.mark.process
@pytest.mark.timeout(60)
def test_an_unsigned_client_cannot_arm_or_move_the_vehicle(
    signed_sim: tuple[DroneSim, int, int],
) -> None:
    sim, port, observer_port = signed_sim
    key = key_from_passphrase(PASSPHRASE)
    observer = _client(observer_port, key, system=246)
    intruder = _client(port, None)
    try:
        _ready(observer)
        # The vehicle's messages are signed; a client without a key reads them unverified.
        hb = _recv(intruder, "HEARTBEAT", 3.0)
        assert hb is not None and hb.get_signed() is False and intruder.mav.signing.sig_count
        _guided(intruder)
        assert _ack(intruder, mavlink.MAV_CMD_DO_SET_MODE) is None
        intruder.mav.set_mode_send(1, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED)
        _command(intruder, ARM, 1, 2989)  # forced, even
        assert _ack(intruder, ARM) is None  # dropped, no NACK
        intruder.mav.request_data_stream_send(1, 1, mavlink.MAV_DATA_STREAM_POSITION, 10, 1)
        assert _recv(intruder, "GLOBAL_POSITION_INT", 1.5) is None
        assert _state(observer) == (False, 0)  # disarmed, STABILIZE
        # ... while the signed link goes on serving: the observer arms it.
        _guided(observer)
        assert _ack(observer, mavlink.MAV_CMD_DO_SET_MODE) == mavlink.MAV_RESULT_ACCEPTED
        _command(observer, ARM, 1)
        assert _ack(observer, ARM) == mavlink.MAV_RESULT_ACCEPTED
        assert _state(observer)[0]
    finally:
        intruder.close()
        observer.close()
    log = _stop_and_read(sim)
    assert (
        "MAVLink signing on" in log
        and "signing: dropped 4 unsigned, 0 bad-signature, 0 replayed" in log
    )


@pytest.mark.process
@pytest.mark.timeout(60)
def test_a_client_with_another_key_cannot_arm_nor_lock_out_the_right_one(
    signed_sim: tuple[DroneSim, int, int],
) -> None:
    sim, port, observer_port = signed_sim
    observer = _client(observer_port, key_from_passphrase(PASSPHRASE), system=200)
    # Another key, and the observer's own ids with a clock a day ahead: were refused packets
    # recorded, the observer's next ones would be taken for replays.
    intruder = _client(port, key_from_passphrase("a guess"), system=200, trust_all=True)
    intruder.mav.srcComponent = observer.mav.srcComponent
    intruder.mav.signing.link_id = observer.mav.signing.link_id
    intruder.mav.signing.timestamp = signing_timestamp(time.time() + 86400)
    try:
        _ready(observer)
        assert _recv(intruder, "HEARTBEAT", 3.0) is not None  # it hears the vehicle
        _guided(intruder)
        _command(intruder, ARM, 1, 2989)
        assert _ack(intruder, ARM) is None
        assert _ack(intruder, mavlink.MAV_CMD_DO_SET_MODE, 0.5) is None
        assert _state(observer) == (False, 0)
        _guided(observer)
        assert _ack(observer, mavlink.MAV_CMD_DO_SET_MODE) == mavlink.MAV_RESULT_ACCEPTED
        _command(observer, ARM, 1)
        assert _ack(observer, ARM) == mavlink.MAV_RESULT_ACCEPTED
    finally:
        intruder.close()
        observer.close()
    log = _stop_and_read(sim)
    assert "signing: dropped 0 unsigned, 2 bad-signature, 0 replayed messages" in log, log


@pytest.mark.process
@pytest.mark.timeout(60)
def test_a_replayed_signed_command_is_not_executed_again(
    signed_sim: tuple[DroneSim, int, int],
) -> None:
    sim, port, observer_port = signed_sim
    key = key_from_passphrase(PASSPHRASE)
    observer = _client(observer_port, key, system=246)
    pilot = _client(port, key, system=200)
    try:
        _ready(pilot)
        _guided(pilot)
        assert _ack(pilot, mavlink.MAV_CMD_DO_SET_MODE) == mavlink.MAV_RESULT_ACCEPTED
        captured = _command(pilot, ARM, 1)  # what an eavesdropper on the link records
        assert _ack(pilot, ARM) == mavlink.MAV_RESULT_ACCEPTED
        _command(pilot, ARM, 0)
        assert _ack(pilot, ARM) == mavlink.MAV_RESULT_ACCEPTED
        assert _state(observer) == (False, GUIDED)
    finally:
        pilot.close()
    time.sleep(0.3)  # the vehicle lets the next client in on the pilot's port
    try:
        # Played back on the pilot's own port by a plain TCP client ...
        with socket.create_connection(("127.0.0.1", port), timeout=2) as raw:
            raw.sendall(captured)
            time.sleep(0.5)
        assert _state(observer) == (False, GUIDED)
        # ... and on the other link: the links share one replay record, as ArduPilot's do.
        observer.write(captured)
        assert _ack(observer, ARM, 1.0) is None
        assert _state(observer) == (False, GUIDED)
    finally:
        observer.close()
    log = _stop_and_read(sim)
    assert "signing: dropped 0 unsigned, 0 bad-signature, 2 replayed messages" in log, log
    assert log.count("COMPONENT_ARM_DISARM from 200/") == 2  # the arm and the disarm only


@pytest.mark.process
@pytest.mark.timeout(60)
def test_the_pilot_flies_a_signed_vehicle_and_names_a_key_mismatch(
    tmp_path: Path, security: Path
) -> None:
    key = read_key_file(security / KEY_FILE_NAME)
    port = free_port()
    sim = DroneSim(
        tmp_path / "signed.log",
        f"tcpin:127.0.0.1:{port}",
        time_scale=10,
        args=("--signing-key", str(security / KEY_FILE_NAME)),
    )
    try:
        config = PilotConfig(f"tcp:127.0.0.1:{port}", MapFrame(HOME), signing_key=key)
        with Pilot(config) as pilot:
            pilot.wait_ready(10.0)
            pilot.set_mode("GUIDED")
            pilot.arm()
            pilot.takeoff(10.0, timeout=15.0)
            pilot.goto(20.0, 15.0, 10.0)
            pilot.wait_arrival(20.0, 15.0, tol=1.0, timeout=15.0)
            pilot.rtl()
            assert pilot.mode == "RTL" and pilot.link_ok
        wrong = PilotConfig(
            f"tcp:127.0.0.1:{port}",
            MapFrame(HOME),
            signing_key=key_from_passphrase("not it"),
            connect_timeout_s=1.5,
        )
        with pytest.raises(LinkLost, match=r"no vehicle HEARTBEAT.*bad-signature.*same key"):
            Pilot(wrong)
    finally:
        sim.stop()
    log = (tmp_path / "signed.log").read_text()
    assert "MAV_CMD_NAV_TAKEOFF from 200/190 → ACCEPTED" in log and "mode RTL" in log
    unsigned_port = free_port()
    plain = DroneSim(tmp_path / "plain.log", f"tcpin:127.0.0.1:{unsigned_port}", time_scale=10)
    try:
        config = PilotConfig(
            f"tcp:127.0.0.1:{unsigned_port}", MapFrame(HOME), signing_key=key, connect_timeout_s=1.5
        )
        with pytest.raises(LinkLost, match=r"dropped [1-9][0-9]* unsigned"):
            Pilot(config)
    finally:
        plain.stop()


def _scenario(tmp: Path) -> Path:
    """One robot on a straight 80 m path 30 m north of the drone's home."""
    path = tmp / "scenario.json"
    robot = {"id": "r1", "waypoints": [[10.0, 30.0], [90.0, 30.0]], "noise": {"delta_sigma": 0.2}}
    path.write_text(json.dumps({"map": "paper:0", "robots": [robot]}))
    return path


@pytest.mark.process
@pytest.mark.timeout(240)  # ~50 s on a quiet machine, 110 s measured with a load of 11
def test_the_dispatcher_flies_a_decision_to_completed_over_a_signed_link(
    tmp_path: Path, security: Path
) -> None:
    fleet = Fleet(tmp_path, "test/signed")
    port = free_port()
    time_scale = "2"
    sim = DroneSim(
        tmp_path / "drone.log",
        f"tcpin:127.0.0.1:{port}",
        time_scale=float(time_scale),
        args=("--security", str(security)),
    )
    try:
        env = {
            "VOA_KINDS": "relocation",
            "VOA_MAVLINK": f"tcp:127.0.0.1:{port}",
            # Not VOA_SECURITY: for the coordinator that directory also secures the bus
            # (mTLS certificates), which this test does not set up.
            "VOA_MAVLINK_SIGNING_KEY": str(security / KEY_FILE_NAME),
        }
        db, api_port = tmp_path / "voa.db", free_port()
        api = Api(f"http://127.0.0.1:{api_port}", operator_token(db))
        coordinator = voa(
            *coordinator_args(fleet.endpoint, fleet.fleet, api_port, db),
            log=tmp_path / "coordinator.log",
            env={"VOA_DEBOUNCE_S": "0.05"} | env,
        )
        with fleet.router(), coordinator:
            # Generous: a loaded 2-core machine takes ten seconds and more to start it.
            wait_for(lambda: api.get("/health", timeout=1).json()["ok"], 60, "health")
            wait_for(lambda: api.get("/drone", timeout=1).json()["link"], 15, "the drone link")
            robot = voa(
                "robot",
                *("--scenario", str(_scenario(tmp_path)), "--time-scale", time_scale),
                *("--connect", fleet.endpoint, "--fleet", fleet.fleet),
                log=tmp_path / "robot.log",
            )
            with robot:

                def completed() -> list[dict[str, Any]]:
                    items = api.get("/decisions", params={"limit": 100}).json()["items"]
                    return [d for d in items if d["status"] == "completed"]

                done = wait_for(completed, 150, "a decision flown to completed")
        statuses = [h["status"] for h in done[0]["history"]]
        assert statuses[:3] == ["proposed", "dispatched", "en_route"], statuses
        assert statuses[-2:] == ["assisting", "completed"], statuses
    finally:
        sim.stop()
    coordinator_log = (tmp_path / "coordinator.log").read_text()
    assert "1 drone link(s), MAVLink 2 signed" in coordinator_log
    drone_log = (tmp_path / "drone.log").read_text()
    assert "MAV_CMD_NAV_TAKEOFF from 200/190 → ACCEPTED" in drone_log
    # Every message the dispatcher sent was taken: nothing unsigned or badly signed.
    assert "signing: dropped 0 unsigned, 0 bad-signature, 0 replayed messages" in drone_log
