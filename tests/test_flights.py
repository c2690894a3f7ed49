"""The flight planner's glue in the service (docs/model.md §13): a drone's availability and
charging (``flights.availability``), free, busy and charging drones as the planner sees them
(``planner_drone``), the fleet's candidates (``planner_candidates``), the fleet of
dispatchers behind one contract (``DroneFleet``) and ``Decisions.plan_flights`` in process —
a fake dispatcher with fixed drone states, robots fed to the fleet state, scores set by hand.
No bus, no vehicle, no thread."""

from __future__ import annotations

import json
import math
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from factories import a_decision

from coordinator.decide.normalise import Scored, choose
from coordinator.decide.planner import Drone
from coordinator.decide.scoring import RobotScores
from coordinator.service.decisions import Decisions
from coordinator.service.dispatcher import DroneConfig, DroneDispatcher
from coordinator.service.drones import DroneFleet, UnknownDrone
from coordinator.service.fleet import FleetState, RobotView, TrackedPlan
from coordinator.service.flights import (
    HOME_TOL_M,
    availability,
    planner_candidates,
    planner_drone,
)
from coordinator.service.outcomes import Outcomes
from coordinator.service.shared import BaseDispatcher, HelperView, Shared
from coordinator.service.store import Decision, Store
from coordinator.settings import CoordinatorSettings
from drone.client.mapframe import MapFrame
from drone.client.pilot import PilotConfig
from drone.feasibility import DroneState
from drone.frames import Geodetic
from robots.model.costmap import CostMap
from robots.model.motion import MotionNoise, Plan
from robots.wire.protocol import (
    BeliefMsg,
    CandidateScore,
    DecisionStatus,
    Keys,
    KindScores,
    NoiseMsg,
    PlanMsg,
)

pytestmark = [pytest.mark.unit, pytest.mark.usefixtures("no_voa_environment")]

Q = [[0.01, 0.0], [0.0, 0.01]]


def state(**kw: Any) -> DroneState:
    base: dict[str, Any] = {
        "position": (0.0, 0.0),
        "home": (0.0, 0.0),
        "cruise_speed_mps": 10.0,
        "battery_left_s": 1200.0,
        "takeoff_overhead_s": 4.0,
        "reserve_s": 60.0,
        "wait_in_air": True,
        "landed": False,
    }
    return DroneState(**(base | kw))


def settings(**kw: Any) -> CoordinatorSettings:
    base: dict[str, Any] = {"helper_battery_s": 1200.0, "threshold": 0.1}
    return CoordinatorSettings(**(base | kw))


# --- availability ------------------------------------------------------------------------------


def test_a_landed_drone_at_home_below_the_recharge_level_charges_to_full() -> None:
    s = settings(helper_charge_rate=5.0, helper_recharge_pct=50.0)
    # 300 s of 1200 s: 25 %, 75 points to go at 5 % per minute = 15 min.
    a = availability(state(battery_left_s=300.0, landed=True), s)
    assert a.charging
    assert a.from_s == pytest.approx(60.0 * (100.0 - 25.0) / 5.0) == pytest.approx(900.0)
    assert a.battery_s == 1200.0
    # Anywhere within 2 m of home is on the charger.
    near = state(battery_left_s=300.0, landed=True, position=(1.2, 1.5), home=(0.0, 0.0))
    assert math.dist(near.position, near.home) <= HOME_TOL_M
    assert availability(near, s).charging
    # Another capacity: the percentage is of helper_battery_s.
    b = availability(
        state(battery_left_s=100.0, landed=True),
        settings(helper_battery_s=400.0, helper_charge_rate=10.0),
    )
    assert b.charging and b.from_s == pytest.approx(60.0 * 75.0 / 10.0) and b.battery_s == 400.0


@pytest.mark.parametrize(
    ("why", "kw", "rate"),
    [
        ("in the air", {"landed": False}, 5.0),
        ("away from home", {"position": (2.5, 0.0)}, 5.0),
        ("no charge rate", {}, 0.0),
        ("above the recharge level", {"battery_left_s": 700.0}, 5.0),
        ("at the recharge level exactly", {"battery_left_s": 600.0}, 5.0),
    ],
)
def test_otherwise_a_drone_is_available_now_with_its_own_battery(
    why: str, kw: dict[str, Any], rate: float
) -> None:
    st = state(**({"battery_left_s": 300.0, "landed": True} | kw))
    a = availability(st, settings(helper_charge_rate=rate, helper_recharge_pct=50.0))
    assert not a.charging, why
    assert a.from_s == 0.0 and a.battery_s == st.battery_left_s


