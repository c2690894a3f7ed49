"""``voa.decision/1`` in the wire contract: a decision and its typed record survive encode →
decode unchanged, the example in docs/protocol.md is a valid message, and bad messages are
refused with the reasons every other message gets."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from robots.wire.protocol import (
    DECISION_SCHEMA,
    MAX_DECISION_PAYLOAD,
    MAX_PAYLOAD,
    SCHEMAS,
    BeliefMsg,
    CandidateScore,
    Choice,
    DecisionMsg,
    DecisionRecord,
    HelperParams,
    KindScores,
    ModelParams,
    NoiseMsg,
    Outcome,
    PlanMsg,
    ProtocolError,
    RobotRecord,
    StatusChange,
    VoaTableRef,
    decode,
    encode,
    encoding_of,
)

DOC = Path(__file__).resolve().parents[1] / "docs" / "protocol.md"


def robot(rid: str, waypoints: int = 2) -> RobotRecord:
    plan = PlanMsg(
        robot_id=rid,
        plan_id="p-" + rid,
        waypoints=[(float(i), 0.5 * i) for i in range(waypoints)],
        noise=NoiseMsg(frame="path", q=((0.02, 0.0), (0.0, 0.01))),
    )
    belief = BeliefMsg(
        robot_id=rid,
        plan_id="p-" + rid,
        seq=7,
        stamp=7.0,
        step=1,
        mean=(1.0, 0.5),
        cov=((0.05, 0.01), (0.01, 0.03)),
    )
    candidates = (
        CandidateScore(step=2, flight_s=0.4, voa=0.125, score=0.05),
        CandidateScore(step=3, flight_s=0.9, voa=-0.5, score=None),
    )
    return RobotRecord(
        plan=plan,
        belief=belief,
        online_since=100.0,
        table=VoaTableRef(
            id="t-1", computed_at=101.0, step=1, seq=7, cov=belief.cov, method="paper"
        ),
        kinds={
            "relocation": KindScores(expected_cost=2.5, path_length=3.0, candidates=candidates),
            "localization": KindScores(expected_cost=2.5, path_length=3.0),
        },
        current_step=1,
    )


def message(robots: int = 2, outcome: Outcome | None = None) -> DecisionMsg:
    record = DecisionRecord(
        plan_id="p-r0",
        strategy="path_length",
        threshold=0.0,
        map="paper:0",
        map_version="abc123",
        model=ModelParams(
            kinds=["relocation", "localization"],
            localization_method="paper",
            max_candidates=15,
            helper=HelperParams(home=(0.0, 0.0), speed=5.0, range=1000.0),
        ),
        choice=Choice(robot_id="r0", kind="relocation", step=2, voa=0.125, score=0.05),
        robots={f"r{i}": robot(f"r{i}") for i in range(robots)},
        outcome=outcome,
    )
    return DecisionMsg(
        id="d-0123456789abcdef",
        robot_id="r0",
        kind="relocation",
        step=2,
        status="completed" if outcome else "proposed",
        created_at=200.0,
        updated_at=201.0,
        record=record,
        history=[StatusChange(status="proposed", at=200.0)],
    )


def test_a_decision_round_trips_through_encode_and_decode() -> None:
    for msg in (message(), message(outcome=Outcome(predicted_voa=0.125, finished=False))):
        assert decode(encode(msg), DecisionMsg) == msg
    assert SCHEMAS[DECISION_SCHEMA] is DecisionMsg
    assert encoding_of(message()) == "application/json;voa.decision/1"


def test_the_json_has_the_record_s_field_names_and_nesting() -> None:
    doc = json.loads(encode(message(robots=1)))
    assert doc["schema"] == "voa.decision/1"
    record = doc["record"]
    assert list(record) == [
        "plan_id",
        "strategy",
        "threshold",
        "map",
        "map_version",
        "model",
        "choice",
        "policy_version",
        "requested_by",
        "robots",
    ]  # no outcome until there is one
    assert record["model"]["helper"] == {"home": [0.0, 0.0], "speed": 5.0, "range": 1000.0}
    entry = record["robots"]["r0"]
    assert list(entry) == ["plan", "belief", "online_since", "table", "kinds", "current_step"]
    assert entry["plan"]["schema"] == "voa.plan/1" and entry["belief"]["schema"] == "voa.belief/1"
    assert entry["kinds"]["relocation"]["candidates"][1] == {
        "step": 3,
        "flight_s": 0.9,
        "voa": -0.5,
        "score": None,
    }
    done = json.loads(encode(message(robots=0, outcome=Outcome(executed_cost=3.0))))
    assert done["record"]["outcome"] == {
        "predicted_voa": None,
        "executed_cost_at_assist": None,
        "truth_step_at_assist": None,
        "executed_cost": 3.0,
        "finished": False,
    }


def test_a_score_that_is_not_finite_is_written_as_null() -> None:
    ks = KindScores(
        expected_cost=1.0,
        path_length=1.0,
        candidates=(CandidateScore(step=1, flight_s=1.0, voa=0.0, score=float("nan")),),
    )
    assert json.loads(ks.model_dump_json())["candidates"][0]["score"] is None


def test_the_documented_example_is_a_valid_message() -> None:
    text = DOC.read_text(encoding="utf-8")
    section = text.split("### `voa.decision/1` — `DecisionMsg`", 1)[1]
    example = re.search(r"```json\n(.*?)```", section, re.DOTALL)
    assert example is not None
    msg = decode(example.group(1), DecisionMsg)
    assert msg.record.choice.step == msg.step and msg.record.robots["r1"].current_step == 3
    assert json.loads(encode(msg)) == json.loads(example.group(1))  # nothing left out


def test_a_decision_may_be_larger_than_other_messages_but_not_unbounded() -> None:
    big = encode(message(robots=120))
    assert MAX_PAYLOAD < len(big) < MAX_DECISION_PAYLOAD
    assert decode(big, DecisionMsg).record.robots.keys() == {f"r{i}" for i in range(120)}
    with pytest.raises(ProtocolError) as refused:
        decode(big, BeliefMsg)
    assert refused.value.reason == "oversized"
    with pytest.raises(ProtocolError) as refused:
        decode(b" " * (MAX_DECISION_PAYLOAD + 1), DecisionMsg)
    assert refused.value.reason == "oversized"


@pytest.mark.parametrize(
    ("change", "reason"),
    [
        (lambda d: d | {"schema": "voa.decision/2"}, "unknown_schema"),
        (lambda d: d | {"status": "executing"}, "invalid"),
        (lambda d: d | {"record": d["record"] | {"extra": 1}}, "invalid"),
        (
            lambda d: d | {"record": {k: v for k, v in d["record"].items() if k != "choice"}},
            "invalid",
        ),
        (lambda d: d | {"record": d["record"] | {"robots": {"bad id!": {}}}}, "invalid"),
    ],
    ids=["schema", "status", "extra-field", "no-choice", "robot-id"],
)
def test_bad_decisions_are_refused_with_a_reason(change: object, reason: str) -> None:
    doc = json.loads(encode(message(robots=1)))
    with pytest.raises(ProtocolError) as refused:
        decode(json.dumps(change(doc)), DecisionMsg)  # type: ignore[operator]
    assert refused.value.reason == reason


def test_a_non_finite_number_or_a_non_psd_belief_in_a_record_is_refused() -> None:
    raw = encode(message(robots=1)).decode()
    with pytest.raises(ProtocolError) as refused:
        decode(raw.replace('"threshold":0.0', '"threshold":NaN'), DecisionMsg)
    assert refused.value.reason == "non_finite"
    with pytest.raises(ProtocolError) as refused:
        decode(
            raw.replace('"cov":[[0.05,0.01],[0.01,0.03]]', '"cov":[[0.05,0.5],[0.5,0.03]]', 1),
            DecisionMsg,
        )
    assert refused.value.reason == "non_psd"
