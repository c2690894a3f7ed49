"""The two databases the store runs on, and what differs between them.

SQLite (a file; the embedded default) and PostgreSQL (``postgresql://…``, through psycopg 3)
take the same SQL for everything the repositories say — upserts are written ``INSERT … ON
CONFLICT``, new rows' keys come back with ``RETURNING``, both of which SQLite has had since
3.35 — so the repositories stay dialect-free.  What does differ lives here: how a connection
is opened and tuned (SQLite's PRAGMAs), how a write transaction begins (SQLite's ``BEGIN
IMMEDIATE`` takes the write lock up front, so two writers never deadlock upgrading a read
lock; PostgreSQL's row locks need no such thing), the placeholders (psycopg takes ``%s``, the
repositories write ``?``), and the schema's types and JSON functions, in the migrations.

A PostgreSQL store is also where several coordinators meet: :meth:`Database.try_lead` takes a
session-level advisory lock on the writer's connection, so the process that holds it is the
one whose writes go through, and it loses both at once when it dies (docs/standby.md).
"""

from __future__ import annotations

import functools
import hashlib
import re
import sqlite3
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any, Protocol

POSTGRES_SCHEMES = ("postgresql://", "postgres://")


def is_postgres(url: str) -> bool:
    return url.startswith(POSTGRES_SCHEMES)


class Cursor(Protocol):
    rowcount: int

    def fetchone(self) -> Any: ...

    def fetchall(self) -> list[Any]: ...


class Connection(Protocol):
    """What the repositories use of a connection: DB-API ``execute`` with ``?`` marks."""

    def execute(self, sql: str, params: Sequence[Any] = ()) -> Cursor: ...

    def executemany(self, sql: str, seq: Iterable[Sequence[Any]]) -> Any: ...


class Database(Protocol):
    """One database: how to open its connections and what its SQL looks like."""

    #: The errors its driver raises (a query refused, the server gone).
    errors: tuple[type[BaseException], ...]
    #: Begins a write transaction.
    begin: str
    #: Whether other connections can see the writer's data (not so for ``:memory:``).
    shared: bool

    def writer(self) -> Any: ...

    def reader(self) -> Any: ...

    def changes(self, conn: Any) -> int: ...

    def broken(self, conn: Any) -> bool: ...

    def migrations(self) -> list[str]: ...

    def try_lead(self, conn: Any, fleet: str) -> bool: ...


class SqliteDatabase:
    """A file (or ``:memory:``).  WAL journal with ``synchronous=FULL``: WAL with ``NORMAL``
    already survives a killed process, but may lose the last commits on a power cut or OS
    crash; decisions are an audit trail, written a few times per second at most, so the
    fsync per commit is cheap.  Readers never wait for the writer in WAL mode."""

    errors: tuple[type[BaseException], ...] = (sqlite3.Error,)
    begin = "BEGIN IMMEDIATE"

    def __init__(self, path: str) -> None:
        self.path = path
        self.shared = path != ":memory:"

    def writer(self) -> sqlite3.Connection:
        if self.shared:
            Path(self.path).parent.mkdir(parents=True, exist_ok=True)
        db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None)
        db.execute("PRAGMA journal_mode=WAL")
        db.execute("PRAGMA synchronous=FULL")
        db.execute("PRAGMA busy_timeout=5000")
        return db

    def reader(self) -> sqlite3.Connection:
        db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None)
        db.execute("PRAGMA query_only=ON")
        db.execute("PRAGMA busy_timeout=5000")
        return db

    def changes(self, conn: Any) -> int:
        return conn.total_changes

    def broken(self, conn: Any) -> bool:
        return False  # a file does not go away under an open connection

    def migrations(self) -> list[str]:
        from coordinator.service.migrations import SQLITE

        return SQLITE

    def try_lead(self, conn: Any, fleet: str) -> bool:
        """A SQLite file has one coordinator: it always leads."""
        return True