# --- robots as the fleet state holds them ------------------------------------------------------

#: Straight plans along y = const, 1 m steps (points[k] = (k, y)); the robots at 0.5 m/s: 2 s
#: a step.
SPEED = 0.5
STEP_S = 1.0 / SPEED


def plan_msg(rid: str, y: float, plan_id: str | None = None) -> PlanMsg:
    return PlanMsg(
        robot_id=rid,
        plan_id=plan_id or f"{rid}-p",
        waypoints=[[0.0, y], [60.0, y]],
        step_length=1.0,
        noise=NoiseMsg(q=Q),
        speed=SPEED,
    )


def belief_msg(rid: str, step: int, y: float, seq: int = 1) -> BeliefMsg:
    return BeliefMsg(
        robot_id=rid,
        plan_id=f"{rid}-p",
        seq=seq,
        stamp=0.0,
        step=step,
        mean=(float(step), y),
        cov=Q,
    )


def view(rid: str, step: int, y: float = 10.0) -> RobotView:
    msg = plan_msg(rid, y)
    tracked = TrackedPlan(
        msg, Plan.from_waypoints(msg.waypoints, msg.step_length), MotionNoise(np.asarray(Q))
    )
    return RobotView(rid, True, tracked, belief_msg(rid, step, y), last_change=1.0)


def scores(
    rid: str, belief: BeliefMsg, cands: dict[str, Sequence[tuple[int, float | None]]]
) -> RobotScores:
    """``rid``'s scores of ``belief``: per kind (step, score) pairs, VOA = 10 × score."""
    kinds: dict[Any, KindScores] = {
        kind: KindScores(
            expected_cost=10.0,
            path_length=60.0,
            candidates=tuple(
                CandidateScore(step=l, flight_s=1.0, voa=10.0 * (s or 0.0), score=s)
                for l, s in pairs
            ),
        )
        for kind, pairs in cands.items()
    }
    return RobotScores(rid, belief.plan_id, belief, 0.0, kinds)


# --- planner_drone -----------------------------------------------------------------------------


def test_a_free_drone_is_planned_from_where_it_is_and_can_be_sent() -> None:
    st = state(position=(12.0, 5.0), home=(0.0, 0.0), battery_left_s=800.0, takeoff_overhead_s=7.0)
    planned = planner_drone(HelperView("d2", st), settings(), None)
    assert planned == (
        Drone("d2", (12.0, 5.0), (0.0, 0.0), 10.0, 800.0, 60.0, 7.0, 0.0, True),
        True,
    )


def test_a_charging_drone_is_planned_from_home_once_full_and_is_not_sent() -> None:
    st = state(position=(1.0, 1.0), home=(0.0, 0.0), battery_left_s=240.0, landed=True)
    planned = planner_drone(HelperView("d1", st), settings(helper_charge_rate=4.0), None)
    assert planned is not None
    drone, sendable = planned
    assert not sendable
    assert drone.position == (0.0, 0.0) and drone.home == (0.0, 0.0)
    assert drone.available_from_s == pytest.approx(60.0 * (100.0 - 20.0) / 4.0)
    assert drone.battery_s == 1200.0 and drone.id == "d1"


@pytest.mark.parametrize(
    ("position", "expect_from"),
    [
        # 20 m from the intercept (20, 10): 2 s of flight; the robot is 15 steps (30 s) away.
        ((20.0, -10.0), 30.0),
        # 500 m away: 50 s of flight, longer than the robot's 30 s.
        ((20.0, 510.0), 50.0),
    ],
)
def test_a_busy_drone_is_planned_from_its_jobs_intercept_once_the_robot_is_there(
    position: tuple[float, float], expect_from: float
) -> None:
    job = a_decision(step=20, robot_id="r1")
    robot = view("r1", step=5, y=10.0)
    st = state(position=position, home=(3.0, 4.0), battery_left_s=900.0, takeoff_overhead_s=9.0)
    planned = planner_drone(HelperView("d1", st, job), settings(), robot)
    assert planned is not None
    drone, sendable = planned
    wait = (20 - 5) * STEP_S
    to_target = math.dist(position, (20.0, 10.0)) / 10.0
    assert max(wait, to_target) == pytest.approx(expect_from)
    assert not sendable
    assert drone.position == (20.0, 10.0) and drone.home == (3.0, 4.0)
    assert drone.available_from_s == pytest.approx(expect_from)
    assert drone.battery_s == pytest.approx(900.0 - expect_from)
    assert drone.takeoff_overhead_s == 0.0  # in the air already
    assert drone.reserve_s == 60.0 and drone.speed == 10.0 and drone.wait_in_air


