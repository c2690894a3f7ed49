"""Feasibility as the service uses it with a drone attached: the candidates from the drone's
real state (``drone_intercepts`` over drone/feasibility.py), the helper state the dispatcher
derives from its Pilot (``DroneDispatcher.helper_state``: none when there is no link or the
drone is busy, so no candidates), ``DroneDispatcher.status`` (GET /drone's document), and the
battery telemetry of a very small battery.  Pure: no processes, no sockets."""

from __future__ import annotations

import math
from typing import Any

import pytest
from factories import a_decision
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from coordinator.decide.normalise import candidate_lattice, drone_intercepts
from coordinator.service.dispatcher import CLIMB_MPS, DroneConfig, DroneDispatcher
from coordinator.service.store import Decision
from drone.client.mapframe import MapFrame
from drone.client.pilot import PilotConfig, PilotError
from drone.feasibility import DroneState
from drone.frames import Geodetic
from drone.vehicle import telemetry
from drone.vehicle.copter import Vehicle
from robots.model.motion import Plan

# A 60 m straight path 30 m north of the drone's home, 1 m steps; the robot at 1 m/s.
PLAN = Plan.from_waypoints([[10.0, 30.0], [70.0, 30.0]])


def helper(**kw: Any) -> DroneState:
    base: dict[str, Any] = {
        "position": (0.0, 0.0),
        "home": (0.0, 0.0),
        "cruise_speed_mps": 5.0,
        "battery_left_s": 1200.0,
        "takeoff_overhead_s": 0.0,
        "reserve_s": 60.0,
        "wait_in_air": True,
    }
    return DroneState(**{**base, **kw})


def test_drone_intercepts_reachable_steps_only() -> None:
    out = drone_intercepts(PLAN, 0, 1.0, helper(), max_candidates=1000)
    steps = [i.step for i in out]
    assert steps and all(0 < s < PLAN.m for s in steps)
    # Each kept step: the drone reaches p_l no later than the robot reaches step l.
    for i in out:
        p = PLAN.points[i.step]
        assert i.flight_s == pytest.approx(math.hypot(p[0], p[1]) / 5.0)
        assert i.flight_s <= i.step * PLAN.step_length / 1.0
    # p_0 … p_6 are ≥ 30 m (6 s) away and the robot is there within 6 s: too late.
    assert min(steps) > 6
    # The same steps from a drone already above the path: every future step is in time.
    near = drone_intercepts(PLAN, 0, 1.0, helper(position=(10.0, 30.0)), max_candidates=1000)
    assert [i.step for i in near] == list(range(1, PLAN.m))


def test_drone_intercepts_too_late_when_the_robot_is_fast_or_the_takeoff_long() -> None:
    assert drone_intercepts(PLAN, 0, 100.0, helper(), max_candidates=1000) == []
    slow_start = drone_intercepts(
        PLAN, 0, 1.0, helper(takeoff_overhead_s=1000.0), max_candidates=1000
    )
    assert slow_start == []
    # Past the end of the plan there is nothing left to serve.
    assert drone_intercepts(PLAN, PLAN.m - 1, 1.0, helper(), max_candidates=1000) == []


def test_drone_intercepts_battery_too_low() -> None:
    # Hovering on station until the robot arrives counts: the late steps cost more.
    full = drone_intercepts(PLAN, 0, 1.0, helper(), max_candidates=1000)
    some = drone_intercepts(PLAN, 0, 1.0, helper(battery_left_s=120.0), max_candidates=1000)
    assert 0 < len(some) < len(full)
    assert max(i.step for i in some) < max(i.step for i in full)
    assert drone_intercepts(PLAN, 0, 1.0, helper(battery_left_s=60.0), max_candidates=1000) == []
    # Thinned to the plan's lattice of max_candidates steps: the same steps from any step.
    thin = drone_intercepts(PLAN, 0, 1.0, helper(), max_candidates=5)
    lattice = candidate_lattice(PLAN.m, 5)
    assert thin and [i.step for i in thin] == [i.step for i in full if i.step in lattice]
    later = drone_intercepts(PLAN, 7, 1.0, helper(), max_candidates=5)
    assert {i.step for i in later} <= set(lattice)


class FakePilot:
    """What helper_state/status read from a :class:`~drone.client.pilot.Pilot`."""

    def __init__(self, config: PilotConfig) -> None:
        self.config = config
        self.link_ok = True
        self.mode = "GUIDED"
        self.armed = False
        self.pos: tuple[float, float, float] | None = (3.0, 4.0, 0.0)
        self.pct: float | None = 50.0
        #: HOME_POSITION as heard (None: not yet; the configured home holds).
        self.home: Geodetic | None = None

    def position_map(self) -> tuple[float, float, float]:
        if self.pos is None:
            raise PilotError("no position yet")
        return self.pos

    def battery_remaining(self) -> float | None:
        return self.pct

    def close(self) -> None:
        self.link_ok = False


