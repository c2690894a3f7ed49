"""FleetState: validation beyond the schema, counted by reason; bad input never overwrites."""

from __future__ import annotations

import json
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st

from coordinator.service.fleet import FleetState
from robots.wire.protocol import Keys

KEYS = Keys("t/fleet")


def plan(rid: str = "r1", plan_id: str = "p1", **over: Any) -> bytes:
    doc = {
        "schema": "voa.plan/1",
        "robot_id": rid,
        "plan_id": plan_id,
        "waypoints": [[0, 0], [10, 0]],
        "noise": {"q": [[0.2, 0], [0, 0.2]]},
    } | over
    return json.dumps(doc).encode()


def belief(rid: str = "r1", plan_id: str = "p1", seq: int = 0, step: int = 0, **over: Any) -> bytes:
    doc = {
        "schema": "voa.belief/1",
        "robot_id": rid,
        "plan_id": plan_id,
        "seq": seq,
        "stamp": float(seq),
        "step": step,
        "mean": [step, 0],
        "cov": [[0.2 * step, 0], [0, 0.2 * step]],
    } | over
    return json.dumps(doc).encode()


@pytest.fixture
def fleet() -> FleetState:
    f = FleetState(KEYS)
    assert f.ingest("plan", KEYS.plan("r1"), plan(), 1.0).new_plan
    assert f.ingest("belief", KEYS.belief("r1"), belief(seq=5, step=2), 1.0).accepted
    return f


@pytest.mark.parametrize(
    ("kind", "rid", "payload", "reason"),
    [
        ("belief", "r1", belief(seq=5, step=3), "out_of_order"),
        ("belief", "r1", belief(seq=4, step=3), "out_of_order"),
        ("belief", "r1", belief(plan_id="p0", seq=9), "plan_mismatch"),
        ("belief", "r1", belief(seq=9, step=11), "step_out_of_range"),
        ("belief", "r1", belief(rid="r2", seq=9), "key_mismatch"),
        ("belief", "r2", belief(rid="r2", seq=9), "unknown_robot"),
        ("belief", "r1", b"{nope", "malformed"),
        ("belief", "r1", belief(seq=9, cov=[[1, 0], [0, -1]]), "non_psd"),
        ("belief", "r1", belief(seq=9).replace(b'"seq": 9', b'"seq": NaN'), "non_finite"),
        ("plan", "r1", plan(waypoints=[[1, 1], [1, 1]], plan_id="p2"), "bad_plan"),
        ("plan", "r1", plan(waypoints=[[0, 0], [20, 0]]), "plan_id_reused"),
        ("plan", "r1", plan(rid="r9"), "key_mismatch"),
        ("plan", "r1", belief(), "unknown_schema"),
    ],
)
def test_rejections_are_counted_and_change_nothing(
    fleet: FleetState, kind: Any, rid: str, payload: bytes, reason: str
) -> None:
    before = fleet.robot("r1")
    key = KEYS.plan(rid) if kind == "plan" else KEYS.belief(rid)
    verdict = fleet.ingest(kind, key, payload, 2.0)
    assert not verdict.accepted and verdict.reason == reason
    assert fleet.rejected == {(kind, reason): 1}
    assert fleet.robot("r1") == before
    assert fleet.robot("r2") is None  # an unknown robot's belief is not kept


def test_good_state_moves_on(fleet: FleetState) -> None:
    assert fleet.ingest("belief", KEYS.belief("r1"), belief(seq=6, step=3), 2.0).accepted
    view = fleet.robot("r1")
    assert view is not None and view.belief is not None and view.belief.step == 3
    assert fleet.received == {"plan": 1, "belief": 2}


def test_same_plan_again_is_a_no_op(fleet: FleetState) -> None:
    verdict = fleet.ingest("plan", KEYS.plan("r1"), plan(), 3.0)
    assert verdict.accepted and not verdict.new_plan
    view = fleet.robot("r1")
    assert view is not None and view.belief is not None  # belief kept


def test_new_plan_drops_old_belief_and_sequence(fleet: FleetState) -> None:
    assert fleet.ingest("plan", KEYS.plan("r1"), plan(plan_id="p2"), 3.0).new_plan
    view = fleet.robot("r1")
    assert view is not None and view.belief is None
    assert fleet.ingest("belief", KEYS.belief("r1"), belief(plan_id="p2", seq=0), 3.0).accepted