def test_a_drone_without_state_or_its_jobs_robot_is_left_out() -> None:
    assert planner_drone(HelperView("d1", None), settings(), None) is None
    job = a_decision(step=20, robot_id="r1")
    assert planner_drone(HelperView("d1", None, job), settings(), view("r1", 5)) is None
    assert planner_drone(HelperView("d1", state(), job), settings(), None) is None
    # The job's step beyond the robot's plan (61 steps): nowhere to plan it from.
    beyond = a_decision(step=500, robot_id="r1")
    assert planner_drone(HelperView("d1", state(), beyond), settings(), view("r1", 5)) is None


# --- planner_candidates ------------------------------------------------------------------------


def test_one_candidate_per_robot_and_step_ahead_of_the_latest_belief_above_threshold() -> None:
    v1, v2 = view("r1", step=5, y=10.0), view("r2", step=2, y=20.0)
    assert v1.belief is not None and v2.belief is not None
    # r1's scores were computed at step 3; its latest belief is at step 5.
    s1 = scores(
        "r1",
        belief_msg("r1", 3, 10.0),
        {
            "relocation": [(4, 0.9), (5, 0.9), (8, 0.6), (9, 0.2), (12, 0.1), (14, None)],
            "localization": [(8, 0.7), (9, 0.3), (11, 0.05), (15, 0.4)],
        },
    )
    s2 = scores("r2", v2.belief, {"relocation": [(2, 3.0), (6, 0.5)], "localization": [(6, 0.5)]})
    out = planner_candidates([(s1, v1), (s2, v2)], threshold=0.1)
    got = {(c.robot_id, c.step): c for c in out}
    # Steps 4, 5 (at/behind the belief), 11 (0.05), 12 (0.1: not above), 14 (None) dropped.
    assert sorted(got) == [("r1", 8), ("r1", 9), ("r1", 15), ("r2", 6)]
    assert len(out) == len(got)  # one per (robot, step)
    # The better-ranked kind kept; on a tie, the kind choose would take (name order).
    assert (got[("r1", 8)].kind, got[("r1", 8)].score) == ("localization", 0.7)
    assert (got[("r1", 9)].kind, got[("r1", 9)].score) == ("localization", 0.3)
    assert got[("r1", 15)].kind == "localization"
    assert got[("r2", 6)].kind == "localization"
    for (rid, step), c in got.items():
        v = v1 if rid == "r1" else v2
        assert v.belief is not None
        assert c.time_s == pytest.approx((step - v.belief.step) * 1.0 / SPEED)
        assert c.point == (float(step), 10.0 if rid == "r1" else 20.0)
        assert c.voa == pytest.approx(10.0 * (c.score or 0.0))
        assert c.service_s == 0.0
    # Nothing above the threshold: nothing at all.
    assert planner_candidates([(s1, v1), (s2, v2)], threshold=5.0) == []


# --- DroneFleet --------------------------------------------------------------------------------


class Pilot:
    """Just what a DroneDispatcher reads of its link while idle."""

    def __init__(self, config: PilotConfig) -> None:
        self.config = config
        self.link_ok = True
        self.armed = False
        self.home: Geodetic | None = None
        self.mode = "GUIDED"

    def position_map(self) -> tuple[float, float, float]:
        return (1.0, 2.0, 0.0)

    def battery_remaining(self) -> float | None:
        return 80.0

    def close(self) -> None:
        self.link_ok = False


FRAME = MapFrame(Geodetic(-35.363261, 149.165230, 584.0))


