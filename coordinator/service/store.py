"""The coordinator's memory: decisions and robot events, in SQLite or PostgreSQL.

A repository: callers see pydantic models, never SQL rows — a decision is the wire contract's
:class:`~robots.wire.protocol.Decision`, its record a typed
:class:`~robots.wire.protocol.DecisionRecord`.  Writes are idempotent (a
decision or event id is written once; a replay is ignored), so a restarted coordinator can
re-publish or re-record without duplicating anything.

The SQL here is the same for both databases; what differs (connections, durability, the
schema's migrations) is in :mod:`~coordinator.service.databases` and
:mod:`~coordinator.service.migrations`.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, Generic, Literal, TypeVar, cast

from pydantic import BaseModel, Field

from coordinator.service.databases import Connection, Database, PostgresDatabase, open_database
from coordinator.service.migrations import SCHEMA_TABLE
from coordinator.service.records import header_json, whole_json
from robots.wire.protocol import (
    Choice,
    Decision,
    DecisionRecord,
    DecisionStatus,
    Kind,
    Outcome,
    StatusChange,
)


def _to(*statuses: DecisionStatus) -> frozenset[DecisionStatus]:
    return frozenset(statuses)


_ENDS = _to("failed", "cancelled")
#: Where each status may go next.  The flight phases also step back: a link that drops and
#: comes back, or a restart, finds the drone where it is (``dispatched`` again while it
#: re-takes the job, ``en_route`` when it must fly to the target once more); a dispatcher
#: without flight phases (the service takes any) goes from ``dispatched`` to ``completed``.
#: A decision without a dispatcher stays ``proposed`` (it stops being active when its robot
#: passes the step).  The last three have no way out: an ended decision stays ended.
TRANSITIONS: dict[DecisionStatus, frozenset[DecisionStatus]] = {
    "proposed": _to("dispatched") | _ENDS,
    "dispatched": _to("en_route", "assisting", "completed") | _ENDS,
    "en_route": _to("dispatched", "assisting") | _ENDS,
    "assisting": _to("dispatched", "en_route", "completed") | _ENDS,
    "completed": _to(),
    "failed": _to(),
    "cancelled": _to(),
}
#: Statuses in which a decision still holds its robot and the helper: those it can leave.
ACTIVE: tuple[DecisionStatus, ...] = tuple(s for s, nexts in TRANSITIONS.items() if nexts)


class TransitionError(ValueError):
    """A status change the lifecycle (``TRANSITIONS``) does not have."""


EventKind = Literal["online", "offline", "plan"]

_SUMMARY_COLUMNS = (
    "id, robot_id, kind, step, status, created_at, updated_at, history, choice, outcome, drone_id"
)
_DECISION_COLUMNS = _SUMMARY_COLUMNS + ", header"
_FULL_FROM = "decisions JOIN decision_records USING (id)"


class DecisionSummary(BaseModel):
    """A decision without the bulk of its record: what it chose (``choice``: robot, kind,
    step, voa, score), its status history and, once known, its realised ``outcome``."""

    id: str
    robot_id: str
    kind: Kind
    step: int
    status: DecisionStatus
    created_at: float
    updated_at: float
    choice: Choice
    outcome: Outcome | None = None
    history: list[StatusChange] = Field(default_factory=list)
    #: The drone flying it (None: no drone attached).
    drone_id: str | None = None


class RobotEvent(BaseModel):
    id: str
    robot_id: str
    event: EventKind
    at: float
    detail: dict[str, Any] = Field(default_factory=dict)


T = TypeVar("T")


class Page(BaseModel, Generic[T]):
    items: list[T]
    total: int


@dataclass(frozen=True)
class DecisionQuery:
    """Which decisions a page lists: filters (``since`` inclusive, ``until`` exclusive, on
    ``created_at``; None: any) and the page."""

    robot_id: str | None = None
    status: str | None = None
    kind: str | None = None
    drone_id: str | None = None
    since: float | None = None
    until: float | None = None
    limit: int = 50
    offset: int = 0

    def where(self) -> tuple[str, list[object]]:
        return sql_filters(
            [
                ("robot_id = ?", self.robot_id),
                ("status = ?", self.status),
                ("kind = ?", self.kind),
                ("drone_id = ?", self.drone_id),
                ("created_at >= ?", self.since),
                ("created_at < ?", self.until),
            ]
        )


class Store:
    """Open with ``with Store(path) as store:``; safe to share between threads.

    The schema of every table is here (``MIGRATIONS``); the decisions and robot events are
    read and written here too.  The operating records (tokens, audit, control state, policy)
    have repositories of their own beside this module, on :meth:`transaction` and
    :meth:`reading`."""

    def __init__(self, path: str | Path) -> None:
        """``path``: a SQLite file, ``:memory:``, or a ``postgresql://`` URL."""
        self.path = str(path)
        self.database: Database = open_database(self.path)
        #: What its driver raises (a query refused, the server gone), for callers to catch.
        self.errors = self.database.errors
        self._db: Any = None
        self._lock = threading.Lock()
        # Readers get a connection per thread: they never wait for the writer (WAL mode;
        # PostgreSQL's snapshots), so a list request is not held up by a decision's fsync.
        self._local = threading.local()
        self._readers: list[Any] = []
        #: Committed changes to decisions by this store (read it before a query: answers
        #: cached under an older count are stale).
        self.decision_writes = 0

    # --- lifecycle ---------------------------------------------------------------------------

    def open(self) -> Store:
        self._db = self.database.writer()
        self._migrate()
        return self

    def close(self) -> None:
        with self._lock:
            if self._db is not None:
                self._db.close()
                self._db = None
            for reader in self._readers:
                reader.close()
            self._readers.clear()
            self._local = threading.local()

    def __enter__(self) -> Store:
        return self.open()

    def __exit__(
        self, t: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    @property
    def is_open(self) -> bool:
        return self._db is not None

    @property
    def is_postgres(self) -> bool:
        return isinstance(self.database, PostgresDatabase)

    def _conn(self) -> Connection:
        if self._db is None:
            raise RuntimeError("store is closed")
        return cast(Connection, self._db)

    @contextmanager
    def reading(self) -> Iterator[Connection]:
        """A connection for queries: this thread's own, or the writer's (under its lock) for
        an in-memory store, which other connections cannot see."""
        if not self.database.shared:
            with self._lock:
                yield self._conn()
            return
        db = getattr(self._local, "db", None)
        if db is not None and self.database.broken(db):  # a server that restarted: a new
            with self._lock:  # session, so one lost connection is one failed query at most
                if db in self._readers:
                    self._readers.remove(db)
            db = None
        if db is None:
            self._conn()  # refuse when closed
            db = self.database.reader()
            self._local.db = db
            with self._lock:
                self._readers.append(db)
        yield db

    @contextmanager
    def transaction(self) -> Iterator[Connection]:
        """One write transaction on the writer connection, under the writer lock: committed
        when the block ends (also by ``return``), rolled back if it raises.  A transaction
        that changed a row counts in ``decision_writes`` once committed (readers' caches key
        on it, so it must not move before the data it stands for is visible)."""
        with self._lock:
            db = self._conn()
            before = self.database.changes(db)
            db.execute(self.database.begin)
            try:
                yield db
            except BaseException:
                self._rollback(db)
                raise
            db.execute("COMMIT")
            if self.database.changes(db) != before:
                self.decision_writes += 1

    def _rollback(self, db: Connection) -> None:
        try:
            db.execute("ROLLBACK")
        except self.errors:  # the connection is gone: so is the transaction
            pass

    def try_lead(self, fleet: str) -> bool:
        """Whether this store's writer leads ``fleet`` (a PostgreSQL advisory lock, taken if
        it is free; a SQLite store always leads): :mod:`coordinator.service.leadership`."""
        with self._lock:
            return self.database.try_lead(self._conn(), fleet)

    def reconnect(self) -> bool:
        """A new writer connection if the server lost the old one (True then).  Only for a
        coordinator that does not lead: a new session does not hold the old one's lock."""
        with self._lock:
            if self._db is None or not self.database.broken(self._db):
                return False
            self._db.close()
            self._db = self.database.writer()
            return True

    def ping(self) -> None:
        """A round trip on the writer's connection: raises ``self.errors`` if it is gone."""
        with self._lock:
            self._conn().execute("SELECT 1").fetchone()

    def _migrate(self) -> None:
        db = self._conn()
        with self._lock:
            db.execute(SCHEMA_TABLE)
            row = db.execute("SELECT COALESCE(MAX(version), 0) FROM schema_migrations").fetchone()
            for version, script in enumerate(self.database.migrations(), start=1):
                if version <= row[0]:
                    continue
                db.execute(self.database.begin)
                try:
                    for statement in script.split(";"):
                        if statement.strip():
                            db.execute(statement)
                    db.execute(
                        "INSERT INTO schema_migrations VALUES (?, ?)", (version, time.time())
                    )
                    db.execute("COMMIT")
                except BaseException:
                    self._rollback(db)
                    raise

    def schema_version(self) -> int:
        with self._lock:
            row = self._conn().execute("SELECT MAX(version) FROM schema_migrations").fetchone()
        return int(row[0] or 0)

    # --- decisions ---------------------------------------------------------------------------

    def add_decision(self, d: Decision, record_json: bytes | None = None) -> bool:
        """Insert ``d``; False (and nothing written) if its id is already stored.
        ``record_json``, when given, is the record as JSON (without ``outcome``:
        ``records.record_json``) and is stored instead of ``d.record``'s serialisation (which
        it extends with the robots, so it begins with the header's JSON: checked)."""
        outcome = d.record.outcome
        header = header_json(d.record)
        if record_json is not None and not record_json.startswith(header[:-1]):
            raise ValueError(f"decision {d.id}: the record JSON is not this decision's record")
        with self.transaction() as db:
            cur = db.execute(
                f"INSERT INTO decisions ({_DECISION_COLUMNS}) "
                "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?) ON CONFLICT DO NOTHING",
                (
                    d.id,
                    d.robot_id,
                    d.kind,
                    d.step,
                    d.status,
                    d.created_at,
                    d.updated_at,
                    json.dumps([h.model_dump() for h in d.history]),
                    d.record.choice.model_dump_json(),
                    None if outcome is None else outcome.model_dump_json(),
                    d.record.drone_id,
                    header.decode(),
                ),
            )
            added = cur.rowcount == 1
            if added:
                text = (
                    d.record.model_dump_json(exclude={"outcome"})
                    if record_json is None
                    else record_json.decode()
                )
                db.execute("INSERT INTO decision_records VALUES (?, ?)", (d.id, text))
        return added

    def trim_records(self, keep: int) -> int:
        """Keep the whole records of the ``keep`` newest decisions; older ones keep only
        their header (``robots`` left empty), once.  The number of records trimmed now.
        SQLite reuses the pages freed, so the file stops growing with the robots' part."""
        with self.transaction() as db:
            row = db.execute("SELECT value FROM control WHERE key = 'records_trimmed'").fetchone()
            cutoff = db.execute(
                "SELECT created_at FROM decisions ORDER BY created_at DESC LIMIT 1 OFFSET ?",
                (keep,),
            ).fetchone()
            if cutoff is None:
                return 0
            since = -1e300 if row is None else float(row[0])
            cur = db.execute(
                # The header is a JSON object without robots: closed again after an empty
                # one, as SQLite's json_set would (PostgreSQL has no such function on text).
                "UPDATE decision_records SET record = (SELECT substr(d.header, 1, "
                "length(d.header) - 1) || ',\"robots\":{}}' "
                "FROM decisions d WHERE d.id = decision_records.id) WHERE id IN "
                "(SELECT id FROM decisions WHERE created_at > ? AND created_at <= ? "
                "AND header IS NOT NULL)",
                (since, cutoff[0]),
            )
            db.execute(
                "INSERT INTO control (key, value) VALUES ('records_trimmed', ?) "
                "ON CONFLICT (key) DO UPDATE SET value = excluded.value",
                (repr(float(cutoff[0])),),
            )
            return cur.rowcount

    def set_status(
        self, decision_id: str, status: DecisionStatus, at: float, reason: str = "", by: str = ""
    ) -> tuple[Decision | None, bool]:
        """Move a decision to ``status`` (appending to its history, with who did it: ``by``,
        when a person did); ``(decision, changed)``.
        Setting the status it already has changes nothing, so replays are harmless; a change
        ``TRANSITIONS`` does not allow (e.g. out of an ended status) raises TransitionError
        and changes nothing."""
        with self.transaction() as db:
            row = db.execute(
                "SELECT status, history FROM decisions WHERE id = ?", (decision_id,)
            ).fetchone()
            if row is None or row[0] == status:
                return (None if row is None else self._get(decision_id)), False
            if status not in TRANSITIONS.get(row[0], frozenset()):
                raise TransitionError(f"decision {decision_id}: {row[0]} → {status} not allowed")
            history = json.loads(row[1])
            history.append(StatusChange(status=status, at=at, reason=reason, by=by).model_dump())
            db.execute(
                "UPDATE decisions SET status = ?, updated_at = ?, history = ? WHERE id = ?",
                (status, at, json.dumps(history), decision_id),
            )
            return self._get(decision_id), True

    def add_note(self, decision_id: str, at: float, reason: str) -> tuple[Decision | None, bool]:
        """Append a history entry with the decision's current status and ``reason`` (what
        happened without a change of status, e.g. a flight resumed after a restart);
        ``(decision, changed)``.  An entry equal to the last one is not repeated."""
        with self.transaction() as db:
            row = db.execute(
                "SELECT status, history FROM decisions WHERE id = ?", (decision_id,)
            ).fetchone()
            if row is None:
                return None, False
            history = json.loads(row[1])
            if history and (history[-1]["status"], history[-1]["reason"]) == (row[0], reason):
                return self._get(decision_id), False
            history.append(StatusChange(status=row[0], at=at, reason=reason).model_dump())
            db.execute(
                "UPDATE decisions SET updated_at = ?, history = ? WHERE id = ?",
                (at, json.dumps(history), decision_id),
            )
            return self._get(decision_id), True

    def set_outcome(self, decision_id: str, outcome: Outcome) -> Decision | None:
        """Set the decision's ``outcome`` (the realised result, for evaluation only); the
        status and history are left alone."""
        with self.transaction() as db:
            cur = db.execute(
                "UPDATE decisions SET outcome = ? WHERE id = ?",
                (outcome.model_dump_json(), decision_id),
            )
            if cur.rowcount == 0:
                return None
            return self._get(decision_id)

    def has_decision(self, decision_id: str) -> bool:
        with self.reading() as db:
            row = db.execute("SELECT 1 FROM decisions WHERE id = ?", (decision_id,)).fetchone()
        return row is not None

    def get_decision(self, decision_id: str) -> Decision | None:
        """The decision with its record's header: ``record.robots`` is left empty, as in every
        decision the service holds (a thousand robots' part is megabytes, only ever handled as
        JSON: :meth:`record_text`, :meth:`decision_json`)."""
        with self.reading() as db:
            return self._get(decision_id, db)

    def _get(self, decision_id: str, db: Connection | None = None) -> Decision | None:
        row = (
            (db or self._conn())
            .execute(f"SELECT {_DECISION_COLUMNS} FROM decisions WHERE id = ?", (decision_id,))
            .fetchone()
        )
        return _decision(row) if row else None

    def record_text(self, decision_id: str) -> bytes | None:
        """The decision's whole record as stored: JSON, without its outcome (which the
        decision itself carries); it never changes once written."""
        with self.reading() as db:
            row = db.execute(
                "SELECT record FROM decision_records WHERE id = ?", (decision_id,)
            ).fetchone()
        return None if row is None else row[0].encode()

    def decision_json(self, decision_id: str) -> bytes | None:
        """The whole decision — its record with every robot considered — as JSON, assembled
        from the stored text: parsing a megabyte record into objects only to serialise it
        again would take ~0.1 s of the interpreter per thousand robots."""
        with self.reading() as db:
            row = db.execute(
                f"SELECT {_DECISION_COLUMNS}, record FROM {_FULL_FROM} WHERE id = ?",
                (decision_id,),
            ).fetchone()
        return None if row is None else whole_json(_decision(row), row[-1].encode())

    def list_decisions(
        self, query: DecisionQuery | None = None, /, **fields: Any
    ) -> Page[DecisionSummary]:
        """Summaries, newest first (``query``, or its fields given by name)."""
        q = query if query is not None else DecisionQuery(**fields)
        total, rows = self._page(q, _SUMMARY_COLUMNS, "decisions")
        return Page[DecisionSummary](items=[_summary(r) for r in rows], total=total)

    def decisions_json(self, query: DecisionQuery, full: bool = False) -> bytes:
        """The page :meth:`list_decisions` lists as ``{"items", "total"}`` JSON: summaries, or
        with ``full`` whole decisions (:meth:`decision_json`: heavy with a large fleet)."""
        if not full:
            return self.list_decisions(query).model_dump_json().encode()
        total, rows = self._page(query, f"{_DECISION_COLUMNS}, record", _FULL_FROM)
        items = b",".join(whole_json(_decision(r), r[-1].encode()) for r in rows)
        return b'{"items":[' + items + b'],"total":%d}' % total

    def _page(self, q: DecisionQuery, columns: str, source: str) -> tuple[int, list[Any]]:
        """The total ``q`` matches and its page of rows (``columns`` of ``source``), newest
        first, read together on this thread's reader."""
        where, args = q.where()
        with self.reading() as db:
            total = db.execute(f"SELECT COUNT(*) FROM decisions{where}", args).fetchone()[0]
            rows = db.execute(
                f"SELECT {columns} FROM {source}{where} "
                "ORDER BY created_at DESC, id LIMIT ? OFFSET ?",
                [*args, q.limit, q.offset],
            ).fetchall()
        return int(total), rows

    def active_decisions(self) -> list[Decision]:
        marks = ",".join("?" * len(ACTIVE))
        with self._lock:
            rows = (
                self._conn()
                .execute(
                    f"SELECT {_DECISION_COLUMNS} FROM decisions "
                    f"WHERE status IN ({marks}) "
                    "ORDER BY created_at",
                    ACTIVE,
                )
                .fetchall()
            )
        return [_decision(r) for r in rows]

    def count_by_status(self) -> dict[str, int]:
        with self.reading() as db:
            rows = db.execute("SELECT status, COUNT(*) FROM decisions GROUP BY status").fetchall()
        return {str(s): int(n) for s, n in rows}

    # --- robot events ------------------------------------------------------------------------

    def add_event(self, e: RobotEvent) -> bool:
        with self._lock:
            cur = self._conn().execute(
                "INSERT INTO robot_events VALUES (?, ?, ?, ?, ?) ON CONFLICT DO NOTHING",
                (e.id, e.robot_id, e.event, e.at, json.dumps(e.detail)),
            )
        return cur.rowcount == 1

    def last_presence(self, robot_id: str) -> str | None:
        """The robot's latest ``online`` or ``offline`` event (None: neither yet)."""
        with self.reading() as db:
            row = db.execute(
                "SELECT event FROM robot_events WHERE robot_id = ? AND event != 'plan' "
                "ORDER BY at DESC, id DESC LIMIT 1",
                (robot_id,),
            ).fetchone()
        return None if row is None else str(row[0])

    def robots_last_online(self) -> list[str]:
        """Robots whose latest presence event is ``online``."""
        with self.reading() as db:
            rows = db.execute(
                "SELECT robot_id, event FROM robot_events e WHERE event != 'plan' AND at = "
                "(SELECT MAX(at) FROM robot_events f WHERE f.robot_id = e.robot_id "
                "AND f.event != 'plan')"
            ).fetchall()
        return sorted({str(r) for r, ev in rows if ev == "online"})

    def list_events(
        self, *, robot_id: str | None = None, limit: int = 50, offset: int = 0
    ) -> Page[RobotEvent]:
        where, args = sql_filters([("robot_id = ?", robot_id)])
        with self.reading() as db:
            total = db.execute(f"SELECT COUNT(*) FROM robot_events{where}", args).fetchone()[0]
            rows = db.execute(
                f"SELECT id, robot_id, event, at, detail FROM robot_events{where} "
                "ORDER BY at DESC, id LIMIT ? OFFSET ?",
                [*args, limit, offset],
            ).fetchall()
        items = [
            RobotEvent(id=i, robot_id=r, event=ev, at=at, detail=json.loads(det))
            for i, r, ev, at, det in rows
        ]
        return Page[RobotEvent](items=items, total=int(total))


def sql_filters(pairs: list[tuple[str, object]]) -> tuple[str, list[object]]:
    used = [(sql, v) for sql, v in pairs if v is not None]
    if not used:
        return "", []
    return " WHERE " + " AND ".join(sql for sql, _ in used), [v for _, v in used]


def _summary(row: tuple[Any, ...]) -> DecisionSummary:
    did, robot_id, kind, step, status, created, updated, history, choice, outcome, drone = row[:11]
    return DecisionSummary(
        id=did,
        robot_id=robot_id,
        kind=kind,
        step=step,
        status=status,
        created_at=created,
        updated_at=updated,
        choice=Choice.model_validate_json(choice),
        outcome=Outcome.model_validate_json(outcome) if outcome else None,
        history=json.loads(history),
        drone_id=drone,
    )


def _decision(row: tuple[Any, ...]) -> Decision:
    """A decision from its row (``_DECISION_COLUMNS``): its record's header, the outcome."""
    s = _summary(row)
    record = DecisionRecord.model_validate_json(row[11])
    if s.outcome is not None:
        record = record.model_copy(update={"outcome": s.outcome})
    return Decision(
        id=s.id,
        robot_id=s.robot_id,
        kind=s.kind,
        step=s.step,
        status=s.status,
        created_at=s.created_at,
        updated_at=s.updated_at,
        record=record,
        history=s.history,
    )
