"""The closed loop with landmarks on 127.0.0.1: ``voa router`` + ``voa drone-sim`` + ``voa
coordinator --mavlink`` with ``VOA_LANDMARKS`` and the three kinds + ``voa robot --landmarks``
with the same file.  The robot takes its landmark fix (docs/model.md §11) and the coordinator,
which predicted it, scores that belief from the robot's VOA table; every kind is scored; an
operator's approx_localization (§12) is flown by the drone, its assist carries the helper's
fix covariance, and the decision completes once the robot has corrected from its estimate."""

from __future__ import annotations

import json
import threading
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import pytest
from processes import Fleet, free_port, metrics, voa, wait_for

from robots.wire.protocol import BeliefMsg, decode

pytestmark = pytest.mark.process

LIFECYCLE = ["proposed", "dispatched", "en_route", "assisting", "completed"]
#: One landmark 0.3 m off p_10 of the robot's 60 m line (1 m steps): step 10 is fixed.
LANDMARKS = {
    "landmarks": [{"x": 20.0, "y": 30.3}],
    "sensing": {"range": 1.0, "cov": [0.05, 0, 0.05]},
}


@pytest.mark.timeout(60)
def test_a_fleet_with_landmarks_scores_every_kind_and_flies_an_approx_localization(
    tmp_path: Path,
) -> None:
    landmarks = tmp_path / "landmarks.json"
    landmarks.write_text(json.dumps(LANDMARKS))
    scenario = tmp_path / "scenario.json"
    robot = {"id": "r1", "waypoints": [[10.0, 30.0], [70.0, 30.0]], "noise": {"delta_sigma": 0.2}}
    scenario.write_text(json.dumps({"map": "paper:0", "robots": [robot]}))
    fleet = Fleet(tmp_path, "test/landmarks")
    mport, scale = free_port(), "3"
    beliefs: list[BeliefMsg] = []
    lock = threading.Lock()

    def on_belief(sample: Any) -> None:
        with lock:
            beliefs.append(decode(sample.payload.to_bytes(), BeliefMsg))

    with ExitStack() as stack:
        stack.enter_context(fleet.router())
        stack.enter_context(
            voa(
                "drone-sim",
                *("--mavlink", f"tcpin:127.0.0.1:{mport}", "--time-scale", scale),
                log=tmp_path / "drone.log",
            )
        )
        bus = stack.enter_context(fleet.session())
        bus.subscribe(fleet.keys.all_beliefs(), on_belief)
        _, api = stack.enter_context(
            fleet.coordinator(
                tmp_path / "voa.db",
                VOA_MAVLINK=f"tcp:127.0.0.1:{mport}",
                VOA_KINDS="relocation,localization,approx_localization",
                VOA_LANDMARKS=str(landmarks),
                VOA_FIX_COV="0.25,0,0.25",
                VOA_MAX_CANDIDATES="3",
                VOA_THRESHOLD="1e9",  # nothing decided but the operator's request
            )
        )
        wait_for(lambda: api.get("/drone").json()["link"], 15, "drone link")
        stack.enter_context(
            voa(
                "robot",
                *("--scenario", str(scenario), "--landmarks", str(landmarks)),
                *("--time-scale", scale, "--connect", fleet.endpoint, "--fleet", fleet.fleet),
                log=tmp_path / "robot.log",
            )
        )

        def past_the_fix() -> bool:
            with lock:
                fixed = [b.step for b in beliefs if b.fixed]
                return bool(fixed) and any(b.step > fixed[0] for b in beliefs)

        wait_for(past_the_fix, 20, "the robot's landmark fix and a step past it")
        with lock:
            assert {b.step for b in beliefs if b.fixed} == {10}

        def scored_past_the_fix() -> dict[str, Any] | None:
            body = api.get("/robots/r1/voa").json()
            b = body.get("belief")
            return body if b and b["step"] > 10 else None

        body = wait_for(scored_past_the_fix, 20, "scores from a belief past the fix")
        assert set(body["kinds"]) == {"relocation", "localization", "approx_localization"}
        assert body["kinds"]["approx_localization"]["candidates"]
        # The fix was predicted: its belief, and those after it, came from the first table.
        computed = {
            k: v for k, v in metrics(api).items() if k.startswith("voa_table_computations_total")
        }
        assert not any("departed" in k for k in computed), computed
        assert metrics(api).get("voa_table_hits_total", 0) >= 1

        asked = api.post("/robots/r1/assist", {"kind": "approx_localization"}, timeout=30)
        assert asked.status_code == 201, asked.text
        d = asked.json()
        assert d["kind"] == "approx_localization"
        done = wait_for(
            lambda: (
                (x := api.get(f"/decisions/{d['id']}").json())["status"]
                in ("completed", "failed", "cancelled")
                and x
            ),
            30,
            "the approx_localization flown and seen through",
        )
        assert done["status"] == "completed", done["history"]
        assert [h["status"] for h in done["history"]] == LIFECYCLE
        l = done["step"]
        record = done["record"]
        assert set(record["robots"]["r1"]["kinds"]) >= {"approx_localization"}
    robot_log = (tmp_path / "robot.log").read_text()
    assert "approx_localization" in robot_log and "approximately localized" in robot_log
    with lock:
        after = [b for b in beliefs if b.step >= l]
    # At step l the robot believes the fix's posterior (trace ≤ tr R_h) or corrects from it.
    assert after and after[0].step == l
    assert after[0].correcting or after[0].cov[0][0] + after[0].cov[1][1] <= 0.5 + 1e-9