def linked(did: str) -> DroneDispatcher:
    config = DroneConfig(url=f"tcp:127.0.0.1:{did[1:]}", frame=FRAME, id=did)
    d = DroneDispatcher(config, pilot_factory=Pilot)  # type: ignore[arg-type]
    assert d._try_connect() is not None  # the link, as its thread would open it
    return d


Reports = list[tuple[str, DecisionStatus, str]]


def for_drone(decision: Decision, drone_id: str | None) -> Decision:
    record = decision.record.model_copy(update={"drone_id": drone_id})
    return decision.model_copy(update={"record": record})


@pytest.fixture
def pair() -> Iterator[DroneFleet]:
    fleet = DroneFleet([linked("d1"), linked("d2")])
    yield fleet
    fleet.close()  # no thread was started: closes the links only


def test_the_fleet_finds_its_drones_by_id(pair: DroneFleet) -> None:
    d1, d2 = pair.drones["d1"], pair.drones["d2"]
    assert pair.get(None) is d1 and pair.first is d1
    assert pair.get("d1") is d1 and pair.get("d2") is d2
    with pytest.raises(UnknownDrone, match=r"'d9'.*d1, d2"):
        pair.get("d9")
    assert [h.id for h in pair.helpers()] == ["d1", "d2"]
    assert all(h.state is not None and h.busy is None for h in pair.helpers())
    assert pair.first_ack is d1.first_ack is d2.first_ack
    assert pair.helper_state() == d1.helper_state()
    assert [s["id"] for s in pair.statuses()] == ["d1", "d2"]
    assert pair.status("d2")["id"] == "d2" and pair.status()["id"] == "d1"


def test_a_decision_goes_to_the_drone_its_record_names(pair: DroneFleet) -> None:
    reports: Reports = []

    def report(did: str, status: DecisionStatus, reason: str) -> None:
        reports.append((did, status, reason))

    d1, d2 = pair.drones["d1"], pair.drones["d2"]
    to_d2 = for_drone(a_decision("d-2", robot_id="r2"), "d2")
    pair.dispatch(to_d2, report)
    assert d2.busy_with() == to_d2 and d1.busy_with() is None
    unnamed = a_decision("d-0", robot_id="r0")  # stored before drones had ids: the first's
    pair.dispatch(unnamed, report)
    assert d1.busy_with() == unnamed
    assert reports == []
    helpers = {h.id: h for h in pair.helpers()}
    assert helpers["d1"].busy == unnamed and helpers["d2"].busy == to_d2


@pytest.mark.parametrize("how", ["dispatch", "resume"])
def test_a_decision_for_an_unknown_drone_fails_at_once(pair: DroneFleet, how: str) -> None:
    reports: Reports = []
    stray = for_drone(a_decision("d-7", robot_id="r7"), "d7")
    getattr(pair, how)(stray, lambda *r: reports.append(r))
    assert len(reports) == 1
    did, status, reason = reports[0]
    assert (did, status) == ("d-7", "failed") and "d7" in reason
    assert all(h.busy is None for h in pair.helpers())  # neither drone took it


def test_return_home_of_one_drone_cancels_only_its_job(pair: DroneFleet) -> None:
    d1, d2 = pair.drones["d1"], pair.drones["d2"]
    a = for_drone(a_decision("d-a", robot_id="r1"), "d1")
    b = for_drone(a_decision("d-b", robot_id="r2"), "d2")
    pair.dispatch(a, lambda *_: None)
    pair.dispatch(b, lambda *_: None)
    assert pair.return_home("x", "d2") is True
    assert d2._queued["d-b"].cancelled == "x"
    assert d1._queued["d-a"].cancelled is None
    # d2 is on its way home (no state to plan with); d1 flies on.
    helpers = {h.id: h for h in pair.helpers()}
    assert helpers["d2"].state is None and helpers["d1"].state is not None
    with pytest.raises(UnknownDrone):
        pair.return_home("x", "d9")
    # A cancellation reaches only the drone that holds the decision.
    pair.cancel("d-a", "plan changed")
    assert d1._queued["d-a"].cancelled == "plan changed"
    assert d2._queued["d-b"].cancelled == "x"


def test_a_fleet_needs_distinct_ids_and_at_least_one_drone() -> None:
    one, again = linked("d1"), linked("d1")
    try:
        with pytest.raises(ValueError, match="distinct"):
            DroneFleet([one, again])
        with pytest.raises(ValueError, match="at least one"):
            DroneFleet([])
    finally:
        one.close()
        again.close()


