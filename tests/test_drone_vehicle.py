"""The SITL-style drone (drone/*): the pure vehicle model, then ``voa drone-sim`` as a real
process flown over TCP and UDP with pymavlink, the way a ground station or the dispatcher
would (spec/mavlink-vehicle.md is the contract)."""

from __future__ import annotations

import argparse
import math
import os
import socket
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from processes import DroneSim, free_port
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from drone.frames import Geodetic, geodetic_to_ned, ned_to_geodetic
from drone.vehicle.copter import (
    ACCEPTED,
    DENIED,
    FAILED,
    UNSUPPORTED,
    Command,
    Mode,
    Phase,
    StatusText,
    Vehicle,
    WaypointReached,
)
from drone.vehicle.params import Params
from drone.vehicle.sim import Settings, add_arguments
from drone.vehicle.streams import StreamSchedule
from robots.wire.config import ConfigError, load

HOME = Geodetic(-35.363261, 149.165230, 584.0)
PREARM = mavlink.MAV_SYS_STATUS_PREARM_CHECK
ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED


def _mavutil() -> Any:
    """pymavlink's mavutil, speaking MAVLink 2 like the vehicle."""
    os.environ.setdefault("MAVLINK20", "1")  # before mavutil picks its protocol version
    from pymavlink import mavutil

    return mavutil


# ---------------------------------------------------------------- the pure model


def _texts(events: Any) -> list[str]:
    return [e.text for e in events if isinstance(e, StatusText)]


def _ready_vehicle(**params: float) -> Vehicle:
    v = Vehicle(HOME, params=params)
    v.step(2.5)
    assert v.ready and v.home_set
    return v


def _flying(alt: float = 10.0, **params: float) -> Vehicle:
    v = _ready_vehicle(**params)
    assert v.set_mode(Mode.GUIDED).result == ACCEPTED
    assert v.arm().result == ACCEPTED
    assert v.takeoff(alt).result == ACCEPTED
    _run_until(v, lambda: v.phase is Phase.HOLD, 30.0)
    return v


def _run_until(v: Vehicle, done: Callable[[], bool], limit_s: float, dt: float = 0.05) -> list:
    events: list = []
    t = 0.0
    while not done():
        assert t < limit_s, f"not done after {limit_s} s: phase {v.phase}, pos {v.pos}"
        events += v.step(dt)
        t += dt
    return events


def test_geodetic_round_trip_and_scale() -> None:
    for ned in ([0.0, 0.0, 0.0], [50.0, 0.0, -10.0], [-1234.5, 987.6, 3.0], [5e3, -5e3, -120]):
        back = geodetic_to_ned(ned_to_geodetic(ned, HOME), HOME)
        np.testing.assert_allclose(back, ned, atol=1e-6)
    # 1e-5 degree of latitude is ~1.113 m everywhere; of longitude, that times cos(lat).
    north = geodetic_to_ned(Geodetic(HOME.lat_deg + 1e-5, HOME.lon_deg, HOME.alt_m), HOME)
    east = geodetic_to_ned(Geodetic(HOME.lat_deg, HOME.lon_deg + 1e-5, HOME.alt_m + 2), HOME)
    assert north[0] == pytest.approx(1.1132, abs=1e-3) and north[1] == 0.0
    assert east[1] == pytest.approx(1.1132 * math.cos(math.radians(HOME.lat_deg)), abs=1e-3)
    assert east[2] == pytest.approx(-2.0)
    # Across the antimeridian a short hop stays short.
    w, e = Geodetic(0.0, 179.99999, 0.0), Geodetic(0.0, -179.99999, 0.0)
    assert geodetic_to_ned(e, w)[1] == pytest.approx(2.2264, abs=1e-3)


def test_mode_table_matches_pymavlink_and_heartbeat_flags() -> None:
    for mode in Mode:
        assert _mavutil().mode_mapping_acm[mode.value] == mode.name
    v = _ready_vehicle()
    assert v.mode is Mode.STABILIZE and v.base_mode == 81
    assert v.system_status == mavlink.MAV_STATE_STANDBY
    v.set_mode(Mode.GUIDED)
    v.arm()
    assert v.base_mode == 217  # armed GUIDED
    assert v.set_mode(1).result == FAILED  # ACRO is not in the mock
    assert _texts(v.set_mode(42).events) == ["No such mode 42"]


def test_arming_refused_before_ready_then_accepted() -> None:
    v = Vehicle(HOME)
    out = v.arm()
    assert out.result == FAILED
    assert _texts(out.events) and all(t.startswith("Arm: ") for t in _texts(out.events))
    assert v.prearm_failure() is not None
    guided = v.set_mode(Mode.GUIDED)
    assert guided.result == FAILED and "requires position" in _texts(guided.events)[0]
    assert "EKF3 IMU0 is using GPS" in _texts(v.step(2.5))
    assert v.prearm_failure() is None
    out = v.arm()
    assert out.result == ACCEPTED and _texts(out.events) == ["Arming motors"]
    assert v.arm().result == ACCEPTED  # already armed