def unlinked(config: PilotConfig) -> Any:
    raise PilotError("no HEARTBEAT within 2 s")


CONFIG = DroneConfig(
    url="tcp:127.0.0.1:1",
    frame=MapFrame(Geodetic(-35.363261, 149.165230, 584.0)),
    home=(1.0, 2.0),
    cruise_mps=5.0,
    takeoff_alt=10.0,
    battery_s=1200.0,
    reserve_s=60.0,
    overhead_s=10.0,
)


def connected() -> tuple[DroneDispatcher, FakePilot]:
    pilots: list[FakePilot] = []

    def factory(config: PilotConfig) -> Any:
        pilots.append(FakePilot(config))
        return pilots[-1]

    d = DroneDispatcher(CONFIG, pilot_factory=factory)
    assert d._try_connect() is not None  # the link, as the dispatcher thread opens it
    return d, pilots[0]


def decision() -> Decision:
    return a_decision(step=20)


def test_helper_state_from_the_drone_on_the_ground_and_in_the_air() -> None:
    d, pilot = connected()
    h = d.helper_state()
    assert h is not None
    assert h.position == (3.0, 4.0) and h.home == (1.0, 2.0) and h.cruise_speed_mps == 5.0
    assert h.battery_left_s == pytest.approx(600.0)  # 50 % of 1200 s
    assert h.takeoff_overhead_s == pytest.approx(10.0 + 10.0 / CLIMB_MPS)  # landed: a climb
    assert h.reserve_s == 60.0 and h.wait_in_air
    pilot.pos, pilot.armed, pilot.pct = (3.0, 4.0, 10.0), True, 5.0
    h = d.helper_state()
    assert h is not None and h.takeoff_overhead_s == pytest.approx(10.0)  # already up
    assert h.battery_left_s == pytest.approx(60.0)
    # A battery no better than the reserve leaves no candidate at all.
    assert drone_intercepts(PLAN, 0, 1.0, h, max_candidates=15) == []
    pilot.pct = None  # no battery report yet: a full battery is assumed
    h = d.helper_state()
    assert h is not None and h.battery_left_s == pytest.approx(1200.0)


def test_no_link_no_position_or_busy_means_no_helper() -> None:
    assert DroneDispatcher(CONFIG, pilot_factory=unlinked).helper_state() is None  # never linked
    d, pilot = connected()
    pilot.pos = None
    assert d.helper_state() is None
    pilot.pos = (0.0, 0.0, 0.0)
    assert d.helper_state() is not None
    d.dispatch(decision(), lambda *_: None)  # queued, not started (no thread): busy
    assert d.helper_state() is None
    d2, pilot2 = connected()
    pilot2.link_ok = False
    assert d2.helper_state() is None


DRONE_KEYS = {"id", "url", "link", "link_error", "mode", "armed", "position", "battery_pct", "job"}


def test_status_document_with_and_without_a_link() -> None:
    none = DroneDispatcher(CONFIG, pilot_factory=unlinked).status()
    assert set(none) == DRONE_KEYS
    assert none["link"] is False and none["link_error"] and none["position"] is None
    assert none["mode"] is None and none["armed"] is None and none["job"] is None
    d, pilot = connected()
    up = d.status()
    assert up == {
        "id": "d1",
        "url": CONFIG.url,
        "link": True,
        "link_error": None,
        "mode": "GUIDED",
        "armed": False,
        "position": {"x": 3.0, "y": 4.0, "alt": 0.0},
        "battery_pct": 50.0,
        "job": None,
    }
    pilot.link_ok = False
    assert d.status()["link"] is False and d.status()["position"] is None


def test_battery_telemetry_of_a_tiny_battery_still_packs() -> None:
    # 3300 mAh over 8 s of flight is ~1485 A: more than the int16 cA fields hold.
    v = Vehicle(Geodetic(-35.363261, 149.165230, 584.0), battery_capacity_s=8.0)
    v.armed, v.landed = True, False  # in flight: the full hover current
    assert v.battery_current_a > 327.67
    mav = mavlink.MAVLink(None)
    for build in (telemetry.sys_status, telemetry.battery_status):
        msg = build(v, 0.0)
        msg.pack(mav)
        assert msg.current_battery == 32767
