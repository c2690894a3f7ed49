"""Taking back a decision in flight (issue 10), without processes: :func:`take_back`'s rules,
and :class:`DroneDispatcher` on its own thread flying a fake pilot for a fake fleet — a
decision reloaded after a coordinator restart, and a link that drops and comes back (or
does not) while a job is in flight."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import pytest
from factories import a_decision

from coordinator.service.dispatcher import (
    RESTART,
    DroneConfig,
    DroneDispatcher,
    VehicleState,
    link_loss,
    take_back,
)
from coordinator.service.store import Decision, DecisionStatus
from drone.client.mapframe import MapFrame
from drone.client.pilot import LinkLost, PilotConfig, PilotError
from drone.frames import Geodetic
from robots.model.motion import Plan
from robots.wire.protocol import AssistMsg, BeliefMsg, PlanMsg

WAYPOINTS = [[10.0, 30.0], [70.0, 30.0]]  # 60 m, 1 m steps, 1 m/s: p_l = (10 + l, 30)
STEP = 40
TARGET = (50.0, 30.0)
CONFIG = DroneConfig(
    url="tcp:127.0.0.1:1",
    frame=MapFrame(Geodetic(-35.363261, 149.165230, 584.0)),
    reconnect_s=0.05,
    relink_s=0.5,
    robot_wait_s=0.5,
    state_wait_s=0.5,
    linger_s=0.2,
    poll_s=0.005,
)


def flying(**over: Any) -> VehicleState:
    base: dict[str, Any] = {
        "mode": "GUIDED",
        "armed": True,
        "position": (30.0, 30.0, 10.0),
        "battery_pct": 90.0,
    }
    return VehicleState(**(base | over))


def verdict(
    vehicle: VehicleState,
    robot: tuple[int, bool] = (10, False),
    phase: str = "en_route",
    kind: str = "relocation",
    why: Any = RESTART,
) -> tuple[str, str]:
    return take_back(phase, kind, STEP, robot, TARGET, 1.0, vehicle, CONFIG, why)


# --- the rules -------------------------------------------------------------------------------


def test_on_the_job_and_in_time_is_resumed_toward_the_same_intercept() -> None:
    status, reason = verdict(flying())
    assert status == "en_route"
    assert reason == (
        "resumed after coordinator restart: GUIDED at (30.0, 30.0, 10.0), flying on to (50.0, 30.0)"
    )
    # Already over p_l with the robot one step short of it: still in time.
    assert verdict(flying(position=(50.0, 30.0, 10.0)), robot=(STEP - 1, False))[0] == "en_route"
    # "dispatched" but already climbing in GUIDED: taken on as well.
    assert verdict(flying(position=(0.0, 0.0, 3.0)), phase="dispatched")[0] == "en_route"


@pytest.mark.parametrize(
    "vehicle",
    [
        flying(mode="RTL"),
        flying(mode="LAND"),
        flying(armed=False),
        flying(position=(30.0, 30.0, 0.1)),  # GUIDED and armed, but on the ground
        flying(mode=None),
    ],
    ids=["rtl", "land", "disarmed", "landed", "no-mode"],
)
def test_a_drone_doing_something_else_fails_the_job(vehicle: VehicleState) -> None:
    assert verdict(vehicle) == ("failed", "coordinator restarted; drone not on the job")
    assert verdict(vehicle, phase="assisting") == (
        "failed",
        "coordinator restarted; drone not on the job",
    )


def test_a_robot_past_the_step_cancels_the_job() -> None:
    passed = ("cancelled", f"coordinator restarted; robot passed step {STEP}")
    # Relocation places the robot at p_l as it counts step l: step l itself is too late.
    assert verdict(flying(), robot=(STEP, False)) == passed
    assert verdict(flying(), robot=(STEP - 1, True)) == passed
    assert verdict(flying(mode="RTL"), robot=(STEP + 5, False)) == passed
    # Localization may still be served at the robot's own step, unless it is correcting.
    assert verdict(flying(position=(50.0, 30.0, 10.0)), (STEP, False), kind="localization") == (
        "en_route",
        "resumed after coordinator restart: GUIDED at (50.0, 30.0, 10.0), "
        "flying on to (50.0, 30.0)",
    )
    assert verdict(flying(), (STEP, True), kind="localization") == passed


def test_an_intercept_out_of_reach_fails_with_what_is_missing() -> None:
    # 40 m to fly at 5 m/s (8 s) and the robot there in 5 s.
    status, reason = verdict(flying(position=(10.0, 30.0, 10.0)), robot=(STEP - 5, False))
    assert status == "failed"
    assert (
        reason
        == f"coordinator restarted; p_{STEP} out of reach in time (8 s to fly, robot there in 5 s)"
    )
    # 1200 s of flight at 5 %: 60 s, no more than the reserve.
    status, reason = verdict(flying(battery_pct=5.0))
    assert (status, reason) == (
        "failed",
        f"coordinator restarted; not enough battery left for p_{STEP} and home",
    )


def test_assisting_on_the_job_is_resumed_over_the_point_whatever_the_robot_step() -> None:
    over = flying(position=(50.0, 30.0, 10.0))
    for robot in [(STEP - 3, False), (STEP, False), (STEP + 1, False)]:
        status, reason = verdict(over, robot=robot, phase="assisting")
        assert status == "assisting"
        assert (
            reason
            == f"resumed after coordinator restart: GUIDED at (50.0, 30.0, 10.0), over p_{STEP}"
        )


def test_after_a_dropped_link_the_reasons_say_so() -> None:
    why = link_loss("the vehicle closed the connection")
    status, reason = verdict(flying(), why=why)
    assert status == "en_route"
    assert reason.startswith("resumed after drone link loss (the vehicle closed the connection): ")
    assert verdict(flying(mode="RTL"), why=why) == (
        "failed",
        "drone link lost (the vehicle closed the connection) and back; drone not on the job",
    )


# --- the dispatcher, on its thread, with a fake pilot ---------------------------------------


class FakePilot:
    """A vehicle that does what it is told at once: ``goto`` puts it on the target."""

    def __init__(self, config: PilotConfig, vehicle: VehicleState) -> None:
        self.config = config
        self.link_ok = True
        self.mode: str | None = vehicle.mode
        self.armed = vehicle.armed
        self.pos = vehicle.position
        self.pct = vehicle.battery_pct
        #: HOME_POSITION as heard (None: not yet; the configured home holds).
        self.home: Geodetic | None = None
        self.timings: list[Any] = []
        self.calls: list[str] = []
        #: Called after each goto (a test's hook, e.g. to drop the link on the way).
        self.after_goto: Callable[[FakePilot], None] | None = None

    def position_map(self) -> tuple[float, float, float]:
        if not self.link_ok:
            raise LinkLost("closed")
        return self.pos

    def battery_remaining(self) -> float | None:
        return self.pct

    def set_mode(self, name: str) -> None:
        self.calls.append(f"mode {name}")
        self.mode = name

    def wait_ready(self, timeout: float = 0.0) -> None:
        pass

    def arm(self) -> None:
        self.calls.append("arm")
        self.armed = True

    def takeoff(self, alt: float) -> None:
        self.calls.append("takeoff")
        self.pos = (self.pos[0], self.pos[1], alt)

    def goto(self, x: float, y: float, alt: float) -> None:
        if not self.link_ok:
            raise LinkLost("closed")
        self.calls.append(f"goto {x:g} {y:g}")
        if self.after_goto is not None:
            self.after_goto(self)
            return
        self.pos = (x, y, alt)

    def rtl(self) -> None:
        self.calls.append("rtl")
        self.mode = "RTL"

    def close(self) -> None:
        self.link_ok = False


class FakeFleet:
    """One robot on ``WAYPOINTS`` at ``step``; an assist for it resets its belief (a
    relocation: zero covariance at step l)."""

    def __init__(self, step: int, online: bool = True) -> None:
        self.online = online
        self.plan = PlanMsg(
            schema="voa.plan/1",
            robot_id="r1",
            plan_id="p1",
            waypoints=WAYPOINTS,
            noise={"q": [[0.2, 0.0], [0.0, 0.2]]},
        )
        self.belief: BeliefMsg | None = self._belief(step, 0.2 * step)
        self.assists: list[AssistMsg] = []

    @staticmethod
    def _belief(step: int, var: float) -> BeliefMsg:
        point = Plan.from_waypoints(WAYPOINTS).points[step]
        return BeliefMsg(
            schema="voa.belief/1",
            robot_id="r1",
            plan_id="p1",
            seq=step,
            stamp=float(step),
            step=step,
            mean=(float(point[0]), float(point[1])),
            cov=((var, 0.0), (0.0, var)),
        )

    def belief_of(self, robot_id: str) -> BeliefMsg | None:
        return self.belief if self.online else None

    def plan_of(self, robot_id: str) -> PlanMsg | None:
        return self.plan if self.online else None

    def is_online(self, robot_id: str) -> bool:
        return self.online

    def send_assist(self, msg: AssistMsg) -> None:
        self.assists.append(msg)
        self.belief = self._belief(msg.step, 0.0)


class Reports:
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.items: list[tuple[DecisionStatus, str]] = []

    def __call__(self, decision_id: str, status: DecisionStatus, reason: str) -> None:
        with self.lock:
            self.items.append((status, reason))

    def wait_end(self, timeout: float = 5.0) -> list[tuple[DecisionStatus, str]]:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self.lock:
                if self.items and self.items[-1][0] in ("completed", "failed", "cancelled"):
                    return list(self.items)
            time.sleep(0.01)
        raise AssertionError(f"the job did not end: {self.items}")


def decision(status: DecisionStatus) -> Decision:
    return a_decision(step=STEP, status=status)


@contextmanager
def dispatcher(
    fleet: FakeFleet,
    *vehicles: VehicleState | None,
    first_goto: Callable[[FakePilot], None] | None = None,
) -> Iterator[tuple[DroneDispatcher, list[FakePilot]]]:
    """A dispatcher (not started) whose successive links reach ``vehicles`` in turn (None: no
    vehicle answers; the last one answers from then on); ``first_goto`` hooks the first
    link's first goto."""
    pilots: list[FakePilot] = []
    opened = [0]

    def factory(config: PilotConfig) -> Any:
        v = vehicles[min(opened[0], len(vehicles) - 1)]
        opened[0] += 1
        if v is None:
            raise PilotError("no HEARTBEAT within 2 s")
        pilots.append(FakePilot(config, v))
        if len(pilots) == 1:
            pilots[0].after_goto = first_goto
        return pilots[-1]

    d = DroneDispatcher(CONFIG, pilot_factory=factory)
    d.bind(fleet)
    try:
        yield d, pilots
    finally:
        d.close()