def test_modes_that_cannot_arm_and_forced_arming() -> None:
    v = _ready_vehicle()
    for mode in (Mode.RTL, Mode.LAND, Mode.BRAKE):
        assert v.set_mode(mode).result == ACCEPTED
        assert _texts(v.arm().events) == ["Arm: Mode not armable"]
    booting = Vehicle(HOME)
    assert booting.arm(force=True).result == ACCEPTED  # 2989 skips the checks


def test_takeoff_needs_armed_landed_guided_and_a_higher_altitude() -> None:
    v = _ready_vehicle()
    assert v.takeoff(10).result == FAILED  # disarmed
    v.arm()
    assert v.takeoff(10).result == FAILED  # STABILIZE cannot take off by itself
    v.set_mode(Mode.GUIDED)
    assert v.takeoff(-1).result == FAILED  # below the current altitude
    assert v.takeoff(10).result == ACCEPTED
    assert v.takeoff(20).result == FAILED  # already flying
    _run_until(v, lambda: v.phase is Phase.HOLD, 30.0)
    assert v.alt_above_home == pytest.approx(10.0, abs=0.2)


def test_local_frames() -> None:
    v = _flying()
    v.yaw = math.pi / 2  # facing east
    here = v.pos.copy()
    offset = np.array([10.0, 2.0, -1.0])
    np.testing.assert_allclose(v.local_to_ned(offset, mavlink.MAV_FRAME_LOCAL_NED), offset)
    local_offset = v.local_to_ned(offset, mavlink.MAV_FRAME_LOCAL_OFFSET_NED)
    np.testing.assert_allclose(local_offset, here + offset)
    body = v.local_to_ned(offset, mavlink.MAV_FRAME_BODY_OFFSET_NED)
    np.testing.assert_allclose(body, here + np.array([-2.0, 10.0, -1.0]), atol=1e-9)  # fwd = E
    assert v.local_to_ned(offset, mavlink.MAV_FRAME_GLOBAL_INT) is None
    alt10 = v.location_to_ned(
        HOME.lat_deg, HOME.lon_deg, 10.0, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT
    )
    amsl = v.location_to_ned(HOME.lat_deg, HOME.lon_deg, 594.0, mavlink.MAV_FRAME_GLOBAL_INT)
    np.testing.assert_allclose(alt10, [0.0, 0.0, -10.0], atol=1e-9)
    np.testing.assert_allclose(amsl, alt10, atol=1e-9)


def test_position_target_ignored_outside_guided() -> None:
    v = _flying()
    assert v.set_mode(Mode.LOITER).result == ACCEPTED
    before = v.pos.copy()
    assert v.goto(np.array([100.0, 0.0, -10.0])) is False
    assert v.set_velocity(np.array([5.0, 0.0, 0.0])) is False
    v.step(5.0)
    np.testing.assert_allclose(v.pos, before, atol=0.1)


def test_kinematics_respect_speed_and_acceleration_limits() -> None:
    v = _flying(WPNAV_SPEED=800, WPNAV_ACCEL=200)
    assert v.goto(np.array([200.0, 50.0, -30.0]))
    dt, t, events = 0.05, 0.0, []
    max_speed = max_acc = max_climb = 0.0
    prev = v.vel.copy()
    while not events:
        events = v.step(dt)
        t += dt
        max_speed = max(max_speed, float(np.linalg.norm(v.vel[:2])))
        max_acc = max(max_acc, float(np.linalg.norm(v.vel[:2] - prev[:2])) / dt)
        max_climb = max(max_climb, -float(v.vel[2]))
        prev = v.vel.copy()
        assert t < 120
    assert events == [WaypointReached(0)]
    assert max_speed <= 8.0 + 1e-6 and max_speed > 7.9  # WPNAV_SPEED cm/s
    assert max_acc <= 2.0 + 1e-6  # WPNAV_ACCEL cm/s²
    assert max_climb <= 2.5 + 1e-6  # WPNAV_SPEED_UP
    np.testing.assert_allclose(v.pos, [200.0, 50.0, -30.0], atol=0.5)
    # The trip cannot beat a bang-bang profile at these limits.
    dist = math.hypot(200.0, 50.0)
    assert t >= dist / 8.0 + 8.0 / 2.0 - 0.1


def test_velocity_target_times_out_into_a_hover() -> None:
    v = _flying()
    assert v.set_velocity(np.array([3.0, 4.0, 0.0]))
    v.step(2.5)
    np.testing.assert_allclose(v.vel, [3.0, 4.0, 0.0], atol=1e-6)
    assert v.heading_deg == pytest.approx(math.degrees(math.atan2(4.0, 3.0)), abs=1.0)
    v.step(1.0)  # GUID_TIMEOUT (3 s) passes without a new command
    _run_until(v, lambda: not v.vel.any(), 10.0)
    assert v.phase is Phase.HOLD


