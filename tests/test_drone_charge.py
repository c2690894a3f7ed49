"""Charging at home (``voa drone-sim --charge-rate``): the pure vehicle model, its telemetry,
the setting, and one run of the real process over MAVLink."""

from __future__ import annotations

import argparse
import math
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from processes import DroneSim, free_port
from pydantic import ValidationError
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from drone.frames import Geodetic
from drone.vehicle import telemetry
from drone.vehicle.copter import ACCEPTED, CHARGER_RADIUS_M, FAILED, Mode, Phase, Vehicle
from drone.vehicle.sim import Settings, add_arguments
from robots.wire.config import ConfigError, load

HOME = Geodetic(-35.363261, 149.165230, 584.0)
CAPACITY_MAH = 3300.0  # BATT_CAPACITY's default


def _ready(charge_rate: float = 0.0, **params: float) -> Vehicle:
    v = Vehicle(HOME, charge_rate=charge_rate, params=params)
    v.step(2.5)
    assert v.ready and v.landed and not v.armed
    return v


def _run_until(v: Vehicle, done: Callable[[], bool], limit_s: float, dt: float = 0.1) -> list:
    events: list = []
    t = 0.0
    while not done():
        assert t < limit_s, f"not done after {limit_s} s: phase {v.phase}, pos {v.pos}"
        events += v.step(dt)
        t += dt
    return events


def _texts(events: list) -> list[str]:
    return [e.text for e in events if hasattr(e, "text")]


def _take_off(v: Vehicle, alt: float = 10.0) -> None:
    assert v.set_mode(Mode.GUIDED).result == ACCEPTED
    assert v.arm().result == ACCEPTED
    assert v.takeoff(alt).result == ACCEPTED
    _run_until(v, lambda: v.phase is Phase.HOLD, 30.0)


# ---------------------------------------------------------------- the pure model


@pytest.mark.unit
def test_no_charging_at_rate_zero() -> None:
    v = _ready()
    v.consumed_mah = 1000.0
    v.step(600.0)
    assert v.consumed_mah == 1000.0 and not v.on_charger and not v.charging
    assert v.battery_current_a == 0.0


@pytest.mark.unit
def test_charges_at_the_rate_in_simulated_time_up_to_full() -> None:
    v = _ready(charge_rate=6.0)  # 6 %/min: 1 % in 10 s
    v.consumed_mah = 0.5 * CAPACITY_MAH
    assert v.on_charger and v.charging
    # The rate is per simulated second: how little wall time passed does not matter.
    v.step(10.0, link_dt=0.01)
    assert v.battery_remaining == pytest.approx(0.51, rel=1e-6)
    assert v.consumed_mah == pytest.approx(0.49 * CAPACITY_MAH, rel=1e-6)
    assert v.battery_current_a == pytest.approx(-CAPACITY_MAH * 0.06 / 60.0 * 3.6, rel=1e-12)
    v.step(60.0 * 49 / 6 + 30.0)  # past full
    assert v.battery_remaining == 1.0 and v.consumed_mah == 0.0
    assert not v.charging and v.on_charger and v.battery_current_a == 0.0


@pytest.mark.unit
def test_telemetry_reports_the_charge() -> None:
    v = _ready(charge_rate=6.0)
    v.consumed_mah = 0.5 * CAPACITY_MAH
    before = telemetry.battery_status(v, 0.0)
    v.step(60.0)  # +6 %
    sys_status = telemetry.sys_status(v, 0.0)
    battery = telemetry.battery_status(v, 0.0)
    assert sys_status.battery_remaining == battery.battery_remaining == 56
    assert sys_status.voltage_battery == round(v.battery_voltage * 1000) > 11_400
    assert sys_status.current_battery == battery.current_battery == round(-0.06 * 3300 / 60 * 360)
    assert battery.current_consumed == round(0.44 * CAPACITY_MAH) < before.current_consumed
    assert battery.charge_state == mavlink.MAV_BATTERY_CHARGE_STATE_CHARGING
    v.step(600.0)
    battery = telemetry.battery_status(v, 0.0)
    assert (battery.battery_remaining, battery.current_consumed, battery.current_battery) == (
        100,
        0,
        0,
    )
    assert battery.charge_state == mavlink.MAV_BATTERY_CHARGE_STATE_OK


