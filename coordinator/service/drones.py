"""A fleet of helpers: several :class:`~coordinator.service.dispatcher.DroneDispatcher`\\ s
behind the one :class:`~coordinator.service.shared.Dispatcher` contract the service knows.

Each drone (``d1``, ``d2``, … in ``--mavlink`` order) keeps its own link, thread, home,
battery and jobs, so a link lost, a refused command or a low battery of one never holds up
another.  A decision names its drone (``DecisionRecord.drone_id``) and goes to that one; a
decision stored before drones had ids (none named) belongs to the first.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from coordinator.service.dispatcher import DroneDispatcher
from coordinator.service.metrics import LatencyWindow
from coordinator.service.shared import FleetLink, HelperView, StatusReport
from coordinator.service.store import Decision
from drone.feasibility import DroneState


class UnknownDrone(LookupError):
    """No drone of that id."""


class DroneFleet:
    """The :class:`~coordinator.service.shared.Dispatcher` of several MAVLink drones."""

    has_drone = True

    def __init__(self, drones: Sequence[DroneDispatcher]) -> None:
        if not drones:
            raise ValueError("a fleet of helpers needs at least one drone")
        self.drones = {d.config.id: d for d in drones}
        if len(self.drones) != len(drones):
            raise ValueError("drone ids must be distinct")
        self.first = drones[0]
        #: Decision handed over → first COMMAND_ACK, over every drone (``/metrics``).
        self.first_ack = LatencyWindow()
        for d in drones:
            d.first_ack = self.first_ack

    def get(self, drone_id: str | None) -> DroneDispatcher:
        """The drone ``drone_id`` (None: the first); UnknownDrone for another id."""
        if drone_id is None:
            return self.first
        try:
            return self.drones[drone_id]
        except KeyError:
            known = ", ".join(self.drones)
            raise UnknownDrone(f"unknown drone {drone_id!r} (drones: {known})") from None

    # --- the Dispatcher contract ---------------------------------------------------------------

    def bind(self, fleet: FleetLink) -> None:
        for d in self.drones.values():
            d.bind(fleet)

    def resume(self, decision: Decision, report: StatusReport) -> None:
        self._of(decision, report).resume(decision, report)

    def start(self) -> None:
        for d in self.drones.values():
            d.start()

    def dispatch(self, decision: Decision, report: StatusReport) -> None:
        self._of(decision, report).dispatch(decision, report)

    def _of(self, decision: Decision, report: StatusReport) -> Any:
        try:
            return self.get(decision.drone_id)
        except UnknownDrone as exc:  # e.g. a store from a coordinator with more drones
            return _Refuse(str(exc))

    def cancel(self, decision_id: str, reason: str) -> None:
        for d in self.drones.values():  # only the drone holding it acts
            d.cancel(decision_id, reason)

    def return_home(self, reason: str, drone_id: str | None = None) -> bool:
        """Every drone home (``drone_id`` None) or that one."""
        targets = self.drones.values() if drone_id is None else [self.get(drone_id)]
        return all([d.return_home(reason) for d in targets])

    def helper_state(self) -> DroneState | None:
        return self.first.helper_state()

    def helpers(self) -> list[HelperView]:
        return [h for d in self.drones.values() for h in d.helpers()]

    def close(self) -> None:
        for d in self.drones.values():
            d.close()

    # --- read side ------------------------------------------------------------------------------

    def status(self, drone_id: str | None = None) -> dict[str, Any]:
        """``GET /drone`` (the first drone) or ``/drones/{id}``."""
        return self.get(drone_id).status()

    def statuses(self) -> list[dict[str, Any]]:
        return [d.status() for d in self.drones.values()]


class _Refuse:
    """Where a decision for a drone this coordinator does not fly goes: it fails at once."""

    def __init__(self, reason: str) -> None:
        self.reason = reason

    def dispatch(self, decision: Decision, report: StatusReport) -> None:
        report(decision.id, "failed", self.reason)

    resume = dispatch