def test_land_descends_at_land_speed_and_disarms() -> None:
    v = _flying(alt=5.0)
    assert v.set_mode(Mode.LAND).result == ACCEPTED
    events = _run_until(v, lambda: v.landed, 30.0)
    assert "Disarming motors" in _texts(events) and not v.armed
    assert v.pos[2] == 0.0
    # 5 m at 0.5 m/s (below LAND_ALT_LOW) takes about ten seconds.
    v2 = _flying(alt=5.0)
    v2.set_mode(Mode.LAND)
    speeds = []
    for _ in range(100):
        v2.step(0.05)
        speeds.append(float(v2.vel[2]))
    assert max(speeds) <= 0.5 + 1e-9 and max(speeds) > 0.49


def test_rtl_climbs_returns_home_and_lands() -> None:
    v = _flying(alt=5.0)
    v.goto(np.array([60.0, -40.0, -5.0]))
    _run_until(v, lambda: v.phase is Phase.HOLD, 60.0)
    assert v.set_mode(Mode.RTL).result == ACCEPTED
    top = 0.0

    def done() -> bool:
        nonlocal top
        top = max(top, v.alt_above_home)
        return not v.armed

    _run_until(v, done, 120.0)
    assert top == pytest.approx(15.0, abs=0.2)  # RTL_ALT 1500 cm
    np.testing.assert_allclose(v.pos, [0.0, 0.0, 0.0], atol=0.2)
    assert v.landed


def test_auto_disarm_after_disarm_delay() -> None:
    v = _ready_vehicle()
    v.set_mode(Mode.GUIDED)
    v.arm()
    assert _texts(v.step(9.0)) == [] and v.armed
    assert "Disarming motors" in _texts(v.step(1.5)) and not v.armed


def test_disarm_refused_in_flight_unless_forced() -> None:
    v = _flying()
    assert v.disarm().result == FAILED and v.armed
    assert v.disarm(force=True).result == ACCEPTED
    _run_until(v, lambda: v.landed, 10.0)  # it falls
    assert v.phase is Phase.GROUND


def test_battery_drains_with_flight_time() -> None:
    v = Vehicle(HOME, battery_capacity_s=600.0)
    v.step(60.0)
    assert v.battery_remaining == 1.0  # disarmed: nothing drawn
    v = _flying()
    v.battery_capacity_s = 600.0
    start = v.battery_remaining
    v.step(60.0)
    assert start - v.battery_remaining == pytest.approx(60.0 / 600.0, rel=1e-6)
    assert v.battery_voltage < 12.6 and v.battery_current_a > 0


def test_battery_low_failsafe_runs_its_action() -> None:
    v = _flying(BATT_LOW_MAH=3000, BATT_FS_LOW_ACT=2)  # 3300 mAh pack: low after ~9%
    events = _run_until(v, lambda: v.mode is Mode.RTL, 200.0, dt=0.5)
    assert any(t.startswith("Battery 1 is low") for t in _texts(events))
    assert v.battery_failsafe == 1 and v.system_status == mavlink.MAV_STATE_CRITICAL


def test_gcs_failsafe_triggers_rtl_and_clears() -> None:
    v = _flying(FS_GCS_ENABLE=1)
    assert v.gcs_heartbeat(255)
    assert not v.gcs_heartbeat(245)  # not SYSID_MYGCS
    # A sped-up clock alone is no link loss: the silence is counted in wall time.
    assert v.step(20.0, link_dt=1.0) == [] and v.mode is Mode.GUIDED
    events = v.step(0.5, link_dt=4.5)
    assert _texts(events) == ["GCS Failsafe"] and v.mode is Mode.RTL and v.gcs_failsafe
    assert v.system_status == mavlink.MAV_STATE_CRITICAL
    v.gcs_heartbeat(255)
    assert _texts(v.step(0.1)) == ["GCS Failsafe Cleared"] and not v.gcs_failsafe


def test_gcs_failsafe_on_the_ground() -> None:
    v = _ready_vehicle(FS_GCS_ENABLE=1)
    v.gcs_heartbeat(255)
    assert _texts(v.step(6.0)) == ["GCS Failsafe"] and not v.armed  # disarmed: announce only
    v.gcs_heartbeat(255)
    v.step(0.1)
    v.set_mode(Mode.GUIDED)
    v.arm()
    events = v.step(6.0)
    assert _texts(events) == ["GCS Failsafe", "Disarming motors"] and not v.armed


