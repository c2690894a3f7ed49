"""The SQLite repository: migrations, filters, pagination, idempotence, reopening after a kill."""

from __future__ import annotations

import sqlite3
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from coordinator.service.store import MIGRATIONS, Decision, RobotEvent, StatusChange, Store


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
    assert store.set_status("nope", "completed", 1.0) == (None, False)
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
        from coordinator.service.store import Decision, Store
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


def test_migration_2_moves_history_choice_and_outcome_out_of_old_records(tmp_path: Path) -> None:
    """A store written before migration 2 (record and history in one JSON column) opens with
    every decision intact, and its summaries come from the new columns."""
    import json

    path = tmp_path / "old.db"
    db = sqlite3.connect(path, isolation_level=None)
    db.execute("CREATE TABLE schema_migrations (version INTEGER PRIMARY KEY, applied_at REAL)")
    db.executescript(MIGRATIONS[0])
    db.execute("INSERT INTO schema_migrations VALUES (1, 0)")
    history = [
        {"status": "proposed", "at": 1.0, "reason": ""},
        {"status": "completed", "at": 2.0, "reason": "done"},
    ]
    record = {"choice": {"step": 4, "voa": 0.5}, "outcome": {"executed_cost": 3.0}, "n": 1}
    doc = json.dumps({"record": record, "history": history})
    db.execute(
        "INSERT INTO decisions VALUES ('d-old', 'r1', 'relocation', 4, 'completed', 1, 2, ?)",
        (doc,),
    )
    db.close()
    with Store(path) as s:
        assert s.schema_version() == len(MIGRATIONS)
        full = s.get_decision("d-old")
        assert full is not None and full.record == record
        assert [h.status for h in full.history] == ["proposed", "completed"]
        summary = s.list_decisions().items[0]
        assert summary.choice == record["choice"] and summary.outcome == record["outcome"]
        assert not hasattr(summary, "record")
        # Later changes go to the new columns and leave the record alone.
        s.set_outcome("d-old", {"finished": True})
        again = s.get_decision("d-old")
        assert again is not None and again.record["outcome"] == {
            "executed_cost": 3.0,
            "finished": True,
        }
        assert again.record["n"] == 1


def test_readers_see_every_commit_while_a_writer_works(store: Store) -> None:
    """Queries run on per-thread connections (WAL readers): each sees the writes committed
    before it, from any thread."""
    import threading

    seen: list[list[int]] = [[], [], []]

    def reader(mine: list[int]) -> None:
        for _ in range(20):
            mine.append(store.list_decisions(limit=1000).total)

    threads = [threading.Thread(target=reader, args=(mine,)) for mine in seen]
    for t in threads:
        t.start()
    for i in range(10, 30):
        assert store.add_decision(decision(i))
    for t in threads:
        t.join()
    assert store.list_decisions(limit=1000).total == 30
    for mine in seen:  # a thread never sees the count go back
        assert len(mine) == 20 and mine == sorted(mine) and 10 <= mine[0] and mine[-1] <= 30
    d = store.get_decision("d-29")
    assert d is not None and d.step == 39


def test_every_committed_decision_change_counts_as_a_write(store: Store) -> None:
    """``decision_writes`` is what REST answers are cached under: it must move on every change
    of a decision, and only then."""
    before = store.decision_writes
    assert store.add_decision(decision(42))
    assert store.decision_writes == before + 1
    assert not store.add_decision(decision(42))  # a replay writes nothing
    assert store.decision_writes == before + 1
    store.set_status("d-42", "cancelled", 200.0, "x")
    store.set_status("d-42", "cancelled", 201.0, "x")  # no change
    assert store.decision_writes == before + 2
    store.set_outcome("d-42", {"finished": True})
    assert store.decision_writes == before + 3
    store.list_decisions()
    store.get_decision("d-42")
    assert store.decision_writes == before + 3
