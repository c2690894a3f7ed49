"""Two drones on 127.0.0.1 (docs/model.md §13): ``voa router`` + two ``voa drone-sim`` +
``voa coordinator --mavlink A --mavlink B`` + ``voa robot``.  Both drones serve, each decision
names its drone and the flight plan it came from, the REST API lists both, and one drone's
failure — its process killed, its link gone — never holds up the other; it comes back into
the plan when its vehicle is back.

Four robots drive back and forth along straight lines, two near each drone's home (d1 at the
map origin, d2 at map point (90, 90)), relocation only, time scale 10.
"""

from __future__ import annotations

import signal
import subprocess
import time
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from processes import Api, Fleet, free_port, round_trip_scenario, voa, wait_for

from coordinator.cli.demo import map_origin, map_to_geodetic

TIME_SCALE = "10"
#: (robot, waypoints): out and back three times, ~360 m at 0.5 m/s — missions that outlast
#: the test at time scale 10.
ROBOTS = {
    "a1": [[10.0, 25.0], [60.0, 25.0]],
    "a2": [[25.0, 10.0], [25.0, 60.0]],
    "b1": [[90.0, 75.0], [40.0, 75.0]],
    "b2": [[75.0, 90.0], [75.0, 40.0]],
}
D2_HOME = (90.0, 90.0)


@dataclass
class Helpers:
    tmp: Path
    stack: ExitStack
    api: Api
    ports: dict[str, int]

    #: Extra ``voa drone-sim`` arguments per drone (a fault to inject).
    extra: dict[str, list[str]]

    def drone(self, did: str) -> subprocess.Popen[bytes]:
        """Start drone ``did``'s vehicle (again) on its port."""
        args = ["--sysid", did[1:], *self.extra.get(did, [])]
        if did == "d2":
            home = map_to_geodetic(map_origin(), *D2_HOME)
            args += ["--home", f"{home.lat_deg!r},{home.lon_deg!r},{home.alt_m!r}"]
        return self.stack.enter_context(
            voa(
                "drone-sim",
                *("--mavlink", f"tcpin:127.0.0.1:{self.ports[did]}"),
                *("--time-scale", TIME_SCALE),
                *args,
                log=self.tmp / f"drone-{did}-{time.monotonic_ns()}.log",
            )
        )

    def decisions(self, **params: Any) -> list[dict[str, Any]]:
        return list(self.api.get("/decisions", params={"limit": 200, **params}).json()["items"])

    def drone_doc(self, did: str) -> dict[str, Any]:
        r = self.api.get(f"/drones/{did}")
        assert r.status_code == 200, r.text
        return dict(r.json())


@contextmanager
def two_drones(
    tmp: Path, env: dict[str, str] | None = None, **extra: list[str]
) -> Iterator[tuple[Helpers, dict[str, subprocess.Popen[bytes]]]]:
    fleet = Fleet(tmp, "test/helpers")
    with ExitStack() as stack:
        stack.enter_context(fleet.router())
        ports = {"d1": free_port(), "d2": free_port()}
        helpers = Helpers(tmp, stack, Api(""), ports, extra)
        procs = {did: helpers.drone(did) for did in ("d1", "d2")}
        _, helpers.api = stack.enter_context(
            fleet.coordinator(
                tmp / "voa.db",
                VOA_MAVLINK=",".join(f"tcp:127.0.0.1:{p}" for p in helpers.ports.values()),
                VOA_KINDS="relocation",
                **(env or {}),
            )
        )
        wait_for(lambda: all(helpers.drone_doc(d)["link"] for d in ("d1", "d2")), 20, "both links")
        stack.enter_context(
            voa(
                "robot",
                *("--scenario", str(round_trip_scenario(tmp, ROBOTS))),
                *("--time-scale", TIME_SCALE),
                *("--connect", fleet.endpoint, "--fleet", fleet.fleet),
                log=tmp / "robots.log",
            )
        )
        yield helpers, procs


