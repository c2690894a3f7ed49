"""API tokens: the secrets the REST API's callers present, stored only as their SHA-256.

A token is 256 random bits (URL-safe base64, 43 characters), shown once when it is created
and never stored: the ``api_tokens`` table (store migration 4) keeps its SHA-256 in hex, its
role, a label and when it was created, last used and revoked.  The pure helpers
(:func:`new_token`, :func:`token_hash`, :func:`parse_tokens_file`) are apart from the
repository (:class:`TokenRepository`), which works on the store's public
``transaction()`` / ``reading()``.

A tokens file (``--tokens-file``, e.g. a docker secret) holds one ``role:token`` per line,
``#`` comments and blank lines allowed; loading it is idempotent (a token already stored keeps
its id, and a revoked one stays revoked).
"""

from __future__ import annotations

import hashlib
import logging
import re
import secrets
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Literal, get_args

from coordinator.service.store import Store

Role = Literal["viewer", "operator"]
ROLES: tuple[Role, ...] = get_args(Role)

#: How often a token's ``last_used`` is written at most: a write is a transaction (an fsync),
#: too dear for every request, and "last used" to within seconds is all an operator needs.
TOUCH_INTERVAL_S = 10.0

log = logging.getLogger("voa.tokens")

#: A secret from a tokens file must look like one this module makes (or ``openssl rand -hex
#: 32``): at least 32 characters (≥ 190 bits of base64url), no spaces or colons.
MIN_SECRET_LENGTH = 32
_SECRET = re.compile(r"^[A-Za-z0-9_.~+/=-]+$")


class TokenError(ValueError):
    """A token operation that cannot be done (unknown id, bad tokens file); one-line message."""


@dataclass(frozen=True)
class TokenRecord:
    """A stored token, without its secret."""

    id: str
    role: Role
    label: str
    created_at: float
    last_used: float | None
    revoked_at: float | None

    @property
    def active(self) -> bool:
        return self.revoked_at is None


@dataclass(frozen=True)
class FileToken:
    """One line of a tokens file."""

    line: int
    role: Role
    secret: str


# --- pure helpers -------------------------------------------------------------------------------


def new_token() -> str:
    """A fresh secret: 32 random bytes, URL-safe base64 (43 characters)."""
    return secrets.token_urlsafe(32)


def new_token_id() -> str:
    """A token's public id (what lists, logs and the audit trail name it by)."""
    return secrets.token_hex(6)


def token_hash(secret: str) -> str:
    """The SHA-256 of a secret in hex: what the store keeps."""
    return hashlib.sha256(secret.encode()).hexdigest()


def file_token_id(secret: str) -> str:
    """A tokens-file token's id, the same at every start-up (derived from its hash, so it
    tells nothing about the secret)."""
    return "file-" + hashlib.sha256(token_hash(secret).encode()).hexdigest()[:12]


def parse_tokens_file(text: str, source: str = "tokens file") -> list[FileToken]:
    """``role:token`` lines (``#`` comments, blank lines) → the tokens; a malformed line raises
    :class:`TokenError` naming ``source`` and the line number."""
    tokens: list[FileToken] = []
    seen: dict[str, int] = {}
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        where = f"{source} line {number}"
        role, sep, secret = line.partition(":")
        role, secret = role.strip(), secret.strip()
        if not sep:
            raise TokenError(f"{where}: expected 'role:token' (role one of {', '.join(ROLES)})")
        if role not in ROLES:
            raise TokenError(f"{where}: unknown role {role!r} (one of {', '.join(ROLES)})")
        if len(secret) < MIN_SECRET_LENGTH or not _SECRET.match(secret):
            raise TokenError(
                f"{where}: the token must be at least {MIN_SECRET_LENGTH} characters of "
                "letters, digits and -_.~+/= (e.g. openssl rand -hex 32)"
            )
        if secret in seen:
            raise TokenError(f"{where}: the same token as line {seen[secret]}")
        seen[secret] = number
        tokens.append(FileToken(number, role, secret))
    return tokens


def read_tokens_file(path: str) -> list[FileToken]:
    """:func:`parse_tokens_file` of the file at ``path``; an unreadable file is a TokenError."""
    try:
        with open(path, encoding="utf-8") as f:
            text = f.read()
    except (OSError, UnicodeDecodeError) as exc:
        raise TokenError(f"tokens file {path}: {exc}") from None
    return parse_tokens_file(text, f"tokens file {path}")


def touch_due(stored: float | None, written: float | None, now: float, interval: float) -> bool:
    """Whether a use at ``now`` should be written: the last time stored (by any process) and
    the last this process wrote are both at least ``interval`` old."""
    last = max(stored or 0.0, written or 0.0)
    return now - last >= interval


# --- the repository ------------------------------------------------------------------------------

_COLUMNS = "id, role, label, created_at, last_used, revoked_at"


def _record(row: tuple[object, ...]) -> TokenRecord:
    return TokenRecord(*row)  # type: ignore[arg-type]


