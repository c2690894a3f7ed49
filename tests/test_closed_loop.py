"""The closed loop on 127.0.0.1: ``voa router`` + ``voa drone-sim`` + ``voa coordinator
--mavlink`` + ``voa robot``.  A decision is flown by the drone over MAVLink, the assist reaches
the robot, its belief resets, and the record holds the whole status history and the realised
outcome.  Faults: the drone process killed mid-flight, the drone refusing to arm, the robot
killed while the drone is en route — each ends the decision with a reason and the service
carries on.

The scenario keeps decisions quick and deterministic: one robot on a 60 m straight path
20–70 m from the drone's home (map origin), relocation only, time scale 5–10.
"""

from __future__ import annotations

import json
import signal
import subprocess
import threading
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
from processes import Api, Fleet, free_port, metrics, voa, wait_for

from robots.model.motion import Plan
from robots.wire.protocol import BeliefMsg, decode

LIFECYCLE = ["proposed", "dispatched", "en_route", "assisting", "completed"]


def scenario(tmp: Path, rid: str, y: float = 30.0) -> Path:
    path = tmp / f"{rid}.json"
    robot = {"id": rid, "waypoints": [[10.0, y], [70.0, y]], "noise": {"delta_sigma": 0.2}}
    path.write_text(json.dumps({"map": "paper:0", "robots": [robot]}))
    return path


@dataclass
class Loop:
    tmp: Path
    fleet: Fleet
    api: Api
    mavlink_port: int
    time_scale: str
    stack: ExitStack
    beliefs: dict[str, list[BeliefMsg]] = field(default_factory=dict)
    lock: threading.Lock = field(default_factory=threading.Lock)
    drones: list[subprocess.Popen[bytes]] = field(default_factory=list)

    def drone(self, *extra: str) -> subprocess.Popen[bytes]:
        proc = self.stack.enter_context(
            voa(
                "drone-sim",
                "--mavlink",
                f"tcpin:127.0.0.1:{self.mavlink_port}",
                "--time-scale",
                self.time_scale,
                *extra,
                log=self.tmp / "drone.log",
            )
        )
        self.drones.append(proc)
        return proc

    def robot(self, rid: str, y: float = 30.0) -> subprocess.Popen[bytes]:
        return self.stack.enter_context(
            voa(
                "robot",
                "--scenario",
                str(scenario(self.tmp, rid, y)),
                "--time-scale",
                self.time_scale,
                "--connect",
                self.fleet.endpoint,
                "--fleet",
                self.fleet.fleet,
                log=self.tmp / f"robot-{rid}.log",
            )
        )

    def decisions(self, **params: Any) -> list[dict[str, Any]]:
        page = self.api.get("/decisions", params={"limit": 100, **params}).json()
        return list(page["items"])

    def wait_status(self, status: str, timeout: float, robot: str | None = None) -> dict[str, Any]:
        query = {"status": status} | ({"robot": robot} if robot else {})
        found = wait_for(lambda: self.decisions(**query), timeout, f"a {status} decision")
        return dict(found[-1])  # the oldest one with that status


@contextmanager
def closed_loop(
    tmp: Path,
    name: str,
    *drone_args: str,
    time_scale: str = "10",
    kinds: str = "relocation",
    **coordinator_env: str,
) -> Iterator[Loop]:
    fleet = Fleet(tmp, f"test/{name}")
    mport = free_port()
    with ExitStack() as stack:
        stack.enter_context(fleet.router())
        loop = Loop(tmp, fleet, Api(""), mport, time_scale, stack)
        loop.drone(*drone_args)
        bus = stack.enter_context(fleet.session())

        def on_belief(sample: Any) -> None:
            b = decode(sample.payload.to_bytes(), BeliefMsg)
            with loop.lock:
                loop.beliefs.setdefault(b.robot_id, []).append(b)

        bus.subscribe(fleet.keys.all_beliefs(), on_belief)
        _, loop.api = stack.enter_context(
            fleet.coordinator(
                tmp / "voa.db",
                VOA_MAVLINK=f"tcp:127.0.0.1:{mport}",
                VOA_KINDS=kinds,
                **coordinator_env,
            )
        )
        wait_for(lambda: loop.api.get("/drone").json()["link"], 15, "drone link")
        yield loop


