"""Decision records assembled from per-robot JSON fragments equal the records built whole."""

from __future__ import annotations

import json

import pytest

from coordinator.decide.scoring import KindScores
from coordinator.service.records import record_json, robot_fragment, robots_json

PLAN = {"plan_id": "p1", "waypoints": [[0.0, 0.0], [5.0, 0.0]], "speed": 1.0}
BELIEF = {"seq": 3, "step": 2, "cov": [[0.4, 0.0], [0.0, 0.4]]}
KINDS = {
    "relocation": KindScores(4.5, 5.0, [3, 4], [1.5, 2.0], [0.25, 0.5], [0.05, 0.1]),
    "localization": KindScores(4.5, 5.0, [], [], [], []),
}


TABLE = {"id": "t-1", "computed_at": 10.0, "step": 1, "seq": 2, "cov": [[0.2, 0], [0, 0.2]]}


def test_a_record_is_its_header_plus_every_robot_with_its_current_step() -> None:
    frag = robot_fragment(PLAN, BELIEF, 12.5, KINDS, TABLE)
    robots = robots_json([("r1", frag, 2), ("r2", frag, 3)])
    header = {"plan_id": "p1", "choice": {"robot_id": "r1", "step": 4, "score": None}}
    doc = json.loads(record_json(header, robots))
    one = {
        "plan": PLAN,
        "belief": BELIEF,
        "online_since": 12.5,
        "table": TABLE,
        "kinds": {
            "relocation": {
                "expected_cost": 4.5,
                "path_length": 5.0,
                "candidates": [
                    {"step": 3, "flight_s": 1.5, "voa": 0.25, "score": 0.05},
                    {"step": 4, "flight_s": 2.0, "voa": 0.5, "score": 0.1},
                ],
            },
            "localization": {"expected_cost": 4.5, "path_length": 5.0, "candidates": []},
        },
    }
    assert doc == header | {
        "robots": {"r1": one | {"current_step": 2}, "r2": one | {"current_step": 3}}
    }
    assert json.loads(record_json({}, robots_json([]))) == {"robots": {}}


def test_bad_assembly_is_refused() -> None:
    with pytest.raises(ValueError, match="already holds robots"):
        record_json({"robots": {}}, b"{}")
    with pytest.raises(ValueError, match="r9: no record fragment"):
        robots_json([("r9", b"", 1)])


def test_a_decision_message_with_its_record_spliced_in_equals_the_one_built_whole() -> None:
    from coordinator.service.records import decision_json
    from coordinator.service.store import Decision, StatusChange

    frag = robot_fragment(PLAN, BELIEF, 1.0, KINDS)
    header = {"plan_id": "p1", "choice": {"step": 4}}
    raw = record_json(header, robots_json([("r1", frag, 2)]))
    d = Decision(
        id="d-1",
        robot_id="r1",
        kind="relocation",
        step=4,
        status="proposed",
        created_at=5.0,
        updated_at=5.0,
        record=header,
        history=[StatusChange(status="proposed", at=5.0)],
    )
    spliced = json.loads(decision_json(d, "voa.decision/1", raw))
    whole = json.loads(
        decision_json(d.model_copy(update={"record": json.loads(raw)}), "voa.decision/1")
    )
    assert spliced == whole and spliced["schema"] == "voa.decision/1"
    assert spliced["record"]["robots"]["r1"]["current_step"] == 2
    assert next(iter(spliced)) == "schema"
