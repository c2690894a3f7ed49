"""The repository on both databases — SQLite and a real PostgreSQL server (tests/postgres.py)
— migrations, filters, pagination, idempotence, reopening after a kill; and what is SQLite's
own (its PRAGMAs, its old stores' migrations, its file's growth)."""

from __future__ import annotations

import json
import sqlite3
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from coordinator.decide.normalise import Scored
from coordinator.service.decisions import decision_record
from coordinator.service.migrations import POSTGRES, SQLITE
from coordinator.service.store import (
    Decision,
    DecisionQuery,
    RobotEvent,
    StatusChange,
    Store,
)
from coordinator.settings import CoordinatorSettings
from robots.wire.protocol import DecisionRecord, Kind, Outcome


def record(robot: str = "r1", kind: Kind = "relocation", step: int = 10) -> DecisionRecord:
    return decision_record(CoordinatorSettings(), "v", "p1", Scored(robot, kind, step, 0.5, 0.1))


def decision(i: int, robot: str = "r1", kind: Kind = "relocation", at: float = 100.0) -> Decision:
    return Decision(
        id=f"d-{i}",
        robot_id=robot,
        kind=kind,
        step=10 + i,
        status="proposed",
        created_at=at + i,
        updated_at=at + i,
        record=record(robot, kind, 10 + i),
        history=[StatusChange(status="proposed", at=at + i)],
    )


@pytest.fixture(params=["sqlite", pytest.param("postgresql", marks=pytest.mark.process)])
def url(request: pytest.FixtureRequest, tmp_path: Path) -> str:
    """A new store's location: a SQLite file, or an empty database on a real server."""
    if request.param == "sqlite":
        return str(tmp_path / "voa.db")
    return str(request.getfixturevalue("postgres_url"))


@pytest.fixture
def store(url: str) -> Store:
    with Store(url) as s:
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
        assert s.schema_version() == len(SQLITE)
        db = sqlite3.connect(s.path)
        assert db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        db.close()
    with Store(tmp_path / "a" / "voa.db") as s:  # migrations are not applied twice
        assert s.schema_version() == len(SQLITE)


def _columns_sqlite(path: str) -> dict[str, list[str]]:
    db = sqlite3.connect(path)
    tables = [
        r[0]
        for r in db.execute(
            "SELECT name FROM sqlite_master WHERE type = 'table' AND name NOT LIKE 'sqlite_%'"
        )
    ]
    out = {t: sorted(r[1] for r in db.execute(f"PRAGMA table_info({t})")) for t in tables}
    db.close()
    return out


@pytest.mark.process
def test_both_dialects_make_the_same_schema(tmp_path: Path, postgres_url: str) -> None:
    """Every table and column of SQLite's migrations, and no other, on PostgreSQL — and
    timestamps stored there as doubles, not rounded to single precision."""
    import psycopg

    with Store(tmp_path / "voa.db"):
        pass
    with Store(postgres_url) as s:
        assert s.is_postgres and s.schema_version() == len(POSTGRES) == len(SQLITE)
        s.add_decision(decision(1, at=1_765_000_000.123))
        assert s.get_decision("d-1").created_at == 1_765_000_001.123  # type: ignore[union-attr]
    with psycopg.connect(postgres_url) as conn:
        rows = conn.execute(
            "SELECT table_name, column_name FROM information_schema.columns "
            "WHERE table_schema = 'public'"
        ).fetchall()
    pg: dict[str, list[str]] = {}
    for table, column in rows:
        pg.setdefault(table, []).append(column)
    assert {t: sorted(c) for t, c in pg.items()} == _columns_sqlite(str(tmp_path / "voa.db"))
    with Store(postgres_url) as s:  # migrations are not applied twice
        assert s.schema_version() == len(POSTGRES)


@pytest.mark.process
def test_a_postgres_store_names_an_unreachable_server(postgres_server: object) -> None:
    from coordinator.service.databases import redact

    url = "postgresql://voa:secret@127.0.0.1:1/nope"
    with pytest.raises(Store(url).errors) as err:
        Store(url).open()
    assert "127.0.0.1" in str(err.value) and redact(url) == "postgresql://voa:***@127.0.0.1:1/nope"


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