def test_a_reloaded_decision_en_route_is_resumed_and_completed() -> None:
    fleet, reports = FakeFleet(step=10), Reports()
    with dispatcher(fleet, flying()) as (d, pilots):
        d.resume(decision("en_route"), reports)
        assert d.helper_state() is None  # the helper is held until the job is settled
        d.start()
        items = reports.wait_end()
    assert [s for s, _ in items] == ["en_route", "assisting", "completed"]
    assert items[0][1].startswith("resumed after coordinator restart: GUIDED at (30.0, 30.0")
    # Straight on to p_l: no mode change, no arming, no take-off, no RTL first.
    assert pilots[0].calls[0] == f"goto {TARGET[0]:g} {TARGET[1]:g}"
    assert not {"arm", "takeoff", "rtl", "mode GUIDED"} & set(pilots[0].calls)
    assert [a.step for a in fleet.assists] == [STEP]


def test_a_reloaded_decision_whose_drone_went_home_fails_and_frees_the_helper() -> None:
    fleet, reports = FakeFleet(step=10), Reports()
    with dispatcher(fleet, flying(mode="RTL")) as (d, pilots):
        d.resume(decision("en_route"), reports)
        d.start()
        assert reports.wait_end() == [("failed", "coordinator restarted; drone not on the job")]
        deadline = time.monotonic() + 2
        while d.helper_state() is None and time.monotonic() < deadline:
            time.sleep(0.01)
        assert d.helper_state() is not None
    assert "goto" not in " ".join(pilots[0].calls) and fleet.assists == []