# --- Decisions.plan_flights in process ---------------------------------------------------------


class Drones(BaseDispatcher):
    """A dispatcher with drones of fixed states (no vehicle): what the planner reads."""

    has_drone = True

    def __init__(self, helpers: list[HelperView]) -> None:
        self.views = helpers

    def helpers(self) -> list[HelperView]:
        return list(self.views)

    def dispatch(self, decision: Decision, report: Any) -> None:
        raise AssertionError("deciding never dispatches: the recorder does")


#: Robots' plans at y = 10, 20, 30; every belief at step 2.
ROBOT_Y = {"r1": 10.0, "r2": 20.0, "r3": 30.0}
BELIEF_STEP = 2


class Service:
    """Shared + Decisions over a fleet state fed plans and beliefs, scores set by hand."""

    def __init__(self, store: Store, drones: list[HelperView], **kw: Any) -> None:
        self.settings = settings(**kw)
        keys = Keys()
        fleet = FleetState(keys)
        for rid, y in ROBOT_Y.items():
            for kind, key, msg in (
                ("plan", keys.plan(rid), plan_msg(rid, y)),
                ("belief", keys.belief(rid), belief_msg(rid, BELIEF_STEP, y)),
            ):
                payload = json.dumps(msg.model_dump(by_alias=True, mode="json")).encode()
                v = fleet.ingest(kind, key, payload, 1.0)  # type: ignore[arg-type]
                assert v.accepted, v
            fleet.set_online(rid, True, 1.0)
        self.shared = Shared(
            self.settings, store, CostMap(np.zeros((4, 4))), fleet, lambda: 10.0, Drones(drones)
        )
        self.decisions = Decisions(self.shared, Outcomes(self.shared))

    def score(self, cands: dict[str, dict[str, Sequence[tuple[int, float | None]]]]) -> None:
        for rid, per_kind in cands.items():
            belief = self.shared.fleet.belief_of(rid)
            assert belief is not None
            self.shared.scores[rid] = scores(rid, belief, per_kind)

    def candidates(self) -> list[Scored]:
        """Every scored candidate ahead of its robot's belief: what §10's choice picks from."""
        return [c for s in self.shared.scores.values() for c in s.ranked if c.step > BELIEF_STEP]


def free(did: str, position: tuple[float, float], **kw: Any) -> HelperView:
    return HelperView(did, state(position=position, home=position, **kw))


@pytest.fixture
def store(tmp_path: Path) -> Iterator[Store]:
    with Store(tmp_path / "voa.db") as s:
        yield s


STEPS = np.array([0, 1, 2, *range(8, 40)])


def random_scores(seed: int) -> dict[str, dict[str, Sequence[tuple[int, float | None]]]]:
    """Scores on a coarse grid (ties across robots, steps and kinds), some at or below the
    threshold, some behind the belief; every step ahead within reach of a drone at the origin
    (the farthest, (39, 30), 5 s of flight and 4 s of take-off; the nearest, step 8, 12 s
    away for the robot), so §10's feasibility and the flight's agree."""
    rng = np.random.default_rng(seed)
    out: dict[str, dict[str, Sequence[tuple[int, float | None]]]] = {}
    for rid in ROBOT_Y:
        out[rid] = {
            kind: [
                (int(l), float(np.round(rng.uniform(0.0, 1.0), 1)))
                for l in rng.choice(STEPS, size=6, replace=False)
            ]
            for kind in ("relocation", "localization")
        }
    return out


@pytest.mark.parametrize("seed", range(6))
def test_one_drone_one_assist_per_flight_is_the_choice_of_section_10(
    store: Store, seed: int
) -> None:
    svc = Service(store, [free("d1", (0.0, 0.0))], flight_assists=1)
    svc.score(random_scores(seed))
    expected = choose(svc.candidates(), svc.settings.threshold)
    made = svc.decisions.plan_flights(10.0)
    if expected is None:
        assert made == []
        return
    assert len(made) == 1
    d = made[0]
    assert (d.robot_id, d.kind, d.step) == (expected.robot_id, expected.kind, expected.step)
    assert d.record.choice.score == expected.score and d.record.drone_id == "d1"
    assert d.record.flight is not None and len(d.record.flight.sequence) == 1
    assert svc.shared.active[d.robot_id] is d
    assert svc.decisions.to_record.qsize() == 1


