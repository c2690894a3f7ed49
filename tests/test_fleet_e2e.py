"""End to end on 127.0.0.1: ``voa router`` + ``voa robot --robots 3 --time-scale 20`` +
``voa coordinator``.  Decisions appear over Zenoh and REST; each one is recomputed offline
from the inputs its record holds (compute_voa + normalise.choose) and must agree; after
``kill -9`` of the robot process its robots are offline within 3 s and get no new decision."""

from __future__ import annotations

import json
import signal
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from processes import Api, Fleet, metrics, voa, wait_for

from coordinator.decide.normalise import (
    HelperConfig,
    Scored,
    choose,
    feasible_intercepts,
    normalise,
)
from coordinator.voa.engine import Belief, compute_voa
from robots.model.mapfiles import load_map
from robots.model.motion import MotionNoise, Plan


def recompute(record: dict[str, Any], cmap: Any) -> Scored | None:
    """The decision its record's inputs give, computed here from scratch."""
    model = record["model"]
    helper = HelperConfig(
        tuple(model["helper"]["home"]), model["helper"]["speed"], model["helper"]["range"]
    )
    scored: list[Scored] = []
    for rid, robot in record["robots"].items():
        p, b = robot["plan"], robot["belief"]
        plan = Plan.from_waypoints(p["waypoints"], p["step_length"])
        noise = MotionNoise(np.asarray(p["noise"]["q"]), frame=p["noise"]["frame"])
        intercepts = feasible_intercepts(
            plan, b["step"], p["speed"], helper, model["max_candidates"]
        )
        for kind, stored in robot["kinds"].items():
            steps = [i.step for i in intercepts]
            assert steps == [c["step"] for c in stored["candidates"]]
            if not steps:
                continue
            result = compute_voa(
                cmap,
                plan,
                noise,
                kind,
                steps,
                belief=Belief(b["step"], np.asarray(b["cov"])),
                method=model["localization_method"],
            )
            np.testing.assert_allclose(
                result.voa, [c["voa"] for c in stored["candidates"]], rtol=1e-9, atol=1e-12
            )
            scores = normalise(
                record["strategy"],
                list(result.voa),
                path_length=plan.length,
                remaining_cost=result.expected_cost,
                flight_s=[i.flight_s for i in intercepts],
            )
            scored += [
                Scored(rid, kind, st, float(v), s)
                for st, v, s in zip(steps, result.voa, scores, strict=True)
                if st > robot["current_step"]
            ]
    return choose(scored, record["threshold"])


def reused_now(api: Api) -> bool:
    """Some robot's current scores come from a table computed from an earlier belief."""
    for rid in ("r1", "r2", "r3"):
        body = api.get(f"/robots/{rid}/voa", timeout=2).json()
        if body.get("table") and body["table"]["seq"] < body["belief"]["seq"]:
            return True
    return False


