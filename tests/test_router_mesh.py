"""A mesh of routers (``voa router --connect`` to a peer), on 127.0.0.1: three routers in a
chain A — B — C, the robots on A, the coordinator on C (its drone over MAVLink beside it), an
observer on B.  Plans, beliefs and liveliness cross two hops one way, decisions and assists
the other: a decision is flown to ``completed``.  Then the middle router restarts: every
session stays open, the chain heals, and the fleet decides again across it."""

from __future__ import annotations

import signal
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from processes import Fleet, free_port, round_trip_scenario, voa, wait_for

from robots.wire.bus import BusSettings, open_session

TIME_SCALE = "10"
#: Three robots out and back three times (~360 m at 0.5 m/s): missions outlast the test.
ROBOTS = {
    "a1": [[10.0, 25.0], [60.0, 25.0]],
    "a2": [[25.0, 10.0], [25.0, 60.0]],
    "a3": [[15.0, 40.0], [65.0, 40.0]],
}


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_three_routers_in_a_chain_decide_end_to_end_and_survive_the_middle_restart(
    tmp_path: Path,
) -> None:
    fleet = Fleet(tmp_path, "test/mesh")  # its router is A
    b_port, c_port, mport = free_port(), free_port(), free_port()
    b, c = f"tcp/127.0.0.1:{b_port}", f"tcp/127.0.0.1:{c_port}"
    decisions: list[bytes] = []
    lock = threading.Lock()

    def router_b() -> Any:
        return voa(
            "router",
            *("--listen", b, "--connect", fleet.endpoint),
            log=tmp_path / "router-b.log",
        )

    with (
        fleet.router(),
        voa("router", "--listen", c, "--connect", b, log=tmp_path / "router-c.log"),
    ):
        middle = router_b()
        middle_proc = middle.__enter__()
        try:
            observer = BusSettings(connect=(b,), fleet=fleet.fleet)
            with open_session(observer) as bus:

                def on_decision(sample: Any) -> None:
                    with lock:
                        decisions.append(sample.payload.to_bytes())

                bus.subscribe(fleet.keys.decisions, on_decision)
                chained = Fleet(tmp_path, fleet.fleet)
                chained.endpoint = c  # the coordinator's router is C
                with (
                    voa(
                        "drone-sim",
                        *("--mavlink", f"tcpin:127.0.0.1:{mport}", "--time-scale", TIME_SCALE),
                        log=tmp_path / "drone.log",
                    ),
                    chained.coordinator(
                        tmp_path / "voa.db",
                        VOA_MAVLINK=f"tcp:127.0.0.1:{mport}",
                        VOA_KINDS="relocation",
                    ) as (_, api),
                    voa(
                        "robot",
                        *(
                            "--scenario",
                            str(round_trip_scenario(tmp_path, ROBOTS)),
                            "--time-scale",
                            TIME_SCALE,
                        ),
                        *("--connect", fleet.endpoint, "--fleet", fleet.fleet),
                        log=tmp_path / "robots.log",
                    ),
                ):
                    wait_for(
                        lambda: api.get("/robots", params={"online": True}).json()["total"] == 3,
                        30,
                        "three robots online across two hops",
                    )
                    first = wait_for(
                        lambda: api.get("/decisions", params={"status": "completed"}).json()[
                            "items"
                        ],
                        90,
                        "a decision flown to completed across the chain",
                    )
                    with lock:
                        assert decisions, "the observer on B saw no decision"
                    # The middle router restarts; A and C reconnect to it by themselves.
                    middle_proc.send_signal(signal.SIGTERM)
                    middle_proc.wait(10)
                    middle.__exit__(None, None, None)
                    time.sleep(1.0)
                    middle = router_b()
                    middle_proc = middle.__enter__()
                    restarted = time.time()
                    wait_for(
                        lambda: api.get("/robots", params={"online": True}).json()["total"] == 3,
                        30,
                        "three robots online again after the middle router's restart",
                    )
                    again = wait_for(
                        lambda: [
                            d
                            for d in api.get("/decisions", params={"limit": 200}).json()["items"]
                            if d["created_at"] > restarted
                        ],
                        90,
                        "a decision after the middle router's restart",
                    )
                    assert again and first
        finally:
            middle.__exit__(None, None, None)