def test_a_reloaded_decision_waits_for_its_robot_then_cancels_if_it_stays_offline() -> None:
    fleet, reports = FakeFleet(step=10, online=False), Reports()
    with dispatcher(fleet, flying()) as (d, _):
        d.resume(decision("assisting"), reports)
        t0 = time.monotonic()
        d.start()
        assert reports.wait_end() == [("cancelled", "robot offline")]
        assert time.monotonic() - t0 >= CONFIG.robot_wait_s


def test_a_robot_heard_late_after_the_restart_is_still_served() -> None:
    fleet, reports = FakeFleet(step=10, online=False), Reports()
    with dispatcher(fleet, flying()) as (d, _):
        d.resume(decision("en_route"), reports)
        d.start()
        time.sleep(CONFIG.robot_wait_s / 3)
        fleet.online = True
        assert [s for s, _ in reports.wait_end()] == ["en_route", "assisting", "completed"]


def test_a_reloaded_proposed_decision_is_flown_afresh() -> None:
    fleet, reports = FakeFleet(step=10), Reports()
    landed = flying(mode="STABILIZE", armed=False, position=(0.0, 0.0, 0.0))
    with dispatcher(fleet, landed) as (d, pilots):
        d.resume(decision("proposed"), reports)
        d.start()
        items = reports.wait_end()
    assert [s for s, _ in items] == ["dispatched", "en_route", "assisting", "completed"]
    assert items[0][1] == "the drone took the job after a coordinator restart"
    assert pilots[0].calls[:3] == ["mode GUIDED", "arm", "takeoff"]


