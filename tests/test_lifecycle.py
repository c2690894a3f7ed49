"""A decision's lifecycle: the transition table, the store that enforces it, and the service
that refuses (and counts) a report the table does not allow, without ending its thread."""

from __future__ import annotations

from pathlib import Path
from typing import get_args

import numpy as np
import pytest
from factories import a_decision

from coordinator.service.core import Service
from coordinator.service.dispatcher import FLYING
from coordinator.service.store import (
    ACTIVE,
    TRANSITIONS,
    Decision,
    DecisionStatus,
    Store,
    TransitionError,
)
from coordinator.settings import CoordinatorSettings
from robots.model.costmap import CostMap

STATUSES: tuple[DecisionStatus, ...] = get_args(DecisionStatus)
ENDED = ("completed", "failed", "cancelled")


def decision(did: str = "d-1") -> Decision:
    return a_decision(did, step=5)


def test_the_table_covers_every_status_and_only_ended_ones_have_no_way_out() -> None:
    assert set(TRANSITIONS) == set(STATUSES)
    assert all(nxt <= set(STATUSES) for nxt in TRANSITIONS.values())
    assert {s for s, nxt in TRANSITIONS.items() if not nxt} == set(ENDED)
    assert set(ACTIVE) == set(STATUSES) - set(ENDED)
    assert set(FLYING) <= set(ACTIVE) and "proposed" not in FLYING


def test_every_status_is_reachable_from_proposed_and_every_active_one_can_end() -> None:
    seen, todo = {"proposed"}, ["proposed"]
    while todo:
        for nxt in TRANSITIONS[todo.pop()]:  # type: ignore[index]
            if nxt not in seen:
                seen.add(nxt)
                todo.append(nxt)
    assert seen == set(STATUSES)
    for s in ACTIVE:
        assert {"failed", "cancelled"} <= TRANSITIONS[s]
    # completed only once flown: after the assist, or from a dispatcher without phases
    assert {s for s, nxt in TRANSITIONS.items() if "completed" in nxt} == {
        "assisting",
        "dispatched",
    }


def test_the_store_follows_the_table_and_refuses_the_rest(tmp_path: Path) -> None:
    store = Store(tmp_path / "voa.db").open()
    try:
        store.add_decision(decision())
        for status in ("dispatched", "en_route", "assisting", "en_route", "assisting"):
            d, changed = store.set_status("d-1", status, 1.0, f"to {status}")
            assert changed and d is not None and d.status == status
        d, changed = store.set_status("d-1", "completed", 2.0, "done")
        assert changed and d is not None and d.status == "completed"
        for status in ("en_route", "cancelled", "proposed"):
            with pytest.raises(TransitionError, match="completed → "):
                store.set_status("d-1", status, 3.0)
        again = store.get_decision("d-1")
        assert again is not None and again.status == "completed"
        assert [h.status for h in again.history][-2:] == ["assisting", "completed"]
        _, changed = store.set_status("d-1", "completed", 4.0)  # a replay: nothing changes
        assert not changed
        store.add_decision(decision("d-2"))
        with pytest.raises(TransitionError):
            store.set_status("d-2", "completed", 1.0)  # never flown
    finally:
        store.close()


def test_the_service_refuses_a_report_the_lifecycle_does_not_allow(tmp_path: Path) -> None:
    store = Store(tmp_path / "voa.db").open()
    try:
        service = Service(CoordinatorSettings(), store, CostMap(np.zeros((4, 4))))
        store.add_decision(decision())
        service.report("d-1", "dispatched", "took it")
        service.report("d-1", "proposed", "confused dispatcher")  # no way back
        assert service.decisions.refused_transitions == 1
        d = store.get_decision("d-1")
        assert d is not None and d.status == "dispatched"
    finally:
        store.close()
