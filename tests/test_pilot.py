"""The dispatcher's flying half: map-frame conversion, feasibility (voa-model.md §10), and the
Pilot flying a real ``voa drone-sim`` process over loopback TCP (spec/mavlink-vehicle.md)."""

from __future__ import annotations

import math
import signal
import socket
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
from processes import DroneSim, free_port

from drone.client.mapframe import MapFrame
from drone.client.pilot import (
    ArmRefused,
    CommandRejected,
    LinkLost,
    Pilot,
    PilotConfig,
    TargetIgnored,
)
from drone.feasibility import DroneState, battery_left_s, feasibility
from drone.frames import Geodetic, geodetic_to_ned

HOME = Geodetic(-35.363261, 149.165230, 584.0)  # the simulator's default boot position

# ------------------------------------------------------------------ map frame


def test_map_frame_axes_and_round_trips() -> None:
    frame = MapFrame(HOME, origin_ned=(5.0, -3.0, 0.5))
    # map x is east, y is north, altitude is up
    assert frame.to_local_ned(2.0, 7.0, 10.0) == pytest.approx((12.0, -1.0, -9.5))
    for point in [(0.0, 0.0, 0.0), (40.0, -25.0, 12.0), (-1500.0, 2300.0, 80.0)]:
        assert frame.from_local_ned(*frame.to_local_ned(*point)) == pytest.approx(point)
        g = frame.to_global(*point)
        assert isinstance(g.lat_e7, int) and isinstance(g.lon_e7, int)
        # degE7 quantises to ~1.1 cm, altitude stays exact
        assert frame.from_global(g.lat_e7, g.lon_e7, g.alt_amsl_m) == pytest.approx(point, abs=0.02)
    north = frame.to_global(0.0, 100.0, 0.0)
    east = frame.to_global(100.0, 0.0, 3.0)
    assert north.lat_e7 > round(HOME.lat_deg * 1e7) and north.lon_e7 == round(HOME.lon_deg * 1e7)
    assert east.lon_e7 > round(HOME.lon_deg * 1e7) and east.alt_amsl_m == pytest.approx(587.0)
    assert frame.alt_above(586.0, 10.0) == pytest.approx(8.0)


def test_map_frame_around_an_ekf_origin_agrees_with_global() -> None:
    ekf = Geodetic(HOME.lat_deg - 0.001, HOME.lon_deg + 0.002, 580.0)
    frame = MapFrame.around(HOME, ekf)
    for point in [(10.0, 20.0, 5.0), (-300.0, 150.0, 30.0)]:
        g = frame.to_global(*point)
        via_global = geodetic_to_ned(Geodetic(g.lat_e7 / 1e7, g.lon_e7 / 1e7, g.alt_amsl_m), ekf)
        np.testing.assert_allclose(via_global, frame.to_local_ned(*point), atol=0.05)


# --------------------------------------------------------------- feasibility


def _helper(**kw: object) -> DroneState:
    base: dict[str, object] = {
        "position": (0.0, 0.0),
        "home": (0.0, 0.0),
        "cruise_speed_mps": 10.0,
        "battery_left_s": 600.0,
        "takeoff_overhead_s": 5.0,
        "reserve_s": 30.0,
    }
    return DroneState(**{**base, **kw})  # type: ignore[arg-type]


def test_feasibility_reachable_too_late_and_past_steps() -> None:
    # robot at step 10, 2 s per step; candidates 100 m, 300 m and 100 m away
    steps = [12, 20, 8]
    points = [(100.0, 0.0), (0.0, 300.0), (100.0, 0.0)]
    f = feasibility(_helper(), 10, 2.0, steps, points)
    np.testing.assert_allclose(f.flight_s, [15.0, 35.0, 15.0])
    np.testing.assert_allclose(f.robot_s, [4.0, 20.0, -4.0])
    np.testing.assert_allclose(f.return_s, [10.0, 30.0, 10.0])
    assert f.eligible.tolist() == [False, False, False]  # 15 > 4, 35 > 20, step 8 is past
    f = feasibility(_helper(), 10, 8.0, steps, points)
    assert f.in_time.tolist() == [True, True, False]  # 15 ≤ 2 × 8 s, 35 ≤ 10 × 8 s
    assert f.eligible.tolist() == [True, True, False]


def test_feasibility_battery_too_low() -> None:
    steps, points = [20], [(0.0, 300.0)]  # flight 35 s, return 30 s, reserve 30 s
    assert feasibility(_helper(battery_left_s=95.0), 10, 5.0, steps, points).eligible[0]
    low = feasibility(_helper(battery_left_s=94.0), 10, 5.0, steps, points)
    assert low.in_time[0] and not low.in_range[0] and not low.eligible[0]
    # hovering on station until the robot arrives (50 s) costs more than the flight (35 s)
    waiting = feasibility(_helper(battery_left_s=95.0, wait_in_air=True), 10, 5.0, steps, points)
    assert not waiting.eligible[0]
    assert battery_left_s(40.0, 1200.0) == pytest.approx(480.0)
    assert battery_left_s(130.0, 100.0) == pytest.approx(100.0)


def test_feasibility_rejects_bad_input() -> None:
    with pytest.raises(ValueError):
        feasibility(_helper(), 0, 1.0, [1, 2], [(0.0, 0.0)])
    with pytest.raises(ValueError):
        feasibility(_helper(), 0, 0.0, [1], [(0.0, 0.0)])
    with pytest.raises(ValueError):
        _helper(cruise_speed_mps=0.0)
    empty = feasibility(_helper(), 0, 1.0, [], np.zeros((0, 2)))
    assert empty.eligible.shape == (0,)


