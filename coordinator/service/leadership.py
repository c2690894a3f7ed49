"""Which of several coordinators on one PostgreSQL store is the active one.

The lock is PostgreSQL's own: a session-level advisory lock per fleet, held on the store's
writer connection (:meth:`~coordinator.service.store.Store.try_lead`).  The server lets go of
it the moment that connection ends — a ``kill -9`` of the active coordinator closes its
socket, so the lock is free at once, with no lease to run out — and since every write of
the active one goes through that same connection, a coordinator that has lost the lock
cannot write either.  A standby asks for the lock every ``poll_s``; the one that gets it
writes its name in ``coordinator_leader``, where standbys read who to point clients at.

A SQLite store has one coordinator: it leads from the start and nothing is polled.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from coordinator.service.store import Store

log = logging.getLogger("voa.coordinator")


@dataclass(frozen=True)
class Leader:
    """The coordinator leading a fleet, as it wrote itself down."""

    name: str
    url: str
    pid: int
    since: float


def my_name() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


class Leadership:
    """``start(on_lead, on_lost)``: ``on_lead`` runs (in this object's thread, or at once)
    when this coordinator becomes the active one; ``on_lost`` if, active, it loses the
    store connection that holds the lock (the process should then stop: it can no longer
    write, and a standby will take over)."""

    def __init__(
        self,
        store: Store,
        fleet: str,
        url: str,
        poll_s: float = 0.5,
        clock: Callable[[], float] = time.time,
    ) -> None:
        self.store, self.fleet, self.url, self.poll_s, self.clock = store, fleet, url, poll_s, clock
        self.name = my_name()
        self._active = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        #: Failed attempts to reach the store while polling (standby or active).
        self.store_errors = 0

    @property
    def active(self) -> bool:
        return self._active.is_set()

    def try_lead(self) -> bool:
        """Take the lead now if it is free; True when this coordinator leads."""
        if self.active:
            return True
        if not self.store.try_lead(self.fleet):
            return False
        self._write_down()
        self._active.set()
        log.info("leading fleet %s as %s (%s)", self.fleet, self.name, self.url)
        return True

    def _write_down(self) -> None:
        with self.store.transaction() as db:
            db.execute(
                "INSERT INTO coordinator_leader (fleet, name, url, pid, since) "
                "VALUES (?, ?, ?, ?, ?) ON CONFLICT (fleet) DO UPDATE SET name = excluded.name, "
                "url = excluded.url, pid = excluded.pid, since = excluded.since",
                (self.fleet, self.name, self.url, os.getpid(), self.clock()),
            )

    def leader(self) -> Leader | None:
        """Who leads the fleet, as the store says (this coordinator, once active); None
        before any did, or when the store does not answer."""
        try:
            return self._leader()
        except self.store.errors as exc:
            log.warning("could not read who leads fleet %s: %s", self.fleet, exc)
            return None

    def _leader(self) -> Leader | None:
        with self.store.reading() as db:
            row = db.execute(
                "SELECT name, url, pid, since FROM coordinator_leader WHERE fleet = ?",
                (self.fleet,),
            ).fetchone()
        return None if row is None else Leader(str(row[0]), str(row[1]), int(row[2]), row[3])

    def start(self, on_lead: Callable[[], None], on_lost: Callable[[], None]) -> None:
        """Watch the lead: wait for it as a standby, then keep checking it is still held
        (only a PostgreSQL store can lose it)."""
        if not self.store.is_postgres:
            return
        self._thread = threading.Thread(
            target=self._run, args=(on_lead, on_lost), name="voa-leadership", daemon=True
        )
        self._thread.start()

    def _run(self, on_lead: Callable[[], None], on_lost: Callable[[], None]) -> None:
        was_active = self.active
        while not self._stop.wait(self.poll_s):
            if not self.active:
                try:
                    if not self.try_lead():
                        continue
                except self.store.errors as exc:
                    self._unreachable(exc)
                    continue
                except RuntimeError:  # the store closed under us: the service is stopping
                    return
            if not was_active:
                was_active = True
                try:
                    on_lead()
                except Exception:
                    log.exception("taking over as the active coordinator failed")
                    on_lost()
                    return
                continue
            lost: tuple[type[BaseException], ...] = (*self.store.errors, RuntimeError)
            try:
                self.store.ping()
            except lost as exc:
                if self._stop.is_set():
                    return
                log.critical(
                    "lost the store connection that holds the lead of fleet %s (%s): this "
                    "coordinator can no longer write; stopping so a standby takes over",
                    self.fleet,
                    exc,
                )
                self._active.clear()
                on_lost()
                return

    def _unreachable(self, exc: BaseException) -> None:
        self.store_errors += 1
        if self.store_errors == 1 or self.store_errors % 20 == 0:
            log.warning("standby: the store does not answer (%d times): %s", self.store_errors, exc)
        try:
            if self.store.reconnect():
                log.info("standby: reconnected to the store")
        except self.store.errors:
            pass  # still down: tried again at the next poll

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
