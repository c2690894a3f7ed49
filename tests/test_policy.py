"""The decision policy in the service, in process: validation, versions, which policy is in
force after a restart (the operator's wins over the start-up options, the options win while
no operator set one), and what a change does to the pipeline's tables and scores."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from coordinator.service.audit import AuditQuery
from coordinator.service.core import Service
from coordinator.service.policy import Policy
from coordinator.service.store import Store
from coordinator.settings import CoordinatorSettings
from robots.model.costmap import CostMap

CMAP = CostMap(np.zeros((10, 10)))


def service(store: Store, **settings: object) -> Service:
    s = Service(CoordinatorSettings(**settings), store, CMAP)  # not entered: no bus
    s.control.load()
    return s


def test_a_policy_is_whole_and_valid() -> None:
    good = {
        "normalisation": "none",
        "threshold": 0.5,
        "kinds": ["relocation", "relocation"],
        "localization_method": "paper",
    }
    assert Policy(**good).kinds == ["relocation"]
    for bad in (
        good | {"version": 3},
        good | {"kinds": []},
        good | {"threshold": math.inf},
        good | {"normalisation": "loud"},
        {k: v for k, v in good.items() if k != "kinds"},
    ):
        with pytest.raises(ValidationError):
            Policy(**bad)


def test_which_policy_is_in_force_after_a_restart(tmp_path: Path) -> None:
    with Store(tmp_path / "voa.db") as store:
        first = service(store, normalisation="path_length")
        v1 = first.control.policy()
        assert (v1.version, v1.actor, v1.normalisation) == (1, "settings", "path_length")
        assert first.shared.policy_version == 1
        # No operator changed it: other start-up options are the policy now.
        second = service(store, normalisation="remaining_cost")
        v2 = second.control.policy()
        assert (v2.version, v2.actor, v2.normalisation) == (2, "settings", "remaining_cost")
        assert second.settings.normalisation == "remaining_cost"
        assert service(store, normalisation="remaining_cost").control.policy().version == 2
        # An operator's policy wins over the options from then on.
        set_to = second.control.set_policy(
            Policy(
                normalisation="none",
                threshold=1.5,
                kinds=["relocation"],
                localization_method="exact",
            ),
            "token:abc",
        )
        assert set_to.version == 3 and second.settings.threshold == 1.5
        third = service(store, normalisation="path_length", threshold=0.0)
        v3 = third.control.policy()
        assert (v3.version, v3.actor, v3.normalisation) == (3, "token:abc", "none")
        assert third.settings.kinds == ["relocation"] and third.settings.threshold == 1.5
        events = third.audit.page(AuditQuery())
        assert [e.action for e in events.items] == ["policy.set"]


def test_a_change_of_kinds_drops_tables_and_scores(tmp_path: Path) -> None:
    with Store(tmp_path / "voa.db") as store:
        s = service(store)
        before = s.control.policy()
        s.fleet.set_online("r1", True, 1.0)
        s.fleet.set_online("r2", False, 1.0)
        s.shared.scores["r1"] = object()  # type: ignore[assignment]
        same_engine = before.policy().model_copy(update={"threshold": 2.0})
        s.control.set_policy(same_engine, "token:x")
        assert "r1" not in s.shared.scores and "r1" in s.pipeline._dirty
        assert s.pipeline._tables_stale == {}  # only scoring changed: the tables still hold
        other = before.policy().model_copy(update={"kinds": ["localization"]})
        s.control.set_policy(other, "token:x")
        assert s.pipeline._tables_stale == {"r1": "policy"}  # r2 is offline
        assert s.settings.kinds == ["localization"]