def test_commands_and_their_results() -> None:
    v = _ready_vehicle()
    lat, lon = ned_to_geodetic([30.0, 0.0, 0.0], HOME).lat_deg, HOME.lon_deg
    unknown = Command(31000, (0.0, 0.0, 0.0, 0.0))
    assert v.handle_command(unknown).result == UNSUPPORTED
    set_guided = Command(mavlink.MAV_CMD_DO_SET_MODE, (1.0, 4.0, 0.0, 0.0))
    assert v.handle_command(set_guided).result == ACCEPTED and v.mode is Mode.GUIDED
    no_custom = Command(mavlink.MAV_CMD_DO_SET_MODE, (0.0, 4.0, 0.0, 0.0))
    assert v.handle_command(no_custom).result == DENIED
    arm = Command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1.0, 0.0, 0.0, 0.0))
    assert v.handle_command(arm).result == ACCEPTED
    takeoff = Command(mavlink.MAV_CMD_NAV_TAKEOFF, (0.0, 0.0, 0.0, 0.0), 0.0, 0.0, 10.0)
    assert v.handle_command(takeoff).result == ACCEPTED
    _run_until(v, lambda: v.phase is Phase.HOLD, 30.0)
    repo = (-1.0, 1.0, 0.0, math.nan)
    as_long = Command(mavlink.MAV_CMD_DO_REPOSITION, repo, lat, lon, 10.0)
    assert v.handle_command(as_long).result == UNSUPPORTED  # COMMAND_INT only
    frame = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
    as_int = Command(mavlink.MAV_CMD_DO_REPOSITION, repo, lat * 1e7, lon * 1e7, 10.0, frame)
    assert v.handle_command(as_int).result == ACCEPTED and v.phase is Phase.GOTO
    events = _run_until(v, lambda: v.phase is Phase.HOLD, 30.0)
    assert WaypointReached(0) in events
    np.testing.assert_allclose(v.pos, [30.0, 0.0, -10.0], atol=0.5)
    nowhere = Command(mavlink.MAV_CMD_DO_REPOSITION, repo, 0, 0, 10.0, frame)
    assert v.handle_command(nowhere).result == DENIED
    v.set_mode(Mode.LOITER)
    no_flag = Command(
        mavlink.MAV_CMD_DO_REPOSITION, (-1.0, 0.0, 0.0, 0.0), lat * 1e7, lon * 1e7, 10.0, frame
    )
    assert v.handle_command(no_flag).result == DENIED
    rtl = Command(mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH, (0.0, 0.0, 0.0, 0.0))
    assert v.handle_command(rtl).result == ACCEPTED and v.mode is Mode.RTL


def test_home_moves_to_the_arming_spot_unless_set_by_a_gcs() -> None:
    v = _flying(alt=5.0)
    v.goto(np.array([40.0, 0.0, 0.0]))  # down to the ground 40 m north
    _run_until(v, lambda: v.landed, 60.0)
    _run_until(v, lambda: not v.armed, 15.0)  # DISARM_DELAY
    v.arm()
    np.testing.assert_allclose(v.home_ned, [40.0, 0.0, 0.0], atol=0.1)
    v.set_home(HOME)
    v.disarm()
    v.arm()
    np.testing.assert_allclose(v.home_ned, [0.0, 0.0, 0.0], atol=1e-6)


def test_stream_schedule() -> None:
    s = StreamSchedule()
    assert s.due(0.0) == []  # Copter's default rates are 0
    s.request_data_stream(mavlink.MAV_DATA_STREAM_POSITION, 4, True)
    assert s.due(0.0) == ["GLOBAL_POSITION_INT", "LOCAL_POSITION_NED"]
    assert s.due(0.1) == [] and s.due(0.25) == ["GLOBAL_POSITION_INT", "LOCAL_POSITION_NED"]
    s.set_interval("LOCAL_POSITION_NED", -1)
    s.set_interval("ATTITUDE", 100_000)
    assert s.due(10.0) == ["GLOBAL_POSITION_INT", "ATTITUDE"]
    s.set_interval("LOCAL_POSITION_NED", 0)  # back to the stream's 4 Hz
    assert s.interval_s("LOCAL_POSITION_NED") == pytest.approx(0.25)
    s.request_data_stream(mavlink.MAV_DATA_STREAM_ALL, 0, False)
    assert s.interval_s("GLOBAL_POSITION_INT") is None and s.interval_s("ATTITUDE") is None


def test_params_are_typed_and_indexed() -> None:
    p = Params()
    assert p.set("RTL_ALT", 2000.4) == 2000.0  # INT32 rounds
    assert p.set("FS_GCS_ENABLE", 300) == 127.0  # INT8 clamps
    assert p.set("WPNAV_SPEED", 512.5) == 512.5
    assert p.set("NO_SUCH_PARAM", 1) is None and p.set("WPNAV_SPEED", math.nan) is None
    names = p.names()
    assert names == sorted(names) and "ARMING_CHECK" in p
    assert [p.name_at(p.index(n)) for n in names] == names and p.name_at(len(p)) is None


