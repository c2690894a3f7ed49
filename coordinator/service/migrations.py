"""The store's schema, as numbered migrations per database.

Each list's entry *n* makes schema version *n*; both lists make the same tables, columns and
indexes.  A new schema change is a new entry at the end of each list, never an edit of an old
one (a store records the versions it has applied in ``schema_migrations``).

PostgreSQL's versions are SQLite's with its types — SQLite's ``REAL`` is a double, PostgreSQL's
a single-precision float that would round timestamps to minutes — except where SQLite's JSON
functions move data between columns; there PostgreSQL says the same with ``jsonb``.
"""

from __future__ import annotations

#: Where a store records the versions it has applied (SQLite reads ``DOUBLE PRECISION`` as
#: ``REAL``).
SCHEMA_TABLE = (
    "CREATE TABLE IF NOT EXISTS schema_migrations "
    "(version INTEGER PRIMARY KEY, applied_at DOUBLE PRECISION NOT NULL)"
)

SQLITE: list[str] = [
    """
    CREATE TABLE decisions (
        id TEXT PRIMARY KEY,
        robot_id TEXT NOT NULL,
        kind TEXT NOT NULL,
        step INTEGER NOT NULL,
        status TEXT NOT NULL,
        created_at REAL NOT NULL,
        updated_at REAL NOT NULL,
        record TEXT NOT NULL
    );
    CREATE INDEX decisions_robot ON decisions (robot_id, created_at);
    CREATE INDEX decisions_status ON decisions (status, created_at);
    CREATE INDEX decisions_created ON decisions (created_at);
    CREATE TABLE robot_events (
        id TEXT PRIMARY KEY,
        robot_id TEXT NOT NULL,
        event TEXT NOT NULL,
        at REAL NOT NULL,
        detail TEXT NOT NULL
    );
    CREATE INDEX robot_events_robot ON robot_events (robot_id, at);
    """,
    # 2: the record in a table of its own, and history, choice and outcome in columns, so a
    # status change or a list of decisions never reads or rewrites a record (a decision
    # among a thousand robots records all of them: about a megabyte, which SQLite keeps in
    # overflow pages that a query for any later column of the row would walk).
    """
    CREATE TABLE decision_records (id TEXT PRIMARY KEY, record TEXT NOT NULL);
    INSERT INTO decision_records
        SELECT id, json_remove(json_extract(record, '$.record'), '$.outcome') FROM decisions;
    CREATE TABLE decisions_2 (
        id TEXT PRIMARY KEY,
        robot_id TEXT NOT NULL,
        kind TEXT NOT NULL,
        step INTEGER NOT NULL,
        status TEXT NOT NULL,
        created_at REAL NOT NULL,
        updated_at REAL NOT NULL,
        history TEXT NOT NULL,
        choice TEXT NOT NULL,
        outcome TEXT
    );
    INSERT INTO decisions_2
        SELECT id, robot_id, kind, step, status, created_at, updated_at,
               COALESCE(json_extract(record, '$.history'), '[]'),
               COALESCE(json_extract(record, '$.record.choice'), '{}'),
               json_extract(record, '$.record.outcome')
        FROM decisions;
    DROP TABLE decisions;
    ALTER TABLE decisions_2 RENAME TO decisions;
    CREATE INDEX decisions_robot ON decisions (robot_id, created_at);
    CREATE INDEX decisions_status ON decisions (status, created_at);
    CREATE INDEX decisions_created ON decisions (created_at)
    """,
    # 3: the record's header (all but the robots considered) in a column, so the service reads
    # a decision — its plan, choice, model — without parsing the megabyte beside it.
    """
    ALTER TABLE decisions ADD COLUMN header TEXT;
    UPDATE decisions SET header =
        (SELECT json_remove(r.record, '$.robots') FROM decision_records r WHERE r.id = decisions.id)
    """,
    # 4: operating the fleet — API tokens (SHA-256 of the secret, never the secret), the audit
    # trail of every change made through the API, the control state that survives a restart
    # (dispatch paused or not) and every version of the decision policy.
    """
    CREATE TABLE api_tokens (
        id TEXT PRIMARY KEY,
        role TEXT NOT NULL,
        sha256 TEXT NOT NULL UNIQUE,
        created_at REAL NOT NULL,
        last_used REAL,
        revoked_at REAL,
        label TEXT NOT NULL DEFAULT ''
    );
    CREATE TABLE audit (
        seq INTEGER PRIMARY KEY AUTOINCREMENT,
        at REAL NOT NULL,
        actor TEXT NOT NULL,
        action TEXT NOT NULL,
        target TEXT NOT NULL,
        detail TEXT NOT NULL
    );
    CREATE INDEX audit_at ON audit (at);
    CREATE INDEX audit_action ON audit (action, at);
    CREATE TABLE control (key TEXT PRIMARY KEY, value TEXT NOT NULL);
    CREATE TABLE policies (
        version INTEGER PRIMARY KEY,
        at REAL NOT NULL,
        actor TEXT NOT NULL,
        policy TEXT NOT NULL
    )
    """,
    # 5: a fleet of helpers (docs/model.md §13) — the drone flying each decision, from its
    # record's header, so lists filter by drone without reading the header.
    """
    ALTER TABLE decisions ADD COLUMN drone_id TEXT;
    UPDATE decisions SET drone_id = json_extract(header, '$.drone_id');
    CREATE INDEX decisions_drone ON decisions (drone_id, created_at)
    """,
    # 6: several coordinators on one store (docs/standby.md) — who leads each fleet, so a
    # standby can name the active one.
    """
    CREATE TABLE coordinator_leader (
        fleet TEXT PRIMARY KEY,
        name TEXT NOT NULL,
        url TEXT NOT NULL,
        pid INTEGER NOT NULL,
        since REAL NOT NULL
    )
    """,
]


