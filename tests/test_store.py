"""The SQLite repository: migrations, filters, pagination, idempotence, reopening after a kill."""

from __future__ import annotations

import sqlite3
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from coordinator.store import MIGRATIONS, Decision, RobotEvent, StatusChange, Store


def decision(i: int, robot: str = "r1", kind: str = "relocation", at: float = 100.0) -> Decision:
    return Decision(
        id=f"d-{i}",
        robot_id=robot,
        kind=kind,
        step=10 + i,
        status="proposed",
        created_at=at + i,
        updated_at=at + i,
        record={"choice": {"step": 10 + i}, "n": i},
        history=[StatusChange(status="proposed", at=at + i)],
    )


@pytest.fixture
def store(tmp_path: Path) -> Store:
    with Store(tmp_path / "voa.db") as s:
        for i in range(10):
            s.add_decision(
                decision(
                    i,
                    robot="r1" if i % 2 else "r2",
                    kind="localization" if i % 3 == 0 else "relocation",
                )
            )
        yield s  # type: ignore[misc]


def test_schema_and_pragmas(tmp_path: Path) -> None:
    with Store(tmp_path / "a" / "voa.db") as s:
        assert s.schema_version() == len(MIGRATIONS)
        db = sqlite3.connect(s.path)
        assert db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        db.close()
    with Store(tmp_path / "a" / "voa.db") as s:  # migrations are not applied twice
        assert s.schema_version() == len(MIGRATIONS)


def test_filters_and_pagination(store: Store) -> None:
    page = store.list_decisions()
    assert page.total == 10 and [d.id for d in page.items][:2] == ["d-9", "d-8"]  # newest first
    assert store.list_decisions(robot_id="r1").total == 5
    assert store.list_decisions(kind="localization").total == 4
    assert store.list_decisions(robot_id="r2", kind="localization").total == 2
    assert store.list_decisions(since=103, until=106).total == 3
    assert store.list_decisions(status="cancelled").total == 0
    pages = [store.list_decisions(limit=3, offset=o) for o in range(0, 12, 3)]
    assert all(p.total == 10 for p in pages)
    ids = [d.id for p in pages for d in p.items]
    assert ids == [f"d-{i}" for i in range(9, -1, -1)]


def test_idempotent_writes(store: Store) -> None:
    assert not store.add_decision(decision(3).model_copy(update={"step": 99}))
    assert store.get_decision("d-3").step == 13  # type: ignore[union-attr]
    d, changed = store.set_status("d-3", "cancelled", 200.0, "robot offline")
    assert changed and d is not None and d.status == "cancelled"
    d, changed = store.set_status("d-3", "cancelled", 201.0, "robot offline")
    assert not changed and d is not None
    assert [h.status for h in d.history] == ["proposed", "cancelled"]
    assert d.history[1].reason == "robot offline" and d.history[1].at == 200.0
    assert store.set_status("nope", "done", 1.0) == (None, False)
    assert store.count_by_status() == {"proposed": 9, "cancelled": 1}
    assert {a.id for a in store.active_decisions()} == {f"d-{i}" for i in range(10)} - {"d-3"}


def test_events(store: Store) -> None:
    e = RobotEvent(id="r1:online:1", robot_id="r1", event="online", at=1.0)
    assert store.add_event(e) and not store.add_event(e)
    store.add_event(
        RobotEvent(id="r2:plan:2", robot_id="r2", event="plan", at=2.0, detail={"plan_id": "p"})
    )
    assert store.list_events().total == 2
    assert store.list_events(robot_id="r2").items[0].detail == {"plan_id": "p"}


def test_reopen_after_a_killed_writer(tmp_path: Path) -> None:
    path = tmp_path / "voa.db"
    script = textwrap.dedent(f"""
        import os, signal
        from coordinator.store import Decision, Store
        s = Store({str(path)!r}).open()
        for i in range(50):
            s.add_decision(Decision(id=f"d-{{i}}", robot_id="r1", kind="relocation", step=i,
                                    status="proposed", created_at=i, updated_at=i))
        s.set_status("d-7", "cancelled", 99.0, "x")
        os.kill(os.getpid(), signal.SIGKILL)
    """)
    done = subprocess.run([sys.executable, "-c", script], timeout=60, cwd=Path(__file__).parents[1])
    assert done.returncode == -9
    with Store(path) as s:
        assert s.list_decisions(limit=1000).total == 50
        assert s.get_decision("d-7").status == "cancelled"  # type: ignore[union-attr]
        assert not s.add_decision(
            Decision(
                id="d-1",
                robot_id="r1",
                kind="relocation",
                step=1,
                status="proposed",
                created_at=1,
                updated_at=1,
            )
        )
        assert s.list_decisions(limit=1000).total == 50