def test_settings_from_options_environment_and_defaults(monkeypatch: pytest.MonkeyPatch) -> None:
    for name in list(os.environ):
        if name.startswith("VOA_"):
            monkeypatch.delenv(name)
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    blank = parser.parse_args([])
    assert load(Settings, blank) == Settings()
    assert Settings().mavlink == ("tcpin:127.0.0.1:5760",) and Settings().sysid == 1
    env = {
        "VOA_DRONE_MAVLINK": "tcpin:127.0.0.1:5760, udpout:127.0.0.1:14550",
        "VOA_DRONE_TIME_SCALE": "5",
        "VOA_DRONE_HOME": "47.1,8.5,400",
        "VOA_DRONE_SYSID": "7",
    }
    for name, value in env.items():
        monkeypatch.setenv(name, value)
    s = load(Settings, blank)
    assert s.mavlink == ("tcpin:127.0.0.1:5760", "udpout:127.0.0.1:14550")
    assert (s.time_scale, s.home, s.sysid) == (5.0, (47.1, 8.5, 400.0), 7)
    args = parser.parse_args(["--time-scale", "2", "--mavlink", "udpout:h:1"])
    s = load(Settings, args)
    assert s.time_scale == 2.0 and s.mavlink == ("udpout:h:1",) and s.sysid == 7
    for name in env:
        monkeypatch.delenv(name)
    for bad in (
        {"VOA_DRONE_TIME_SCALE": "0"},
        {"VOA_DRONE_HOME": "1,2"},
        {"VOA_DRONE_HOME": "91,0,0"},
        {"VOA_DRONE_SYSID": "x"},
        {"VOA_DRONE_MAVLINK": " , "},
    ):
        with monkeypatch.context() as patch:
            for name, value in bad.items():
                patch.setenv(name, value)
            with pytest.raises(ConfigError, match=next(iter(bad))):
                load(Settings, blank)


# ------------------------------------------------------- voa drone-sim, for real


@pytest.fixture
def start_sim(tmp_path: Path) -> Iterator[Callable[..., DroneSim]]:
    sims: list[DroneSim] = []

    def start(*urls: str, time_scale: float = 5.0) -> DroneSim:
        sims.append(DroneSim(tmp_path / f"sim{len(sims)}.log", *urls, time_scale=time_scale))
        return sims[-1]

    try:
        yield start
    finally:
        for sim in sims:
            sim.stop()


@pytest.fixture(scope="module")
def tcp_sim(tmp_path_factory: pytest.TempPathFactory) -> Iterator[int]:
    """One vehicle for the TCP tests, which run in file order (telemetry first, then fly)."""
    port = free_port()
    sim = DroneSim(
        tmp_path_factory.mktemp("sim") / "tcp.log", f"tcpin:127.0.0.1:{port}", time_scale=5
    )
    try:
        yield port
    finally:
        assert sim.stop() < 2.0  # SIGTERM ends it cleanly and quickly
        assert sim.proc.returncode == 0


#: SET_POSITION_TARGET_GLOBAL_INT fields a position-only target leaves at zero.
_TARGET_FIELDS: dict[str, Any] = {
    "time_boot_ms": 0,
    "target_system": 1,
    "target_component": 1,
    **dict.fromkeys(("vx", "vy", "vz", "afx", "afy", "afz", "yaw", "yaw_rate"), 0),
}


def _connect(port: int) -> Any:
    m = _mavutil().mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=245)
    assert m.wait_heartbeat(timeout=5) is not None
    return m


def _recv(
    m: Any,
    kind: str | list[str],
    timeout: float,
    pred: Callable[[Any], bool] = lambda _: True,
    beat: bool = False,
) -> Any:
    """The first message of ``kind`` matching ``pred`` within ``timeout`` s, or None."""
    deadline = time.monotonic() + timeout
    next_beat = 0.0
    while (left := deadline - time.monotonic()) > 0:
        if beat and time.monotonic() >= next_beat:
            m.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            next_beat = time.monotonic() + 0.5
        msg = m.recv_match(type=kind, blocking=True, timeout=min(left, 0.2))
        if msg is not None and pred(msg):
            return msg
    return None


def _ack(m: Any, command: int, timeout: float = 3.0, beat: bool = False) -> int:
    ack = _recv(m, "COMMAND_ACK", timeout, lambda a: a.command == command, beat)
    assert ack is not None, f"no COMMAND_ACK for {command}"
    return int(ack.result)


def _long(m: Any, command: int, *params: float) -> None:
    p = [*params, *[0.0] * (7 - len(params))]
    m.mav.command_long_send(1, 1, command, 0, *p)


def _drain(m: Any) -> set[str]:
    seen: set[str] = set()
    while (msg := m.recv_match(blocking=False)) is not None:
        seen.add(msg.get_type())
    return seen


def _seen_for(m: Any, seconds: float) -> set[str]:
    seen: set[str] = set()
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        msg = m.recv_match(blocking=True, timeout=0.1)
        if msg is not None:
            seen.add(msg.get_type())
    return seen