def test_no_link_after_a_restart_fails_the_reloaded_decision_in_bounded_time() -> None:
    fleet, reports = FakeFleet(step=10), Reports()
    with dispatcher(fleet, None) as (d, _):
        d.resume(decision("en_route"), reports)
        t0 = time.monotonic()
        d.start()
        items = reports.wait_end()
        assert time.monotonic() - t0 < CONFIG.relink_s + 1.0
    assert items == [
        ("failed", "coordinator restarted; no link to the drone: no HEARTBEAT within 2 s")
    ]


#: How the dispatcher's watch loop words a link gone silent or closed.
WATCHED = "no HEARTBEAT from the vehicle (or the link closed)"


def _drop_link(pilot: FakePilot) -> None:
    pilot.after_goto = None
    pilot.link_ok = False  # the vehicle flies on; only the link is gone


def test_a_link_that_drops_en_route_and_comes_back_resumes_the_job() -> None:
    fleet, reports = FakeFleet(step=10), Reports()
    landed = flying(mode="STABILIZE", armed=False, position=(0.0, 0.0, 0.0))
    back = flying(position=(25.0, 28.0, 10.0))  # still GUIDED, on its way
    with dispatcher(fleet, landed, None, back, first_goto=_drop_link) as (d, pilots):
        d.dispatch(decision("proposed"), reports)
        d.start()
        items = reports.wait_end()
    statuses = [s for s, _ in items]
    assert statuses == ["dispatched", "en_route", "en_route", "assisting", "completed"]
    assert items[2][1] == (
        f"resumed after drone link loss ({WATCHED}): GUIDED at (25.0, 28.0, 10.0), "
        "flying on to (50.0, 30.0)"
    )
    assert len(pilots) == 2 and pilots[1].calls == [f"goto {TARGET[0]:g} {TARGET[1]:g}"]


def test_a_link_that_comes_back_to_a_drone_off_the_job_ends_the_job() -> None:
    fleet, reports = FakeFleet(step=10), Reports()
    landed = flying(mode="STABILIZE", armed=False, position=(0.0, 0.0, 0.0))
    rebooted = flying(mode="STABILIZE", armed=False, position=(0.0, 0.0, 0.0))
    with dispatcher(fleet, landed, rebooted, first_goto=_drop_link) as (d, _):
        d.dispatch(decision("proposed"), reports)
        d.start()
        items = reports.wait_end()
    assert items[-1] == ("failed", f"drone link lost ({WATCHED}) and back; drone not on the job")


def test_a_link_that_stays_down_fails_the_job_after_relink_s() -> None:
    fleet, reports = FakeFleet(step=10), Reports()
    landed = flying(mode="STABILIZE", armed=False, position=(0.0, 0.0, 0.0))
    dropped: list[float] = []

    def drop(pilot: FakePilot) -> None:
        dropped.append(time.monotonic())
        _drop_link(pilot)

    with dispatcher(fleet, landed, None, first_goto=drop) as (d, _):
        d.dispatch(decision("proposed"), reports)
        d.start()
        items = reports.wait_end()
        ended = time.monotonic()
    assert items[-1] == ("failed", f"drone link lost: {WATCHED}")
    assert [s for s, _ in items] == ["dispatched", "en_route", "failed"]
    # Waited for the link to come back, but not much longer.
    assert CONFIG.relink_s <= ended - dropped[0] < CONFIG.relink_s + 1.0