@pytest.mark.timeout(60)
def assert_outcome(api: Api, done: dict[str, Any], l: int) -> None:
    """The realised outcome sits beside the prediction once the robot's mission has ended."""
    full = wait_for(
        lambda: (
            (d := api.get(f"/decisions/{done['id']}").json()["record"])["outcome"]["finished"] and d
        ),
        20,
        "the final executed cost",
    )
    outcome = full["outcome"]
    assert outcome["predicted_voa"] == pytest.approx(full["choice"]["voa"])
    assert outcome["executed_cost"] >= outcome["executed_cost_at_assist"] >= 0
    assert outcome["truth_step_at_assist"] >= l


def test_a_decision_is_flown_and_the_robot_belief_resets(tmp_path: Path) -> None:
    with closed_loop(tmp_path, "loop") as loop:
        drone = loop.api.get("/drone").json()
        assert drone["link"] and drone["armed"] is False and drone["job"] is None
        assert drone["position"]["x"] == pytest.approx(0.0, abs=0.5)
        loop.robot("r1")
        seen_job = wait_for(lambda: (j := loop.api.get("/drone").json()["job"]) and j, 15, "a job")
        assert seen_job["robot_id"] == "r1"
        done = loop.wait_status("completed", 20)
        # The robot's own beliefs: on p_l with zero covariance at step l.
        l = done["step"]
        wait_for(lambda: any(b.step >= l for b in loop.beliefs.get("r1", [])), 5, "step l")
        with loop.lock:
            at_l = [b for b in loop.beliefs["r1"] if b.step == l and not b.correcting]
            before = [b for b in loop.beliefs["r1"] if b.step == l - 1]
        assert at_l and at_l[0].cov == ((0.0, 0.0), (0.0, 0.0))
        assert before and before[-1].cov[0][0] > 0
        plan = Plan.from_waypoints([[10.0, 30.0], [70.0, 30.0]])
        assert at_l[0].mean == pytest.approx(tuple(plan.points[l]))
        # The full history, each step with its reason.
        assert [h["status"] for h in done["history"]] == LIFECYCLE
        assert all(h["reason"] for h in done["history"][1:])
        # The realised outcome beside the prediction (the final cost once the mission ends).
        assert_outcome(loop.api, done, l)
        # No job left; the drone goes home by itself.
        wait_for(lambda: loop.api.get("/drone").json()["job"] is None, 5, "idle")
        assert {d["status"] for d in loop.decisions()} <= {"completed"}
        # The decision-to-first-COMMAND_ACK figure is kept (its size is a benchmark matter).
        figures = metrics(loop.api)
        assert figures["voa_decision_to_first_ack_seconds_count"] >= 1
        assert figures['voa_decision_to_first_ack_seconds{quantile="0.99"}'] > 0


@pytest.mark.timeout(90)
def test_drone_killed_mid_flight_fails_the_decision_and_a_restart_serves_the_next(
    tmp_path: Path,
) -> None:
    with closed_loop(tmp_path, "dronekill", time_scale="5") as loop:
        loop.robot("r1")
        loop.wait_status("en_route", 20)
        loop.drones[-1].send_signal(signal.SIGKILL)
        loop.drones[-1].wait(5)
        failed = loop.wait_status("failed", 10)
        assert "link" in failed["history"][-1]["reason"]
        assert loop.api.get("/health").json()["ok"]
        assert loop.api.get("/drone").json()["link"] is False
        loop.drone()
        wait_for(lambda: loop.api.get("/drone").json()["link"], 15, "link back")
        loop.robot("r2", y=40.0)
        done = loop.wait_status("completed", 30, robot="r2")
        assert [h["status"] for h in done["history"]] == LIFECYCLE


@pytest.mark.timeout(60)
def test_the_drone_refusing_to_arm_fails_with_its_reason(tmp_path: Path) -> None:
    with closed_loop(tmp_path, "prearm", "--prearm-fail", "Compass not calibrated") as loop:
        loop.robot("r1")
        failed = loop.wait_status("failed", 25)
        reason = failed["history"][-1]["reason"]
        assert "Compass not calibrated" in reason and "arm" in reason.lower()
        assert [h["status"] for h in failed["history"]] == ["proposed", "dispatched", "failed"]
        assert loop.api.get("/health").json()["ok"]
        assert loop.api.get("/drone").json()["armed"] is False