@pytest.mark.timeout(120)
@pytest.mark.parametrize(
    ("env", "time_scale"),
    [
        ({"VOA_KINDS": "relocation"}, "20"),
        # One localization pass costs ~0.5 s per robot on this 2-core machine (paper method,
        # 4 candidates): at time scale 20 a 78-step mission lasts ~4 s, which a loaded CI
        # machine may spend on the first pass alone, so this variant runs 5 times faster
        # than the wall clock instead.
        ({"VOA_KINDS": "relocation,localization", "VOA_MAX_CANDIDATES": "4"}, "5"),
    ],
    ids=["relocation", "both-kinds"],
)
def test_fleet_end_to_end(tmp_path: Path, env: dict[str, str], time_scale: str) -> None:
    fleet = Fleet(tmp_path, "test/e2e")
    heard: list[dict[str, Any]] = []
    lock = threading.Lock()

    def on_decision(sample: Any) -> None:
        with lock:
            heard.append(json.loads(sample.payload.to_bytes()))

    with fleet.router(), fleet.session() as bus:
        bus.subscribe(fleet.keys.decisions, on_decision)
        with fleet.coordinator(tmp_path / "voa.db", **env) as (_coord, api):
            robots = voa(
                "robot",
                "--robots",
                "3",
                "--time-scale",
                time_scale,
                "--connect",
                fleet.endpoint,
                "--fleet",
                fleet.fleet,
                log=tmp_path / "robot.log",
            )
            with robots as proc:
                wait_for(
                    lambda: api.get("/health").json()["robots_online"] == 3,
                    15,
                    "three robots online",
                )
                page = wait_for(
                    lambda: (p := api.get("/decisions").json())["total"] and p,
                    15,
                    "a decision over REST",
                )
                wait_for(lambda: len(heard) >= 1, 5, "a decision over Zenoh")
                # The simulated robots' beliefs follow the model: after each robot's first
                # table its later beliefs are scored from it, and decisions rest on them.
                wait_for(lambda: metrics(api).get("voa_table_hits_total", 0) >= 3, 15, "hits")
                wait_for(lambda: reused_now(api), 10, "scores from a table of an earlier belief")
                proc.send_signal(signal.SIGKILL)
                t_kill = time.monotonic()
                proc.wait(timeout=5)
                wait_for(
                    lambda: api.get("/health").json()["robots_online"] == 0,
                    3,
                    "robots offline within 3 s",
                )
                assert time.monotonic() - t_kill < 3
            robots_now = api.get("/robots").json()
            assert robots_now["total"] == 3 and not any(r["online"] for r in robots_now["items"])
            settled = api.get("/decisions", params={"limit": 1000}).json()
            time.sleep(1.0)
            after = api.get("/decisions", params={"limit": 1000, "full": True}).json()
            assert after["total"] == settled["total"] >= page["total"]
            assert not any(
                d["status"] in ("proposed", "dispatched") and d["created_at"] > time.time() - 1.0
                for d in after["items"]
            )
    cmap = load_map("paper:0")
    with lock:
        zenoh_ids = {d["id"] for d in heard}
    assert {d["id"] for d in after["items"]} <= zenoh_ids  # each one was published as made
    assert all(d["schema"] == "voa.decision/1" for d in heard)
    for d in after["items"]:
        rec = d["record"]
        assert rec["map_version"] == cmap.version
        for robot in rec["robots"].values():
            table = robot["table"]  # which table its VOA came from, and from which belief
            assert table["id"].startswith("t-") and table["step"] <= robot["belief"]["step"]
            assert table["seq"] <= robot["belief"]["seq"] and table["computed_at"] > 0
        again = recompute(rec, cmap)
        assert again is not None
        assert (again.robot_id, again.kind, again.step) == (d["robot_id"], d["kind"], d["step"])
        # Nothing still holds a killed robot: active decisions were cancelled with a reason.
        assert d["status"] in ("proposed", "cancelled")
        if d["status"] == "cancelled":
            assert d["history"][-1]["reason"] == "robot offline"
    with lock:
        assert any(h["status"] == "cancelled" for h in heard if h["id"] == after["items"][-1]["id"])


@pytest.mark.timeout(60)
def test_a_frozen_robot_process_is_offline_within_3_s(tmp_path: Path) -> None:
    """SIGSTOP leaves the socket open: only the robots' 2 s lease tells the coordinator."""
    fleet = Fleet(tmp_path, "test/frozen")
    with (
        fleet.router(),
        fleet.coordinator(tmp_path / "voa.db", VOA_KINDS="relocation") as (
            _coord,
            api,
        ),
    ):
        args = ["--robots", "2", "--time-scale", "1", "--connect", fleet.endpoint]
        with voa("robot", *args, "--fleet", fleet.fleet, log=tmp_path / "robot.log") as proc:
            wait_for(lambda: api.get("/health").json()["robots_online"] == 2, 15, "online")
            proc.send_signal(signal.SIGSTOP)
            frozen = time.monotonic()
            try:
                wait_for(
                    lambda: api.get("/health").json()["robots_online"] == 0,
                    3,
                    "frozen robots offline within 3 s",
                )
                assert time.monotonic() - frozen < 3
                robots = api.get("/robots").json()["items"]
                assert [r["online"] for r in robots] == [False, False]
            finally:
                proc.send_signal(signal.SIGCONT)