def test_presence_and_restart_of_a_robot_process(fleet: FleetState) -> None:
    assert fleet.set_online("r1", True, 1.0) and not fleet.set_online("r1", True, 1.5)
    assert fleet.online_count() == 1
    assert fleet.set_online("r1", False, 2.0) and not fleet.is_online("r1")
    # A restarted robot counts seq from 0 again under the same plan id.
    fleet.set_online("r1", True, 3.0)
    assert fleet.ingest("belief", KEYS.belief("r1"), belief(seq=0, step=0), 3.0).accepted
    assert [v.robot_id for v in fleet.robots()] == ["r1"]


@given(
    kind=st.sampled_from(["plan", "belief"]),
    rid=st.sampled_from(["r1", "r2", "bad id", ""]),
    payload=st.one_of(
        st.binary(max_size=200),
        st.builds(
            belief,
            st.sampled_from(["r1", "r2"]),
            st.sampled_from(["p1", "p2"]),
            st.integers(-2, 20),
            st.integers(-2, 20),
        ),
        st.builds(plan, st.sampled_from(["r1", "r2"]), st.sampled_from(["p1", "p2"])),
    ),
)
def test_never_raises_and_every_message_is_counted(kind: Any, rid: str, payload: bytes) -> None:
    f = FleetState(KEYS)
    f.ingest("plan", KEYS.plan("r1"), plan(), 0.0)
    verdict = f.ingest(kind, f"t/fleet/robots/{rid}/{kind}", payload, 1.0)
    assert sum(f.received.values()) == 2
    assert sum(f.rejected.values()) == (0 if verdict.accepted else 1)
    view = f.robot("r1")
    assert view is not None and view.plan is not None


def test_a_belief_that_overtook_its_new_plan_is_taken_when_the_plan_comes(
    fleet: FleetState,
) -> None:
    # The robot changes plan and says where it is on it; the belief comes first.
    first = fleet.ingest("belief", KEYS.belief("r1"), belief(plan_id="p2", seq=0, step=1), 2.0)
    assert not first.accepted and first.reason == "plan_mismatch"
    got = fleet.ingest("plan", KEYS.plan("r1"), plan(plan_id="p2"), 2.5)
    assert got.accepted and got.new_plan and got.recovered_belief
    view = fleet.robot("r1")
    assert view is not None and view.belief is not None
    assert (view.belief.plan_id, view.belief.seq, view.belief.step) == ("p2", 0, 1)
    assert fleet.recovered == {"belief": 1}
    # The refusal stays counted; the next belief goes on from there.
    assert fleet.rejected == {("belief", "plan_mismatch"): 1}
    assert not fleet.ingest("belief", KEYS.belief("r1"), belief(plan_id="p2", seq=0), 3.0).accepted


def test_an_early_belief_of_an_unknown_robot_is_taken_with_its_first_plan() -> None:
    f = FleetState(KEYS)
    for seq in (3, 1):  # the latest kept, an older one arriving late does not replace it
        f.ingest("belief", KEYS.belief("r9"), belief(rid="r9", seq=seq, step=seq), 1.0)
    assert f.ingest("plan", KEYS.plan("r9"), plan(rid="r9"), 1.5).recovered_belief
    view = f.robot("r9")
    assert view is not None and view.belief is not None and view.belief.seq == 3


@pytest.mark.parametrize(
    ("plan_id", "at", "why"),
    [("p3", 2.5, "another plan came"), ("p2", 4.5, "its plan came too late")],
)
def test_an_early_belief_is_not_taken_with_another_plan_or_late(
    fleet: FleetState, plan_id: str, at: float, why: str
) -> None:
    fleet.ingest("belief", KEYS.belief("r1"), belief(plan_id="p2", seq=0, step=1), 2.0)
    got = fleet.ingest("plan", KEYS.plan("r1"), plan(plan_id=plan_id), at)
    assert got.new_plan and not got.recovered_belief, why
    view = fleet.robot("r1")
    assert view is not None and view.belief is None and fleet.recovered == {}