class PgConnection:
    """A psycopg connection that takes the repositories' ``?`` placeholders and counts the
    rows its statements changed (SQLite's ``total_changes``)."""

    def __init__(self, conn: Any) -> None:
        self.raw = conn
        self.total_changes = 0

    def execute(self, sql: str, params: Sequence[Any] = ()) -> Any:
        cur = self.raw.execute(_pg_sql(sql), tuple(params) if params else None)
        if cur.rowcount > 0 and not _is_query(sql):
            self.total_changes += cur.rowcount
        return cur

    def executemany(self, sql: str, seq: Iterable[Sequence[Any]]) -> Any:
        with self.raw.cursor() as cur:
            cur.executemany(_pg_sql(sql), [tuple(p) for p in seq])
            if cur.rowcount > 0:
                self.total_changes += cur.rowcount
        return cur

    def close(self) -> None:
        self.raw.close()


class PostgresDatabase:
    """A PostgreSQL server.  Every connection is in autocommit mode: the store's
    ``transaction`` says ``BEGIN`` and ``COMMIT`` itself, as it does for SQLite."""

    begin = "BEGIN"
    shared = True

    def __init__(self, url: str, connect_timeout_s: float = 5.0) -> None:
        import psycopg

        self.url = url
        self.errors: tuple[type[BaseException], ...] = (psycopg.Error,)
        self.connect_timeout_s = connect_timeout_s

    def _connect(self) -> PgConnection:
        import psycopg

        conn = psycopg.connect(
            self.url,
            autocommit=True,
            connect_timeout=max(1, int(self.connect_timeout_s)),
            application_name="voa-coordinator",
        )
        return PgConnection(conn)

    def writer(self) -> PgConnection:
        return self._connect()

    def reader(self) -> PgConnection:
        conn = self._connect()
        conn.execute("SET default_transaction_read_only = on")
        return conn

    def changes(self, conn: Any) -> int:
        return conn.total_changes

    def broken(self, conn: Any) -> bool:
        """The server closed or lost this session (restarted, or it was terminated)."""
        return bool(conn.raw.broken or conn.raw.closed)

    def migrations(self) -> list[str]:
        from coordinator.service.migrations import POSTGRES

        return POSTGRES

    def try_lead(self, conn: Any, fleet: str) -> bool:
        """Take the fleet's advisory lock on ``conn`` (the writer's) if it is free.  It is
        held by that session, so it is released when the connection closes — at once when
        the process that held it dies, whatever killed it."""
        row = conn.execute("SELECT pg_try_advisory_lock(?)", (lead_key(fleet),)).fetchone()
        return bool(row[0])


def open_database(url: str) -> SqliteDatabase | PostgresDatabase:
    """The database ``url`` names: ``postgresql://…`` or a SQLite file (or ``:memory:``)."""
    return PostgresDatabase(url) if is_postgres(url) else SqliteDatabase(url)


def lead_key(fleet: str) -> int:
    """The fleet's advisory lock: a signed 64-bit key from its name, so fleets that share
    a server lead independently."""
    digest = hashlib.sha256(b"voa-lead:" + fleet.encode()).digest()
    return int.from_bytes(digest[:8], "big", signed=True)


def redact(url: str) -> str:
    """``url`` without its password, for logs and errors."""
    return re.sub(r"(://[^:/@]+):[^@]*@", r"\1:***@", url)


_QUERY = re.compile(r"\s*(SELECT|WITH)\b", re.IGNORECASE)


def _is_query(sql: str) -> bool:
    return bool(_QUERY.match(sql))


@functools.lru_cache(maxsize=512)
def _pg_sql(sql: str) -> str:
    """``?`` marks as psycopg's ``%s``, a literal ``%`` doubled; inside string literals
    (the odd pieces between single quotes; ``''`` escapes make empty pieces) nothing is a
    mark."""
    pieces = sql.split("'")
    for i in range(0, len(pieces), 2):
        pieces[i] = pieces[i].replace("%", "%%").replace("?", "%s")
    for i in range(1, len(pieces), 2):
        pieces[i] = pieces[i].replace("%", "%%")
    return "'".join(pieces)