def test_reopen_after_a_killed_writer(url: str) -> None:
    path = url
    script = textwrap.dedent(f"""
        import os, signal
        from coordinator.service.store import Decision, Store
        from robots.wire.protocol import DecisionRecord
        record = DecisionRecord.model_validate_json({record().model_dump_json()!r})
        s = Store({str(path)!r}).open()
        for i in range(50):
            s.add_decision(Decision(id=f"d-{{i}}", robot_id="r1", kind="relocation", step=i,
                                    status="proposed", created_at=i, updated_at=i, record=record))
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
                record=record(),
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
    db.executescript(SQLITE[0])
    db.execute("INSERT INTO schema_migrations VALUES (1, 0)")
    history = [
        {"status": "proposed", "at": 1.0, "reason": ""},
        {"status": "completed", "at": 2.0, "reason": "done"},
    ]
    old = record(step=4).model_dump() | {"outcome": {"executed_cost": 3.0}}
    doc = json.dumps({"record": old, "history": history})
    db.execute(
        "INSERT INTO decisions VALUES ('d-old', 'r1', 'relocation', 4, 'completed', 1, 2, ?)",
        (doc,),
    )
    db.close()
    with Store(path) as s:
        assert s.schema_version() == len(SQLITE)
        full = s.get_decision("d-old")
        assert full is not None and full.record == DecisionRecord.model_validate(old)
        assert full.record.outcome == Outcome(executed_cost=3.0)
        assert [h.status for h in full.history] == ["proposed", "completed"]
        summary = s.list_decisions().items[0]
        assert summary.choice == full.record.choice and summary.outcome == full.record.outcome
        assert not hasattr(summary, "record")
        # Later changes go to the new columns and leave the record alone.
        s.set_outcome("d-old", Outcome(executed_cost=3.0, finished=True))
        again = s.get_decision("d-old")
        assert again is not None and again.record.outcome == Outcome(
            executed_cost=3.0, finished=True
        )
        assert again.record.model_copy(update={"outcome": None}) == record(step=4)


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
    store.set_outcome("d-42", Outcome(finished=True))
    assert store.decision_writes == before + 3
    store.list_decisions()
    store.get_decision("d-42")
    assert store.decision_writes == before + 3


def test_a_whole_decision_is_its_stored_record_spliced_into_its_header(url: str) -> None:
    """Decisions read from the store carry their record's header (what the service works
    with); a whole one — every robot considered — comes as JSON straight from the stored text,
    and that JSON is the typed Decision, outcome and all."""
    import json

    from coordinator.service.records import record_json, robot_fragment, robots_json
    from robots.wire.protocol import (
        BeliefMsg,
        CandidateScore,
        KindScores,
        NoiseMsg,
        PlanMsg,
        RobotInputs,
        RobotRecord,
    )

    inputs = RobotInputs(
        plan=PlanMsg(
            robot_id="r1",
            plan_id="p1",
            waypoints=[(0.0, 0.0), (4.0, 0.0)],
            noise=NoiseMsg(q=((0.1, 0.0), (0.0, 0.1))),
        ),
        belief=BeliefMsg(
            robot_id="r1",
            plan_id="p1",
            seq=1,
            stamp=1.0,
            step=1,
            mean=(1.0, 0.0),
            cov=((0.1, 0.0), (0.0, 0.1)),
        ),
        online_since=1.0,
        kinds={
            "relocation": KindScores(
                expected_cost=1.0,
                path_length=4.0,
                candidates=(CandidateScore(step=2, flight_s=1.0, voa=0.5, score=0.125),),
            )
        },
    )
    frag = robot_fragment(inputs)
    raw = record_json(decision(1).record, robots_json([("r1", frag, 1), ("r2", frag, 0)]))
    with Store(url) as s:
        with pytest.raises(ValueError, match="not this decision's record"):
            s.add_decision(decision(2), raw)
        assert s.add_decision(decision(1), raw)
        s.set_outcome("d-1", Outcome(predicted_voa=0.5))
        d = s.get_decision("d-1")
        assert d is not None and d.record.robots == {}
        assert d.record.choice == decision(1).record.choice
        assert d.record.outcome == Outcome(predicted_voa=0.5)
        assert s.record_text("d-1") == raw
        body = s.decision_json("d-1")
        assert body is not None
        whole = Decision.model_validate_json(body)
        assert whole.record.robots["r2"] == RobotRecord(**dict(inputs), current_step=0)
        robots = whole.record.robots
        assert whole == d.model_copy(
            update={"record": d.record.model_copy(update={"robots": robots})}
        )
        page = json.loads(s.decisions_json(DecisionQuery(), full=True))
        assert page["total"] == 1 and Decision.model_validate(page["items"][0]) == whole
        summaries = json.loads(s.decisions_json(DecisionQuery()))
        assert summaries == json.loads(s.list_decisions().model_dump_json())
        assert s.decision_json("nope") is None and s.record_text("nope") is None


def test_old_records_keep_their_header_only(url: str) -> None:
    """``trim_records``: the newest N keep every robot considered, older ones their header
    (summary, history, choice and outcome untouched), each trimmed once; the file stops
    growing with the robots' part (SQLite reuses the freed pages)."""
    from coordinator.service.records import record_json

    robots = b'{"r1":{"bulk":"' + b"x" * 200_000 + b'"}}'
    with Store(url) as s:
        for i in range(6):
            d = decision(i)
            s.add_decision(d, record_json(d.record, robots))
        assert s.trim_records(4) == 2 and s.trim_records(4) == 0
        for i in range(6):
            text = s.record_text(f"d-{i}")
            assert text is not None
            whole = len(text) > 200_000
            assert whole == (i >= 2), i
        trimmed = json.loads(s.decision_json("d-0") or b"")
        assert trimmed["record"]["robots"] == {} and trimmed["record"]["choice"]["step"] == 10
        assert s.get_decision("d-0") == decision(0)
        assert s.list_decisions(limit=10).total == 6
        if s.is_postgres:
            return
        size = _checkpointed_size(Path(url))
        for i in range(6, 30):
            d = decision(i)
            s.add_decision(d, record_json(d.record, robots))
            s.trim_records(4)
        s.trim_records(4)
        # 24 more records of 200 kB, all but 4 trimmed: the file grows by far less than them.
        assert _checkpointed_size(Path(url)) < size + 8 * 210_000 < size + 24 * 200_000