def _pg_types(script: str) -> str:
    """A SQLite migration that only creates or alters tables, in PostgreSQL's types."""
    return script.replace(
        "INTEGER PRIMARY KEY AUTOINCREMENT", "BIGINT GENERATED BY DEFAULT AS IDENTITY PRIMARY KEY"
    ).replace(" REAL", " DOUBLE PRECISION")


POSTGRES: list[str] = [
    _pg_types(SQLITE[0]),
    # 2: as SQLite's, the JSON moved with jsonb (``->>`` is NULL for a JSON null, as
    # ``json_extract`` is).
    """
    CREATE TABLE decision_records (id TEXT PRIMARY KEY, record TEXT NOT NULL);
    INSERT INTO decision_records
        SELECT id, ((record::jsonb -> 'record') - 'outcome')::text FROM decisions;
    CREATE TABLE decisions_2 (
        id TEXT PRIMARY KEY,
        robot_id TEXT NOT NULL,
        kind TEXT NOT NULL,
        step INTEGER NOT NULL,
        status TEXT NOT NULL,
        created_at DOUBLE PRECISION NOT NULL,
        updated_at DOUBLE PRECISION NOT NULL,
        history TEXT NOT NULL,
        choice TEXT NOT NULL,
        outcome TEXT
    );
    INSERT INTO decisions_2
        SELECT id, robot_id, kind, step, status, created_at, updated_at,
               COALESCE(record::jsonb ->> 'history', '[]'),
               COALESCE(record::jsonb -> 'record' ->> 'choice', '{}'),
               record::jsonb -> 'record' ->> 'outcome'
        FROM decisions;
    DROP TABLE decisions;
    ALTER TABLE decisions_2 RENAME TO decisions;
    CREATE INDEX decisions_robot ON decisions (robot_id, created_at);
    CREATE INDEX decisions_status ON decisions (status, created_at);
    CREATE INDEX decisions_created ON decisions (created_at)
    """,
    """
    ALTER TABLE decisions ADD COLUMN header TEXT;
    UPDATE decisions SET header =
        (SELECT (r.record::jsonb - 'robots')::text FROM decision_records r
         WHERE r.id = decisions.id)
    """,
    _pg_types(SQLITE[3]),
    """
    ALTER TABLE decisions ADD COLUMN drone_id TEXT;
    UPDATE decisions SET drone_id = header::jsonb ->> 'drone_id';
    CREATE INDEX decisions_drone ON decisions (drone_id, created_at)
    """,
    _pg_types(SQLITE[5]),
]
assert len(POSTGRES) == len(SQLITE), "a migration missing in one dialect"