class TokenRepository:
    """The ``api_tokens`` table of one store."""

    def __init__(self, store: Store) -> None:
        self.store = store

    def create(
        self, role: Role, label: str = "", at: float | None = None
    ) -> tuple[TokenRecord, str]:
        """A new token: its record and its secret (the only time the secret is known)."""
        if role not in ROLES:
            raise TokenError(f"unknown role {role!r} (one of {', '.join(ROLES)})")
        secret = new_token()
        record = TokenRecord(new_token_id(), role, label, at or time.time(), None, None)
        with self.store.transaction() as db:
            db.execute(
                "INSERT INTO api_tokens (id, role, sha256, created_at, label) "
                "VALUES (?, ?, ?, ?, ?)",
                (record.id, role, token_hash(secret), record.created_at, label),
            )
        return record, secret

    def load_file(self, tokens: list[FileToken], label: str = "tokens file") -> int:
        """Store the tokens of a tokens file, idempotently: a token already stored keeps its id
        and revocation, and takes the file's role.  Returns how many were new."""
        added = 0
        now = time.time()
        with self.store.transaction() as db:
            for t in tokens:
                digest = token_hash(t.secret)
                row = db.execute(
                    "SELECT role FROM api_tokens WHERE sha256 = ?", (digest,)
                ).fetchone()
                if row is None:
                    db.execute(
                        "INSERT INTO api_tokens (id, role, sha256, created_at, label) "
                        "VALUES (?, ?, ?, ?, ?)",
                        (file_token_id(t.secret), t.role, digest, now, label),
                    )
                    added += 1
                elif row[0] != t.role:
                    db.execute("UPDATE api_tokens SET role = ? WHERE sha256 = ?", (t.role, digest))
        return added

    def lookup(self, secret: str) -> TokenRecord | None:
        """The active token with this secret, or None (unknown or revoked).  Read afresh every
        call: a revocation by any process on the same database counts at once."""
        with self.store.reading() as db:
            row = db.execute(
                f"SELECT {_COLUMNS} FROM api_tokens WHERE sha256 = ? AND revoked_at IS NULL",
                (token_hash(secret),),
            ).fetchone()
        return _record(row) if row is not None else None

    def get(self, token_id: str) -> TokenRecord | None:
        with self.store.reading() as db:
            row = db.execute(
                f"SELECT {_COLUMNS} FROM api_tokens WHERE id = ?", (token_id,)
            ).fetchone()
        return _record(row) if row is not None else None

    def list(self) -> list[TokenRecord]:
        """Every token, revoked ones too, oldest first."""
        with self.store.reading() as db:
            rows = db.execute(
                f"SELECT {_COLUMNS} FROM api_tokens ORDER BY created_at, id"
            ).fetchall()
        return [_record(r) for r in rows]

    def revoke(self, token_id: str, at: float | None = None) -> TokenRecord:
        """Revoke a token (revoking a revoked one keeps its first revocation time); an unknown
        id raises :class:`TokenError`."""
        with self.store.transaction() as db:
            db.execute(
                "UPDATE api_tokens SET revoked_at = ? WHERE id = ? AND revoked_at IS NULL",
                (at or time.time(), token_id),
            )
            row = db.execute(
                f"SELECT {_COLUMNS} FROM api_tokens WHERE id = ?", (token_id,)
            ).fetchone()
        if row is None:
            raise TokenError(f"unknown token id {token_id!r}")
        return _record(row)

    def touch(self, used: dict[str, float]) -> None:
        """Record when tokens were last used (``id → unix s``), never moving a time back."""
        if not used:
            return
        with self.store.transaction() as db:
            db.executemany(
                "UPDATE api_tokens SET last_used = ? "
                "WHERE id = ? AND (last_used IS NULL OR last_used < ?)",
                [(at, token_id, at) for token_id, at in used.items()],
            )


class TokenUsage:
    """Writes tokens' ``last_used`` off the request path: :meth:`seen` (cheap, on the caller's
    thread) decides whether a use is due (:func:`touch_due`), and one background thread writes
    it.  :meth:`close` waits for the writes queued so far."""

    def __init__(self, tokens: TokenRepository, interval: float = TOUCH_INTERVAL_S) -> None:
        self.tokens = tokens
        self.interval = interval
        self._written: dict[str, float] = {}
        self._writer = ThreadPoolExecutor(max_workers=1, thread_name_prefix="voa-token-usage")
        #: Writes done, for tests and the curious.
        self.writes = 0

    def seen(self, record: TokenRecord, now: float | None = None) -> None:
        at = time.time() if now is None else now
        if not touch_due(record.last_used, self._written.get(record.id), at, self.interval):
            return
        self._written[record.id] = at
        try:
            self._writer.submit(self._write, record.id, at)
        except RuntimeError:  # closed: the service is stopping
            pass

    def _write(self, token_id: str, at: float) -> None:
        try:
            self.tokens.touch({token_id: at})
            self.writes += 1
        except Exception as exc:  # a closed store or a busy database: only a figure is lost
            log.warning("could not record the use of token %s: %s", token_id, exc)

    def close(self) -> None:
        self._writer.shutdown(wait=True)