@pytest.mark.slow
@pytest.mark.timeout(150)
def test_two_drones_both_serve_and_one_failing_never_blocks_the_other(tmp_path: Path) -> None:
    with two_drones(tmp_path) as (h, procs):
        api = h.api
        # The REST view of the fleet of helpers.
        page = api.get("/drones").json()
        assert page["total"] == 2 and [d["id"] for d in page["items"]] == ["d1", "d2"]
        assert api.get("/drone").json()["id"] == "d1"  # the first drone, as before
        assert api.get("/drones/d9").status_code == 404
        assert api.get("/drones/bad id").status_code in (404, 422)
        # d2's home is its vehicle's own (HOME_POSITION), not --helper-home.
        home = wait_for(lambda: h.drone_doc("d2")["home"], 10, "d2's home")
        assert home["x"] == pytest.approx(D2_HOME[0], abs=0.05)
        assert home["y"] == pytest.approx(D2_HOME[1], abs=0.05)

        # Both drones serve.
        def completed_by_both() -> list[dict[str, Any]] | None:
            ds = h.decisions(status="completed")
            return ds if {d["drone_id"] for d in ds} >= {"d1", "d2"} else None

        done = wait_for(completed_by_both, 70, "a completed decision by each drone")
        for d in done:
            record = api.get(f"/decisions/{d['id']}").json()["record"]
            assert record["drone_id"] == d["drone_id"]
            flight = record["flight"]
            first = flight["sequence"][0]
            assert (first["robot_id"], first["kind"], first["step"]) == (
                d["robot_id"],
                d["kind"],
                d["step"],
            )
            assert flight["objective"] >= first["score"] - 1e-12
            assert flight["solver"] in ("milp", "heuristic") and flight["drones"] == 2
            assert flight["objective"] >= flight["greedy_objective"] - 1e-9
        for did in ("d1", "d2"):  # the list filters by drone
            mine = h.decisions(drone=did)
            assert mine and all(d["drone_id"] == did for d in mine)

        # d2's vehicle dies (kill -9): its link goes, its job (if any) ends with a reason,
        # and d1 goes on serving.
        procs["d2"].send_signal(signal.SIGKILL)
        procs["d2"].wait(10)
        killed_at = time.time()
        wait_for(lambda: not h.drone_doc("d2")["link"], 10, "d2's link down")
        assert h.drone_doc("d1")["link"]

        def ended_or_done(d: dict[str, Any]) -> bool:
            return d["status"] in ("completed", "failed", "cancelled")

        wait_for(
            lambda: all(ended_or_done(d) for d in h.decisions(drone="d2")),
            20,
            "d2's decisions ended",
        )
        for d in h.decisions(drone="d2"):
            if d["status"] != "completed":
                assert d["history"][-1]["reason"], d
        later = wait_for(
            lambda: [
                d
                for d in h.decisions(drone="d1", status="completed")
                if d["created_at"] > killed_at
            ],
            60,
            "a decision by d1 after d2 died",
        )
        assert later
        gone = [d for d in h.decisions(drone="d2") if d["created_at"] > killed_at + 1.0]
        assert not gone, gone  # nothing is given to a drone without a link

        # Back: d2's vehicle restarts on its port, the link comes back and d2 is in the plan.
        h.drone("d2")
        wait_for(lambda: h.drone_doc("d2")["link"], 20, "d2's link back")
        back_at = time.time()
        wait_for(
            lambda: [d for d in h.decisions(drone="d2") if d["created_at"] > back_at],
            60,
            "a decision by d2 after it came back",
        )

        # Each drone goes home on its own.
        r = api.post("/drones/d1/rtl", json={"reason": "test"})
        assert r.status_code == 200, r.text
        assert all(d["record"]["drone_id"] == "d1" for d in r.json()["decisions"])
        assert api.post("/drones/d9/rtl", json={}).status_code == 404
        metrics = api.get("/metrics").text
        assert 'voa_drone_linked{drone="d2"} 1.0' in metrics, metrics
        assert "voa_planner_plans_total" in metrics


@pytest.mark.slow
@pytest.mark.timeout(120)
@pytest.mark.parametrize(
    ("fault", "reason"),
    [
        (["--prearm-fail", "Compass not calibrated"], "arming refused"),
        (["--battery-capacity-s", "45"], "low battery"),
    ],
    ids=["refuses-to-arm", "low-battery"],
)
def test_a_drone_that_refuses_or_runs_low_never_blocks_the_other(
    tmp_path: Path, fault: list[str], reason: str
) -> None:
    """d2's vehicle refuses to arm, or its battery (45 s of flight) runs low on the way: its
    jobs end failed with that reason, and d1 serves meanwhile."""
    with two_drones(tmp_path, d2=fault) as (h, _):
        failed = wait_for(
            lambda: [
                d
                for d in h.decisions(drone="d2", status="failed")
                if reason in d["history"][-1]["reason"]
            ],
            70,
            f"a d2 decision failed with {reason!r}",
        )
        since = failed[-1]["updated_at"]
        wait_for(
            lambda: [
                d for d in h.decisions(drone="d1", status="completed") if d["updated_at"] > since
            ],
            60,
            "a decision completed by d1 after d2's failure",
        )
        assert h.drone_doc("d1")["link"]


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_a_drone_that_ran_low_charges_at_home_and_comes_back_into_the_plan(
    tmp_path: Path,
) -> None:
    """d2 (45 s of flight) runs low on a job, goes home, charges (600 % a simulated minute),
    and the planner — told the charge rate — sends it again once it is full."""
    charging = ["--battery-capacity-s", "45", "--charge-rate", "600"]
    env = {"VOA_HELPER_CHARGE_RATE": "600", "VOA_HELPER_BATTERY_S": "1200"}
    with two_drones(tmp_path, env, d2=charging) as (h, _):
        failed = wait_for(
            lambda: [
                d
                for d in h.decisions(drone="d2", status="failed")
                if "low battery" in d["history"][-1]["reason"]
            ],
            70,
            "a d2 decision failed with low battery",
        )
        since = failed[-1]["updated_at"]
        seen_charging = wait_for(
            lambda: (
                h.drone_doc("d2")["battery_pct"] is not None
                and h.drone_doc("d2")["battery_pct"] > 99.0
                and h.drone_doc("d2")["link"]
            ),
            40,
            "d2 home and charged",
        )
        assert seen_charging
        wait_for(
            lambda: [d for d in h.decisions(drone="d2") if d["created_at"] > since],
            60,
            "a new d2 decision after it charged",
        )
