"""Outcomes: what a completed assist really achieved, next to what was predicted.

Truth (``robots/<id>/truth``) is read for evaluation records only and never enters a
decision.  A completed decision's record gains ``outcome`` (``protocol.Outcome``) — the
executed cost when the assist took effect and when the mission ended, next to the predicted
VOA.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from coordinator.service.shared import Shared
from coordinator.service.store import Decision
from robots.wire.protocol import Outcome, ProtocolError, TruthMsg, decode


@dataclass
class PendingOutcome:
    """A completed decision's outcome, filled from the robot's truths as they come."""

    decision_id: str
    #: ``seq`` of the belief that showed the assist done.
    at_seq: int
    #: The outcome so far (null fields: not known yet).
    outcome: Outcome

    @property
    def have_assist(self) -> bool:
        return self.outcome.truth_step_at_assist is not None

    @property
    def done(self) -> bool:
        return self.outcome.finished

    def update(self, truth: TruthMsg) -> Outcome | None:
        """The outcome with what ``truth`` adds — the cost at the assist (once, from the first
        truth at or after ``at_seq``) and, when the mission has finished, the final cost —
        or None when it adds nothing."""
        changes: dict[str, Any] = {}
        if not self.have_assist and truth.seq >= self.at_seq:
            changes |= {
                "executed_cost_at_assist": truth.executed_cost,
                "truth_step_at_assist": truth.step,
            }
        if truth.finished and (self.have_assist or changes):
            changes |= {"executed_cost": truth.executed_cost, "finished": True}
        if not changes:
            return None
        self.outcome = self.outcome.model_copy(update=changes)
        return self.outcome


class Outcomes:
    """Keeps each robot's latest truth and completes the outcomes waiting for one."""

    def __init__(self, shared: Shared) -> None:
        self.shared = shared
        self._truths: dict[str, TruthMsg] = {}
        #: Completed decisions per robot whose outcome still waits for a truth (the one of
        #: the assist's belief, or the final one).
        self._awaiting: dict[str, list[PendingOutcome]] = {}

    def latest(self, robot_id: str) -> TruthMsg | None:
        """The robot's latest truth (caller holds the lock)."""
        return self._truths.get(robot_id)

    def on_truth(self, sample: Any) -> None:
        """Zenoh's thread: keep the latest truth; complete the outcomes waiting for it."""
        try:
            truth = decode(sample.payload.to_bytes(), TruthMsg)
        except ProtocolError:
            return
        sh = self.shared
        with sh.lock:
            self._truths[truth.robot_id] = truth
            waiting = self._awaiting.get(truth.robot_id, [])
            for w in waiting:
                outcome = w.update(truth)
                if outcome is not None:
                    d = sh.store.set_outcome(w.decision_id, outcome)
                    if d is not None:
                        sh.publish(d)
            if waiting:
                still = [w for w in waiting if not w.done]
                if still:
                    self._awaiting[truth.robot_id] = still
                else:
                    del self._awaiting[truth.robot_id]

    def completed(self, d: Decision) -> Decision:
        """Start ``d``'s outcome (caller holds the lock): the realised result next to the
        prediction.

        The cost "at the assist" comes from the first truth at or after the belief that
        showed the assist done (``seq``): a robot puts its truth right after its belief, so
        the truth held here may be one step older, and then the outcome waits for the next."""
        sh = self.shared
        view = sh.fleet.robot(d.robot_id)
        at_seq = view.belief.seq if view is not None and view.belief is not None else 0
        pending = PendingOutcome(d.id, at_seq, Outcome(predicted_voa=d.record.choice.voa))
        truth = self._truths.get(d.robot_id)
        if truth is not None:
            pending.update(truth)
        if not pending.done:
            self._awaiting.setdefault(d.robot_id, []).append(pending)
        updated = sh.store.set_outcome(d.id, pending.outcome)
        if updated is not None:
            sh.publish(updated)
            return updated
        return d