def _checkpointed_size(path: Path) -> int:
    db = sqlite3.connect(path)
    db.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    db.close()
    return path.stat().st_size


def test_the_operating_records_on_either_database(url: str) -> None:
    """Tokens, the audit trail and the policy versions — repositories of their own on the
    store's connections — read back what they wrote, with keys and upserts as on SQLite."""
    from coordinator.service.audit import AuditLog, AuditQuery
    from coordinator.service.policy import Policy, PolicyVersions
    from coordinator.service.tokens import TokenRepository

    with Store(url) as s:
        tokens = TokenRepository(s)
        record, secret = tokens.create("operator", "ops", at=5.0)
        assert tokens.lookup(secret) == record and tokens.list() == [record]
        tokens.touch({record.id: 7.5})
        assert tokens.get(record.id).last_used == 7.5  # type: ignore[union-attr]
        assert tokens.revoke(record.id, at=9.0).revoked_at == 9.0 and tokens.lookup(secret) is None
        audit = AuditLog(s, clock=lambda: 11.0)
        first = audit.record("alice", "dispatch.pause", "fleet", reason="test")
        second = audit.record("bob", "policy.put", "policy")
        assert second.seq == first.seq + 1  # keys the database made, in order
        page = audit.page(AuditQuery(actor="alice"))
        assert page.total == 1 and page.items[0].detail == {"reason": "test"}
        policies = PolicyVersions(s)
        settings = CoordinatorSettings()
        policy = Policy(**{f: getattr(settings, f) for f in Policy.model_fields})
        assert policies.add(policy, "alice", 12.0).version == 1
        assert policies.add(policy, "bob", 13.0).version == 2
        latest = policies.latest()
        assert latest is not None and latest.version == 2 and latest.actor == "bob"
        with s.transaction() as db:  # the control upsert, twice: one row, the last value
            for value in ("a", "b"):
                db.execute(
                    "INSERT INTO control (key, value) VALUES (?, ?) "
                    "ON CONFLICT (key) DO UPDATE SET value = excluded.value",
                    ("k", value),
                )
        with s.reading() as db:
            assert db.execute("SELECT value FROM control WHERE key = 'k'").fetchall() == [("b",)]