def _wait_ready(m: Any, timeout: float = 10.0, beat: bool = False) -> None:
    ok = _recv(m, "SYS_STATUS", timeout, lambda s: s.onboard_control_sensors_health & PREARM, beat)
    assert ok is not None, "the vehicle never became ready to arm"


@pytest.mark.timeout(60)
def test_identity_and_telemetry_only_on_request(tcp_sim: int) -> None:
    m = _connect(tcp_sim)
    try:
        hb = m.recv_match(type="HEARTBEAT", blocking=True, timeout=3)
        assert (hb.type, hb.autopilot, hb.custom_mode, hb.base_mode) == (2, 3, 0, 81)
        assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1
        assert m.flightmode == "STABILIZE" and m.mode_mapping()["GUIDED"] == 4
        seen = _seen_for(m, 1.5)
        assert "SYS_STATUS" not in seen and "GLOBAL_POSITION_INT" not in seen
        m.mav.request_data_stream_send(1, 1, mavlink.MAV_DATA_STREAM_EXTENDED_STATUS, 5, 1)
        assert _recv(m, "SYS_STATUS", 2.0) is not None
        assert "GLOBAL_POSITION_INT" not in _seen_for(m, 1.0)
        _long(
            m,
            mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
            mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
            100_000,
        )
        assert _ack(m, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL) == ACCEPTED
        t = time.monotonic()
        n = sum(_recv(m, "GLOBAL_POSITION_INT", 1.0) is not None for _ in range(10))
        assert n == 10 and time.monotonic() - t < 2.0  # ~10 Hz
        _long(m, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 12345, 100_000)
        assert _ack(m, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL) == DENIED
        _long(m, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_SYS_STATUS, -1)
        assert _ack(m, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL) == ACCEPTED
        time.sleep(0.3)
        _drain(m)
        assert "SYS_STATUS" not in _seen_for(m, 1.0)
        _long(m, mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        assert _ack(m, mavlink.MAV_CMD_REQUEST_MESSAGE) == ACCEPTED
        version = _recv(m, "AUTOPILOT_VERSION", 2.0)
        assert version is not None and version.flight_sw_version >> 24 == 4
        _long(m, mavlink.MAV_CMD_GET_HOME_POSITION)
        assert _ack(m, mavlink.MAV_CMD_GET_HOME_POSITION) == ACCEPTED
        home = _recv(m, "HOME_POSITION", 2.0)
        assert (home.latitude, home.longitude, home.altitude) == (-353632610, 1491652300, 584000)
    finally:
        m.close()


@pytest.mark.timeout(60)
def test_parameters_ftp_and_unknown_commands(tcp_sim: int) -> None:
    m = _connect(tcp_sim)
    try:
        m.mav.param_request_list_send(1, 1)
        params: dict[int, Any] = {}
        first = _recv(m, "PARAM_VALUE", 3.0)
        assert first is not None
        params[first.param_index] = first
        while len(params) < first.param_count:
            p = _recv(m, "PARAM_VALUE", 2.0)
            assert p is not None, f"only {len(params)} of {first.param_count} parameters"
            params[p.param_index] = p
        assert sorted(params) == list(range(first.param_count))
        assert {p.param_count for p in params.values()} == {first.param_count}
        by_name = {p.param_id: p for p in params.values()}
        assert by_name["SYSID_THISMAV"].param_value == 1 and "ARMING_CHECK" in by_name
        assert by_name["WPNAV_SPEED"].param_value == 1000
        m.mav.param_request_read_send(1, 1, b"RTL_ALT", -1)
        assert _recv(m, "PARAM_VALUE", 2.0, lambda p: p.param_id == "RTL_ALT").param_value == 1500
        m.mav.param_request_read_send(1, 1, b"", 0)
        assert _recv(m, "PARAM_VALUE", 2.0).param_id == params[0].param_id
        m.mav.param_set_send(1, 1, b"RTL_ALT", 2000.4, mavlink.MAV_PARAM_TYPE_REAL32)
        echo = _recv(m, "PARAM_VALUE", 2.0, lambda p: p.param_id == "RTL_ALT")
        assert echo.param_value == 2000 and echo.param_type == mavlink.MAV_PARAM_TYPE_INT32
        m.mav.param_set_send(1, 1, b"RTL_ALT", 1500, mavlink.MAV_PARAM_TYPE_INT32)
        assert _recv(m, "PARAM_VALUE", 2.0, lambda p: p.param_id == "RTL_ALT").param_value == 1500
        m.mav.param_set_send(1, 1, b"NO_SUCH_PARAM", 1, mavlink.MAV_PARAM_TYPE_REAL32)
        assert _recv(m, "PARAM_VALUE", 0.5) is None
        # MAVProxy's first FTP request: OpenFileRO of the parameter file, seq 7.
        path = b"@PARAM/param.pck"
        payload = [7, 0, 0, 4, len(path), 0, 0, 0, 0, 0, 0, 0, *path]
        m.mav.file_transfer_protocol_send(0, 1, 1, payload + [0] * (251 - len(payload)))
        nak = _recv(m, "FILE_TRANSFER_PROTOCOL", 2.0)
        assert nak is not None
        assert list(nak.payload[:6]) == [8, 0, 0, 129, 1, 4]  # seq+1, NAK of OpenFileRO
        _long(m, 31000)  # MAV_CMD_USER_1: nothing implements it
        assert _ack(m, 31000) == UNSUPPORTED
    finally:
        m.close()


@pytest.mark.timeout(90)
def test_guided_flight_with_pymavlink_tools(tcp_sim: int) -> None:
    m = _connect(tcp_sim)
    try:
        m.mav.request_data_stream_send(1, 1, mavlink.MAV_DATA_STREAM_ALL, 10, 1)
        _wait_ready(m)
        # SET_MODE gets no ACK; the mode shows in HEARTBEAT.
        m.mav.set_mode_send(1, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, Mode.LOITER)
        assert _recv(m, "HEARTBEAT", 3.0, lambda h: h.custom_mode == Mode.LOITER) is not None
        assert _recv(m, "COMMAND_ACK", 0.3) is None
        m.set_mode("GUIDED")  # pymavlink's own ArduPilot mode helper
        assert _ack(m, mavlink.MAV_CMD_DO_SET_MODE) == ACCEPTED
        hb = _recv(m, "HEARTBEAT", 0.5)  # the extra heartbeat a mode change sends at once
        assert hb is not None and hb.custom_mode == Mode.GUIDED and m.flightmode == "GUIDED"
        m.arducopter_arm()
        assert _ack(m, mavlink.MAV_CMD_COMPONENT_ARM_DISARM) == ACCEPTED
        _long(m, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 10)
        assert _ack(m, mavlink.MAV_CMD_NAV_TAKEOFF) == ACCEPTED
        assert _recv(m, "HEARTBEAT", 2.0, lambda h: h.base_mode == 217) is not None
        up = _recv(m, "GLOBAL_POSITION_INT", 15.0, lambda g: g.relative_alt > 9_800)
        assert up is not None, "never reached the takeoff altitude"
        assert m.motors_armed()

        target = ned_to_geodetic([50.0, 0.0, -10.0], HOME)
        m.mav.set_position_target_global_int_send(
            **_TARGET_FIELDS,
            coordinate_frame=mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
            type_mask=0x0DF8,  # position only
            lat_int=round(target.lat_deg * 1e7),
            lon_int=round(target.lon_deg * 1e7),
            alt=10.0,
        )
        assert _recv(m, "COMMAND_ACK", 0.2) is None  # no ACK for position targets
        reached = _recv(m, "MISSION_ITEM_REACHED", 20.0)
        assert reached is not None and reached.seq == 0
        pos = _recv(m, "GLOBAL_POSITION_INT", 2.0)
        here = geodetic_to_ned(Geodetic(pos.lat / 1e7, pos.lon / 1e7, pos.alt / 1000), HOME)
        assert np.linalg.norm(here - [50.0, 0.0, -10.0]) < 2.0

        back = ned_to_geodetic([20.0, 20.0, -8.0], HOME)
        m.mav.command_int_send(
            target_system=1,
            target_component=1,
            frame=mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
            command=mavlink.MAV_CMD_DO_REPOSITION,
            current=0,
            autocontinue=0,
            param1=-1,  # default speed
            param2=mavlink.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE,
            param3=0,
            param4=math.nan,  # keep the yaw
            x=round(back.lat_deg * 1e7),
            y=round(back.lon_deg * 1e7),
            z=8.0,
        )
        assert _ack(m, mavlink.MAV_CMD_DO_REPOSITION) == ACCEPTED
        assert _recv(m, "MISSION_ITEM_REACHED", 20.0) is not None
        local = _recv(m, "LOCAL_POSITION_NED", 2.0)
        assert np.linalg.norm([local.x - 20, local.y - 20, local.z + 8]) < 2.0

        m.mav.set_position_target_local_ned_send(
            **_TARGET_FIELDS,
            coordinate_frame=mavlink.MAV_FRAME_LOCAL_NED,
            type_mask=0x0DF8,
            x=35.0,
            y=20.0,
            z=-8.0,
        )
        assert _recv(m, "MISSION_ITEM_REACHED", 20.0) is not None
        local = _recv(m, "LOCAL_POSITION_NED", 2.0)
        assert np.linalg.norm([local.x - 35, local.y - 20, local.z + 8]) < 2.0

        _long(m, mavlink.MAV_CMD_NAV_LAND)
        assert _ack(m, mavlink.MAV_CMD_NAV_LAND) == ACCEPTED
        landed = _recv(m, "HEARTBEAT", 40.0, lambda h: not h.base_mode & ARMED)
        assert landed is not None and landed.custom_mode == Mode.LAND
        assert landed.system_status == mavlink.MAV_STATE_STANDBY
        ground = _recv(m, "GLOBAL_POSITION_INT", 2.0)
        assert abs(ground.relative_alt) < 100
        battery = _recv(m, "BATTERY_STATUS", 2.0)
        assert 90 < battery.battery_remaining < 100 and battery.current_consumed > 0
    finally:
        m.close()


@pytest.mark.timeout(60)
def test_udp_and_tcp_links_and_arming_before_ready(start_sim: Callable[..., DroneSim]) -> None:
    mavutil = _mavutil()
    udp_port, tcp_port = free_port(socket.SOCK_DGRAM), free_port()
    udp = mavutil.mavlink_connection(f"udpin:127.0.0.1:{udp_port}", source_system=245)
    tcp = None
    try:
        # Half speed: the 2 s simulated boot lasts 4 s, long enough to be caught early.
        start_sim(f"udpout:127.0.0.1:{udp_port}", f"tcpin:127.0.0.1:{tcp_port}", time_scale=0.5)
        assert udp.wait_heartbeat(timeout=10) is not None
        udp.arducopter_arm()
        assert _ack(udp, mavlink.MAV_CMD_COMPONENT_ARM_DISARM) == FAILED
        text = _recv(udp, "STATUSTEXT", 2.0)
        assert text is not None and text.text.startswith("Arm: ")
        udp.set_mode("GUIDED")
        assert _ack(udp, mavlink.MAV_CMD_DO_SET_MODE) == FAILED  # needs a position

        tcp = _connect(tcp_port)
        _drain(tcp)
        _long(udp, mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE)
        assert _ack(udp, mavlink.MAV_CMD_REQUEST_MESSAGE) == ACCEPTED
        state = _recv(udp, "EXTENDED_SYS_STATE", 2.0)
        assert state.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND
        assert _recv(tcp, "COMMAND_ACK", 0.5) is None  # replies go to the asking link only
        assert _recv(tcp, "HEARTBEAT", 2.0) is not None  # but every link has heartbeats

        udp.mav.request_data_stream_send(1, 1, mavlink.MAV_DATA_STREAM_EXTENDED_STATUS, 4, 1)
        _wait_ready(udp)
        assert "HOME_POSITION" in udp.messages  # sent unasked once home was set
        udp.arducopter_arm()
        assert _ack(udp, mavlink.MAV_CMD_COMPONENT_ARM_DISARM) == ACCEPTED
        assert _recv(tcp, "HEARTBEAT", 3.0, lambda h: h.base_mode & ARMED) is not None
        udp.arducopter_disarm()
        assert _ack(udp, mavlink.MAV_CMD_COMPONENT_ARM_DISARM) == ACCEPTED
    finally:
        udp.close()
        if tcp is not None:
            tcp.close()


@pytest.mark.timeout(60)
def test_gcs_failsafe_over_the_wire(start_sim: Callable[..., DroneSim]) -> None:
    port = free_port()
    start_sim(f"tcpin:127.0.0.1:{port}", time_scale=10)
    m = _connect(port)
    try:
        for name, value in ((b"SYSID_MYGCS", 245), (b"FS_GCS_ENABLE", 1)):
            m.mav.param_set_send(1, 1, name, value, mavlink.MAV_PARAM_TYPE_REAL32)
            echo = _recv(m, "PARAM_VALUE", 2.0, lambda p, n=name: p.param_id == n.decode())
            assert echo is not None and echo.param_value == value
        m.mav.request_data_stream_send(1, 1, mavlink.MAV_DATA_STREAM_ALL, 5, 1)
        _wait_ready(m, beat=True)
        m.set_mode("GUIDED")
        assert _ack(m, mavlink.MAV_CMD_DO_SET_MODE, beat=True) == ACCEPTED
        m.arducopter_arm()
        assert _ack(m, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, beat=True) == ACCEPTED
        _long(m, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5)
        assert _ack(m, mavlink.MAV_CMD_NAV_TAKEOFF, beat=True) == ACCEPTED
        assert _recv(m, "GLOBAL_POSITION_INT", 10.0, lambda g: g.relative_alt > 4_500, True)
        # Heartbeats stop: after FS_GCS_TIMEOUT (5 s of wall time) the vehicle returns.
        t = time.monotonic()
        lost = _recv(m, "STATUSTEXT", 10.0, lambda s: s.text == "GCS Failsafe")
        assert lost is not None and time.monotonic() - t > 4.0
        hb = _recv(m, "HEARTBEAT", 2.0, lambda h: h.custom_mode == Mode.RTL)
        assert hb is not None and hb.system_status == mavlink.MAV_STATE_CRITICAL
        cleared = _recv(m, "STATUSTEXT", 3.0, lambda s: s.text == "GCS Failsafe Cleared", True)
        assert cleared is not None
    finally:
        m.close()