def test_a_tie_goes_to_the_lowest_robot_id_then_the_earliest_step(store: Store) -> None:
    svc = Service(store, [free("d1", (0.0, 0.0))], flight_assists=1)
    svc.score(
        {
            "r3": {"relocation": [(5, 0.9)]},
            "r2": {"relocation": [(12, 0.9), (9, 0.9)], "localization": [(9, 0.9)]},
            "r1": {"relocation": [(1, 5.0), (2, 5.0)]},  # behind or at the belief
        }
    )
    [d] = svc.decisions.plan_flights(10.0)
    assert (d.robot_id, d.step, d.kind) == ("r2", 9, "localization")


TWO_DRONE_SCORES: dict[str, dict[str, Sequence[tuple[int, float | None]]]] = {
    "r1": {"relocation": [(10, 0.9), (20, 0.5)], "localization": [(10, 0.4)]},
    "r2": {"relocation": [(12, 0.8), (6, 0.3)]},
    "r3": {"relocation": [(8, 0.7)], "localization": [(15, 0.6)]},
}


def test_two_free_drones_take_two_robots_in_one_cycle(store: Store) -> None:
    svc = Service(store, [free("d1", (0.0, 0.0)), free("d2", (0.0, 30.0))])
    svc.score(TWO_DRONE_SCORES)
    made = svc.decisions.plan_flights(10.0)
    assert len(made) == 2
    assert {d.drone_id for d in made} == {"d1", "d2"}
    assert len({d.robot_id for d in made}) == 2
    result = svc.decisions.last_plan
    assert result is not None and svc.decisions.plans == 1
    for d in made:
        flight = d.record.flight
        assert flight is not None and flight.sequence
        first = flight.sequence[0]
        assert (first.robot_id, first.kind, first.step) == (d.robot_id, d.kind, d.step)
        assert first.score == d.record.choice.score
        assert first.time_s == pytest.approx((d.step - BELIEF_STEP) * STEP_S)
        assert flight.objective >= flight.greedy_objective - 1e-9
        assert flight.objective == pytest.approx(result.objective)
        assert flight.drones == 2
        # A flight never visits a robot twice, and no two flights share one.
        assert len({v.robot_id for v in flight.sequence}) == len(flight.sequence)
        assert svc.shared.active[d.robot_id] is d
    visited = [v.robot_id for d in made for v in d.record.flight.sequence]  # type: ignore[union-attr]
    assert len(visited) == len(set(visited))
    assert svc.decisions.to_record.qsize() == 2
    # Both drones are held now: the next cycle sends neither again.
    assert svc.decisions.plan_flights(10.0) == []


def test_a_paused_service_decides_nothing(store: Store) -> None:
    svc = Service(store, [free("d1", (0.0, 0.0)), free("d2", (0.0, 30.0))])
    svc.score(TWO_DRONE_SCORES)
    svc.shared.paused = True
    assert svc.decisions.plan_flights(10.0) == []
    assert svc.decisions.decide(10.0) is None
    assert svc.shared.active == {} and svc.decisions.to_record.empty()
    assert svc.decisions.plans == 0


def test_a_charging_drone_is_not_sent(store: Store) -> None:
    # Landed at home at 25 %: charging at 5 %/min, full in 900 s — long after every candidate.
    charging = free("d1", (0.0, 0.0), battery_left_s=300.0, landed=True)
    svc = Service(store, [charging], helper_charge_rate=5.0)
    svc.score(TWO_DRONE_SCORES)
    assert svc.decisions.plan_flights(10.0) == []
    assert svc.shared.active == {}
    # Beside a free drone: only the free one goes.
    svc2 = Service(store, [charging, free("d2", (0.0, 30.0))], helper_charge_rate=5.0)
    svc2.score(TWO_DRONE_SCORES)
    made = svc2.decisions.plan_flights(10.0)
    assert [d.drone_id for d in made] == ["d2"]
    # The same drone without a charge rate configured flies with what it has.
    svc3 = Service(store, [charging], helper_charge_rate=0.0)
    svc3.score(TWO_DRONE_SCORES)
    assert [d.drone_id for d in svc3.decisions.plan_flights(10.0)] == ["d1"]
