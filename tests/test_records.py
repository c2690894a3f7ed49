"""Decision records assembled from per-robot JSON fragments equal the records built whole,
and hold the field names and nesting the store, REST and the bus have always had."""

from __future__ import annotations

import json

import pytest

from coordinator.decide.normalise import Scored
from coordinator.service.decisions import decision_record
from coordinator.service.records import (
    decision_json,
    record_json,
    robot_fragment,
    robots_json,
    whole_json,
)
from coordinator.service.store import Decision, StatusChange
from coordinator.settings import CoordinatorSettings
from robots.wire.protocol import (
    BeliefMsg,
    CandidateScore,
    DecisionMsg,
    DecisionRecord,
    Kind,
    KindScores,
    Outcome,
    PlanMsg,
    RobotInputs,
    RobotRecord,
    VoaTableRef,
    decode,
)

PLAN_DOC = {
    "schema": "voa.plan/1",
    "robot_id": "r1",
    "plan_id": "p1",
    "waypoints": [[0.0, 0.0], [5.0, 0.0]],
    "step_length": 1.0,
    "noise": {"frame": "world", "q": [[0.2, 0.0], [0.0, 0.2]]},
    "speed": 1.0,
}
BELIEF_DOC = {
    "schema": "voa.belief/1",
    "robot_id": "r1",
    "plan_id": "p1",
    "seq": 3,
    "stamp": 3.0,
    "step": 2,
    "mean": [2.0, 0.0],
    "cov": [[0.4, 0.0], [0.0, 0.4]],
    "correcting": False,
}
TABLE_DOC = {
    "id": "t-1",
    "computed_at": 10.0,
    "step": 1,
    "seq": 2,
    "cov": [[0.2, 0.0], [0.0, 0.2]],
    "method": "exact",
}
KINDS: dict[Kind, KindScores] = {
    "relocation": KindScores(
        expected_cost=4.5,
        path_length=5.0,
        candidates=(
            CandidateScore(step=3, flight_s=1.5, voa=0.25, score=0.05),
            CandidateScore(step=4, flight_s=2.0, voa=0.5, score=0.1),
        ),
    ),
    "localization": KindScores(expected_cost=4.5, path_length=5.0),
}
INPUTS = RobotInputs(
    plan=PlanMsg.model_validate(PLAN_DOC),
    belief=BeliefMsg.model_validate(BELIEF_DOC),
    online_since=12.5,
    table=VoaTableRef.model_validate(TABLE_DOC),
    kinds=KINDS,
)
OUTCOME = Outcome(predicted_voa=0.5, executed_cost_at_assist=1.0, truth_step_at_assist=4)
HEADER = decision_record(
    CoordinatorSettings(), "v-1", "p1", Scored("r1", "relocation", 4, 0.5, None)
)


def test_a_record_is_its_header_plus_every_robot_with_its_current_step() -> None:
    frag = robot_fragment(INPUTS)
    robots = robots_json([("r1", frag, 2), ("r2", frag, 3)])
    raw = record_json(HEADER, robots)
    doc = json.loads(raw)
    header = {
        "plan_id": "p1",
        "strategy": "path_length",
        "threshold": 0.0,
        "map": "paper:0",
        "map_version": "v-1",
        "model": {
            "kinds": ["relocation", "localization"],
            "localization_method": "exact",
            "max_candidates": 15,
            "helper": {"home": [0.0, 0.0], "speed": 5.0, "range": 1000.0},
        },
        "choice": {"robot_id": "r1", "kind": "relocation", "step": 4, "voa": 0.5, "score": None},
        "policy_version": None,
        "requested_by": None,
    }
    one = {
        "plan": PLAN_DOC,
        "belief": BELIEF_DOC,
        "online_since": 12.5,
        "table": TABLE_DOC,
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
    # The spliced JSON is the typed record: the fragments are the models' own dumps.
    record = DecisionRecord.model_validate_json(raw)
    assert record.robots["r2"] == RobotRecord(**dict(INPUTS), current_step=3)
    assert record.model_copy(update={"robots": {}}) == HEADER
    assert json.loads(record_json(HEADER, robots_json([]))) == header | {"robots": {}}


def test_bad_assembly_is_refused() -> None:
    full = HEADER.model_copy(update={"robots": {"r1": RobotRecord(**dict(INPUTS), current_step=1)}})
    with pytest.raises(ValueError, match="already holds robots"):
        record_json(full, b"{}")
    with pytest.raises(ValueError, match="r9: no record fragment"):
        robots_json([("r9", b"", 1)])


def test_a_decision_message_is_the_decision_with_its_stored_record_spliced_in() -> None:
    raw = record_json(HEADER, robots_json([("r1", robot_fragment(INPUTS), 2)]))
    d = Decision(
        id="d-1",
        robot_id="r1",
        kind="relocation",
        step=4,
        status="proposed",
        created_at=5.0,
        updated_at=5.0,
        record=HEADER,
        history=[StatusChange(status="proposed", at=5.0)],
    )
    spliced = decision_json(d, raw)
    doc = json.loads(spliced)
    assert next(iter(doc)) == "schema" and doc["schema"] == "voa.decision/1"
    assert doc["record"]["robots"]["r1"]["current_step"] == 2
    assert {k: v for k, v in doc.items() if k != "schema"} == json.loads(whole_json(d, raw))
    # What the bus carries is the wire contract's DecisionMsg, and decodes as one: the
    # decision with the whole record it was recorded with.
    whole = d.model_copy(update={"record": DecisionRecord.model_validate_json(raw)})
    msg = decode(spliced, DecisionMsg)
    assert Decision(**{k: v for k, v in msg if k != "schema_"}) == whole
    # A decision's outcome (kept apart from the stored record) goes into the record it carries.
    done = d.model_copy(update={"record": HEADER.model_copy(update={"outcome": OUTCOME})})
    assert decode(decision_json(done, raw), DecisionMsg).record.outcome == OUTCOME
    assert "outcome" not in json.loads(whole_json(d, raw))["record"]