@pytest.mark.unit
def test_no_charging_armed_or_flying() -> None:
    v = _ready(charge_rate=600.0)
    assert v.set_mode(Mode.GUIDED).result == ACCEPTED and v.arm().result == ACCEPTED
    v.step(5.0)  # armed on the ground at home: the idle drain, no charge
    assert v.landed and not v.on_charger and v.battery_current_a > 0 and v.consumed_mah > 0
    assert v.takeoff(10.0).result == ACCEPTED
    _run_until(v, lambda: v.phase is Phase.HOLD, 30.0)
    used = v.consumed_mah
    v.step(10.0)  # hovering over home
    assert not v.on_charger and v.consumed_mah > used
    v.disarm(force=True)  # falls: disarmed but in the air
    v.step(0.1)
    assert not v.landed and not v.on_charger and v.battery_current_a == 0.0


@pytest.mark.unit
def test_no_charging_landed_away_from_home() -> None:
    v = _ready(charge_rate=600.0, BATT_LOW_MAH=3299)  # low as soon as anything is used
    _take_off(v)
    assert v.goto(np.array([30.0, 0.0, -10.0]))
    _run_until(v, lambda: v.phase is Phase.HOLD, 60.0)
    assert v.battery_failsafe == 1
    assert v.set_mode(Mode.LAND).result == ACCEPTED
    _run_until(v, lambda: v.landed and not v.armed, 60.0)
    used = v.consumed_mah
    v.step(60.0)
    assert not v.on_charger and v.consumed_mah == used and v.battery_failsafe == 1
    # The charger's reach: just outside it, nothing; just inside, charging and the failsafe
    # clears. (Landed and disarmed the vehicle does not move, so it may be put down anywhere.)
    home = v.home_ned
    v.pos = np.array([home[0] + CHARGER_RADIUS_M + 0.01, home[1], 0.0])
    v.step(1.0)
    assert not v.on_charger and v.consumed_mah == used
    v.pos = np.array([home[0], home[1] + CHARGER_RADIUS_M - 0.01, 0.0])
    events = v.step(1.0)
    assert v.on_charger and v.consumed_mah == 0.0  # 600 %/min: full within a second
    assert v.battery_failsafe == 0 and "Battery Failsafe Cleared" in _texts(events)


@pytest.mark.unit
def test_charging_clears_the_battery_failsafe_so_the_vehicle_can_arm() -> None:
    # Low below 3200 mAh left, critical below 3100 (RTL); charging at 60 %/min (33 mAh/s).
    v = _ready(
        charge_rate=60.0, BATT_LOW_MAH=3200, BATT_CRT_MAH=3100, BATT_FS_CRT_ACT=2, DISARM_DELAY=0
    )
    _take_off(v)
    v.battery_capacity_s = 60.0  # drain fast to the failsafe: 55 mAh/s in flight
    events = _run_until(v, lambda: v.battery_failsafe == 2, 20.0)
    assert any(t.startswith("Battery 1 is critical") for t in _texts(events))
    assert v.mode is Mode.RTL
    v.battery_capacity_s = 1200.0  # home with the charge about where the failsafe left it
    _run_until(v, lambda: v.landed and not v.armed, 120.0)  # RTL lands at home and disarms
    assert v.on_charger and v.charging
    assert v.set_mode(Mode.GUIDED).result == ACCEPTED  # RTL cannot arm
    refused = v.arm()
    assert refused.result == FAILED and _texts(list(refused.events)) == ["Arm: Battery failsafe"]

    _run_until(v, lambda: v.battery_failsafe < 2, 10.0, dt=0.02)  # above critical: low
    assert v.battery_failsafe == 1 and v.capacity_mah - v.consumed_mah >= 3100
    assert v.arm().result == FAILED
    events = _run_until(v, lambda: v.battery_failsafe == 0, 10.0, dt=0.02)  # above low
    assert v.capacity_mah - v.consumed_mah == pytest.approx(3200, abs=33 * 0.02 + 1e-9)
    assert "Battery Failsafe Cleared" in _texts(events)
    assert v.system_status == mavlink.MAV_STATE_STANDBY
    assert v.arm().result == ACCEPTED
    used = v.consumed_mah
    v.step(1.0)  # armed: no more charging, and the failsafe is not raised again above 3200
    assert v.consumed_mah > used and v.battery_failsafe == 0


@pytest.mark.unit
def test_vehicle_refuses_a_bad_charge_rate() -> None:
    for bad in (-1.0, math.nan, math.inf):
        with pytest.raises(ValueError, match="charge rate"):
            Vehicle(HOME, charge_rate=bad)