@pytest.mark.timeout(60)
def test_the_robot_going_offline_en_route_cancels_the_decision(tmp_path: Path) -> None:
    with closed_loop(tmp_path, "robotkill", time_scale="5") as loop:
        robot = loop.robot("r1")
        loop.wait_status("en_route", 20)
        robot.send_signal(signal.SIGKILL)
        cancelled = loop.wait_status("cancelled", 10)
        assert cancelled["history"][-1]["reason"] == "robot offline"
        assert [h["status"] for h in cancelled["history"]][-2:] == ["en_route", "cancelled"]
        # The dispatcher lets go of the job and the drone heads home; the service carries on.
        wait_for(lambda: loop.api.get("/drone").json()["job"] is None, 5, "job dropped")
        wait_for(
            lambda: loop.api.get("/drone").json()["mode"] in ("RTL", "LAND"),
            10,
            "return home",
        )
        assert loop.api.get("/health").json()["ok"]
        loop.robot("r2", y=40.0)
        done = loop.wait_status("completed", 30, robot="r2")
        assert [h["status"] for h in done["history"]] == LIFECYCLE


#: What GET /drone answers: the dispatcher's status and, from the planner's view, home, charging
#: and when it is available.
DRONE_KEYS = {
    "id", "url", "link", "link_error", "mode", "armed", "position", "battery_pct", "job", "home",
    "charging", "available_in_s",
}  # fmt: skip


@pytest.mark.timeout(60)
def test_a_battery_running_low_in_flight_fails_the_decision_and_the_drone_goes_home(
    tmp_path: Path,
) -> None:
    # The coordinator is told 1200 s of flight (VOA_HELPER_BATTERY_S), so the decision looks
    # feasible; the vehicle's battery lasts 8 s: it runs low on the way to the robot.
    with closed_loop(tmp_path, "battery", "--battery-capacity-s", "8") as loop:
        drone = loop.api.get("/drone").json()
        assert set(drone) == DRONE_KEYS and drone["battery_pct"] == pytest.approx(100.0, abs=1)
        loop.robot("r1")
        failed = loop.wait_status("failed", 25)
        reason = failed["history"][-1]["reason"]
        assert "low battery" in reason and "return home" in reason
        statuses = [h["status"] for h in failed["history"]]
        assert statuses[:3] == ["proposed", "dispatched", "en_route"]
        # The service carries on; the dispatcher drops the job and sends the drone home.
        assert loop.api.get("/health").json()["ok"]
        wait_for(lambda: loop.api.get("/drone").json()["job"] is None, 5, "job dropped")
        wait_for(
            lambda: loop.api.get("/drone").json()["mode"] in ("RTL", "LAND"),
            10,
            "return home",
        )
        drone = loop.api.get("/drone").json()
        assert drone["link"] and drone["battery_pct"] < 20
        # With what is left no candidate is feasible: a new robot gets no decision.
        loop.robot("r2", y=40.0)
        voa_r2 = wait_for(
            lambda: (v := loop.api.get("/robots/r2/voa").json())["computed_at"] and v,
            15,
            "r2 scored from the drone's state",
        )
        assert set(voa_r2["kinds"]) == {"relocation"}
        assert all(not k["candidates"] for k in voa_r2["kinds"].values())
        assert not loop.decisions(robot="r2")
        assert {d["status"] for d in loop.decisions()} == {"failed"}


@pytest.mark.timeout(60)
def test_a_localization_decision_completes_after_the_corrective_path(tmp_path: Path) -> None:
    with closed_loop(tmp_path, "loc", kinds="localization") as loop:
        loop.robot("r1")
        done = loop.wait_status("completed", 30)
        assert done["kind"] == "localization"
        assert [h["status"] for h in done["history"]] == LIFECYCLE
        l = done["step"]
        # The robot drove its corrective path at step l (correcting beliefs), then resumed.
        with loop.lock:
            after = [b for b in loop.beliefs["r1"] if b.step >= l]
        flags = [b.correcting for b in after]
        assert True in flags, "no corrective path driven"
        first = flags.index(True)
        assert all(b.step == l for b in after if b.correcting)
        assert False in flags[first:], "the plan was not resumed"
        assert_outcome(loop.api, done, l)
