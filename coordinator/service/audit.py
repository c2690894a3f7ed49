"""The audit trail: every change made to the running fleet through the API, kept in the store.

An event says who (``actor``: ``token:<id>``, ``cli``, ``settings``), did what (``action``,
e.g. ``decision.cancel``, ``dispatch.pause``, ``policy.set``) to what (``target``: a decision,
a robot, ``dispatch``, ``policy``, ``drone``) and with which inputs and result (``detail``).
Events are numbered by the store (``seq``) and never changed; they survive restarts, and are
published on the live stream as ``audit`` events as they are written.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from pydantic import BaseModel, Field

from coordinator.service.store import Page, Store, sql_filters


class AuditEvent(BaseModel):
    seq: int
    #: Unix seconds.
    at: float
    actor: str
    action: str
    target: str
    detail: dict[str, Any] = Field(default_factory=dict)


@dataclass(frozen=True)
class AuditQuery:
    """Which audit events a page lists (None: any; ``since`` inclusive, ``until`` exclusive)."""

    action: str | None = None
    actor: str | None = None
    target: str | None = None
    since: float | None = None
    until: float | None = None
    limit: int = 50
    offset: int = 0


class AuditLog:
    """Writes and reads the ``audit`` table; ``on_event`` sees each event once written."""

    def __init__(
        self,
        store: Store,
        clock: Callable[[], float],
        on_event: Callable[[AuditEvent], None] | None = None,
    ) -> None:
        self.store, self.clock, self.on_event = store, clock, on_event

    def record(self, actor: str, action: str, target: str, **detail: Any) -> AuditEvent:
        at = self.clock()
        text = json.dumps(detail, sort_keys=True, default=str)
        with self.store.transaction() as db:
            seq = int(
                db.execute(
                    "INSERT INTO audit (at, actor, action, target, detail) "
                    "VALUES (?, ?, ?, ?, ?) RETURNING seq",
                    (at, actor, action, target, text),
                ).fetchone()[0]
            )
        event = AuditEvent(
            seq=seq, at=at, actor=actor, action=action, target=target, detail=json.loads(text)
        )
        if self.on_event is not None:
            self.on_event(event)
        return event

    def page(self, q: AuditQuery) -> Page[AuditEvent]:
        """Newest first."""
        where, args = sql_filters(
            [
                ("action = ?", q.action),
                ("actor = ?", q.actor),
                ("target = ?", q.target),
                ("at >= ?", q.since),
                ("at < ?", q.until),
            ]
        )
        with self.store.reading() as db:
            total = db.execute(f"SELECT COUNT(*) FROM audit{where}", args).fetchone()[0]
            rows = db.execute(
                f"SELECT seq, at, actor, action, target, detail FROM audit{where} "
                "ORDER BY seq DESC LIMIT ? OFFSET ?",
                [*args, q.limit, q.offset],
            ).fetchall()
        items = [
            AuditEvent(seq=s, at=at, actor=a, action=act, target=t, detail=json.loads(d))
            for s, at, a, act, t, d in rows
        ]
        return Page[AuditEvent](items=items, total=int(total))