# ----------------------------------------------------- the pilot, for real


class Sim(DroneSim):
    """A ``voa drone-sim`` process on a free loopback TCP port, and pilots that fly it."""

    def __init__(self, log_path: Path, time_scale: float) -> None:
        self.port = free_port()
        super().__init__(log_path, f"tcpin:127.0.0.1:{self.port}", time_scale=time_scale)

    def pilot(self, **kw: object) -> Pilot:
        url = f"tcp:127.0.0.1:{self.port}"
        return Pilot(PilotConfig(url, MapFrame(HOME), **kw))  # type: ignore[arg-type]


@pytest.fixture
def start_sim(tmp_path: Path) -> Iterator[Callable[[float], Sim]]:
    sims: list[Sim] = []

    def start(time_scale: float) -> Sim:
        sims.append(Sim(tmp_path / f"sim{len(sims)}.log", time_scale))
        return sims[-1]

    try:
        yield start
    finally:
        for sim in sims:
            sim.stop()


def _fly_up(pilot: Pilot) -> None:
    pilot.wait_ready(10.0)
    pilot.set_mode("GUIDED")
    assert pilot.mode == "GUIDED"  # from the HEARTBEAT
    pilot.arm()
    assert pilot.armed
    pilot.takeoff(10.0, timeout=15.0)


def test_no_vehicle_is_a_lost_link() -> None:
    frame = MapFrame(HOME)
    with pytest.raises(LinkLost, match="cannot open"):
        Pilot(PilotConfig(f"tcp:127.0.0.1:{free_port()}", frame))
    udp = free_port(socket.SOCK_DGRAM)
    with pytest.raises(LinkLost, match="no vehicle HEARTBEAT"):
        Pilot(PilotConfig(f"udpin:127.0.0.1:{udp}", frame, connect_timeout_s=0.3))


@pytest.mark.timeout(40)
def test_guided_flight_to_a_map_point(start_sim: Callable[[float], Sim]) -> None:
    sim = start_sim(10.0)
    with sim.pilot() as pilot:
        _fly_up(pilot)
        x, y, alt = pilot.position_map()
        assert math.hypot(x, y) < 0.5 and alt == pytest.approx(10.0, abs=0.5)
        pilot.goto(24.0, 32.0, 10.0)  # 40 m from the take-off point
        pilot.wait_arrival(24.0, 32.0, tol=1.0, timeout=15.0)
        x, y, alt = pilot.position_map()
        assert math.hypot(x - 24.0, y - 32.0) <= 1.0 and alt == pytest.approx(10.0, abs=0.5)
        battery = pilot.battery_remaining()
        assert battery is not None and 90.0 < battery <= 100.0
        pilot.land()
        assert pilot.mode == "LAND"
        pilot.wait_landed(timeout=20.0)
        assert not pilot.armed and pilot.position_map()[2] == pytest.approx(0.0, abs=0.3)
        assert pilot.link_ok
        latencies = [t.latency_s for t in pilot.timings]
        assert latencies and all(t is not None and t < 0.05 for t in latencies)
        assert any(line.text == "Arming motors" for line in pilot.statustexts)


@pytest.mark.timeout(30)
def test_refusals_before_ready_carry_the_vehicle_reason(
    start_sim: Callable[[float], Sim],
) -> None:
    sim = start_sim(0.2)  # the 2 s simulated boot lasts 10 s: long enough to be early
    with sim.pilot() as pilot:
        with pytest.raises(ArmRefused) as refused:
            pilot.arm()
        assert refused.value.reason.startswith("Arm: ")
        with pytest.raises(CommandRejected, match="requires position"):
            pilot.set_mode("GUIDED")
        with pytest.raises(TargetIgnored, match="GUIDED"):
            pilot.goto(10.0, 0.0, 10.0)
        assert not pilot.armed and pilot.mode == "STABILIZE"


@pytest.mark.timeout(30)
def test_killing_the_vehicle_mid_flight_raises_link_lost(
    start_sim: Callable[[float], Sim],
) -> None:
    sim = start_sim(10.0)
    with sim.pilot() as pilot:
        _fly_up(pilot)
        pilot.goto(0.0, 3000.0, 10.0)
        killer = threading.Timer(0.5, sim.proc.kill)
        killer.start()
        t = time.monotonic()
        with pytest.raises(LinkLost):
            pilot.wait_arrival(0.0, 3000.0, timeout=20.0)
        assert time.monotonic() - t < 4.0
        assert not pilot.link_ok
        killer.join()


@pytest.mark.timeout(30)
def test_a_silent_vehicle_is_a_lost_link(start_sim: Callable[[float], Sim]) -> None:
    sim = start_sim(10.0)
    with sim.pilot(link_timeout_s=1.5) as pilot:
        pilot.wait_ready(10.0)
        sim.proc.send_signal(signal.SIGSTOP)  # the socket stays open; the vehicle goes quiet
        t = time.monotonic()
        with pytest.raises(LinkLost, match="no HEARTBEAT"):
            pilot.wait_arrival(1000.0, 0.0, timeout=20.0)  # waits on position telemetry
        assert 1.0 < time.monotonic() - t < 4.0 and not pilot.link_ok
