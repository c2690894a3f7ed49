"""Objects as the tests need them: a stored-shape decision with a typed record header, and a
bus sample as the service's ingest callbacks receive one."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from coordinator.decide.normalise import Scored
from coordinator.service.decisions import decision_record
from coordinator.service.store import Decision, DecisionStatus, StatusChange
from coordinator.settings import CoordinatorSettings


def a_decision(
    did: str = "d-1", step: int = 5, status: DecisionStatus = "proposed", robot_id: str = "r1"
) -> Decision:
    """A relocation decision for ``robot_id`` at ``step`` on plan ``p1``, created at t = 0."""
    return Decision(
        id=did,
        robot_id=robot_id,
        kind="relocation",
        step=step,
        status=status,
        created_at=0.0,
        updated_at=0.0,
        record=decision_record(
            CoordinatorSettings(), "v", "p1", Scored(robot_id, "relocation", step, 0.5, 0.1)
        ),
        history=[StatusChange(status="proposed", at=0.0, reason="")],
    )


@dataclass
class Sample:
    """A Zenoh sample as ``ingest.on_sample`` reads it: key expression and payload bytes."""

    key_expr: str
    data: bytes

    @property
    def payload(self) -> Any:
        return self

    def to_bytes(self) -> bytes:
        return self.data