@pytest.mark.unit
@pytest.mark.usefixtures("no_voa_environment")
def test_charge_rate_setting(monkeypatch: pytest.MonkeyPatch) -> None:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    blank = parser.parse_args([])
    assert load(Settings, blank).charge_rate == 0.0
    monkeypatch.setenv("VOA_DRONE_CHARGE_RATE", "12.5")
    assert load(Settings, blank).charge_rate == 12.5
    assert load(Settings, parser.parse_args(["--charge-rate", "3"])).charge_rate == 3.0
    for bad in ("-1", "nan", "inf", "fast"):
        monkeypatch.setenv("VOA_DRONE_CHARGE_RATE", bad)
        with pytest.raises(ConfigError, match="VOA_DRONE_CHARGE_RATE"):
            load(Settings, blank)
        with pytest.raises(ValidationError):
            Settings(charge_rate=bad)
    monkeypatch.delenv("VOA_DRONE_CHARGE_RATE")
    with pytest.raises(ConfigError, match="--charge-rate"):
        load(Settings, parser.parse_args(["--charge-rate", "-0.5"]))


# ------------------------------------------------------- voa drone-sim, for real


def _recv(m: Any, kind: str, timeout: float, pred: Callable[[Any], bool] = lambda _: True) -> Any:
    """The first message of ``kind`` matching ``pred`` within ``timeout`` s, or None."""
    deadline = time.monotonic() + timeout
    while (left := deadline - time.monotonic()) > 0:
        msg = m.recv_match(type=kind, blocking=True, timeout=min(left, 0.2))
        if msg is not None and pred(msg):
            return msg
    return None


def _command(m: Any, command: int, *params: float) -> int:
    m.mav.command_long_send(1, 1, command, 0, *params, *[0.0] * (7 - len(params)))
    ack = _recv(m, "COMMAND_ACK", 3.0, lambda a: a.command == command)
    assert ack is not None, f"no COMMAND_ACK for {command}"
    return int(ack.result)


@pytest.mark.process
@pytest.mark.timeout(60)
def test_battery_charges_over_the_wire(tmp_path: Path) -> None:
    os.environ.setdefault("MAVLINK20", "1")  # before mavutil picks its protocol version
    from pymavlink import mavutil

    port = free_port()
    # Scale 10, a 30 s pack: armed on the ground it drains 1/300 per s, 3.3 %/s of wall time;
    # disarmed at home it charges 12 %/min, 2 %/s of wall time.
    sim = DroneSim(
        tmp_path / "sim.log",
        f"tcpin:127.0.0.1:{port}",
        time_scale=10,
        args=("--charge-rate", "12", "--battery-capacity-s", "30"),
    )
    m = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=245)
    try:
        assert m.wait_heartbeat(timeout=5) is not None
        m.mav.param_set_send(1, 1, b"DISARM_DELAY", 0, mavlink.MAV_PARAM_TYPE_REAL32)
        assert _recv(m, "PARAM_VALUE", 2.0, lambda p: p.param_id == "DISARM_DELAY") is not None
        m.mav.request_data_stream_send(1, 1, mavlink.MAV_DATA_STREAM_ALL, 10, 1)
        prearm = mavlink.MAV_SYS_STATUS_PREARM_CHECK
        assert _recv(m, "SYS_STATUS", 10.0, lambda s: s.onboard_control_sensors_health & prearm)
        assert _command(m, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ACCEPTED
        drained = _recv(m, "SYS_STATUS", 10.0, lambda s: s.battery_remaining <= 90)
        assert drained is not None
        assert _command(m, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0) == ACCEPTED
        low = _recv(m, "SYS_STATUS", 2.0, lambda s: s.current_battery < 0).battery_remaining
        charging = _recv(m, "BATTERY_STATUS", 2.0, lambda b: b.current_battery < 0)
        assert charging.charge_state == mavlink.MAV_BATTERY_CHARGE_STATE_CHARGING
        risen = _recv(m, "SYS_STATUS", 5.0, lambda s: s.battery_remaining >= low + 4)
        assert risen is not None and risen.current_battery < 0
        full = _recv(m, "BATTERY_STATUS", 10.0, lambda b: b.current_consumed == 0)
        assert full is not None and (full.battery_remaining, full.current_battery) == (100, 0)
        assert full.charge_state == mavlink.MAV_BATTERY_CHARGE_STATE_OK
    finally:
        m.close()
        sim.stop()
