"""Who leads a fleet among coordinators sharing one PostgreSQL store
(coordinator/service/leadership.py), against a real server: one lock per fleet, freed when
its session ends, taken by a standby at its next poll; an active coordinator that loses its
session is told so; a standby and readers come back after the server drops their sessions."""

from __future__ import annotations

import threading
from pathlib import Path

import pytest
from processes import wait_for

from coordinator.service.leadership import Leadership
from coordinator.service.store import Store

pytestmark = pytest.mark.process


def _terminate_others(url: str, keep: Store) -> int:
    """End every session of the database but ``keep``'s writer (as a server restart would
    end them all); how many were ended."""
    with keep.transaction() as db:
        rows = db.execute(
            "SELECT pg_terminate_backend(pid) FROM pg_stat_activity "
            "WHERE datname = current_database() AND pid <> pg_backend_pid()"
        ).fetchall()
    return len(rows)


def test_one_leads_each_fleet_and_a_standby_takes_over_when_it_goes(postgres_url: str) -> None:
    with Store(postgres_url) as s1, Store(postgres_url) as s2, Store(postgres_url) as s3:
        first = Leadership(s1, "site", "http://a:8080", poll_s=0.05)
        second = Leadership(s2, "site", "http://b:8080", poll_s=0.05)
        other_fleet = Leadership(s3, "elsewhere", "http://c:8080")
        assert first.try_lead() and not second.try_lead() and other_fleet.try_lead()
        assert not second.try_lead()  # asking again changes nothing
        leader = second.leader()
        assert leader is not None and leader.url == "http://a:8080" and leader.name == first.name
        took = threading.Event()
        second.start(took.set, lambda: pytest.fail("the standby was told it lost the lead"))
        assert not took.wait(0.3)
        s1.close()  # the active one's session ends: its lock with it
        assert took.wait(5), "the standby did not take the lead"
        assert second.active and second.leader().url == "http://b:8080"  # type: ignore[union-attr]
        second.stop()


def test_an_active_coordinator_that_loses_its_session_is_told(postgres_url: str) -> None:
    with Store(postgres_url) as active, Store(postgres_url) as killer:
        lead = Leadership(active, "site", "http://a:8080", poll_s=0.05)
        assert lead.try_lead()
        lost = threading.Event()
        lead.start(lambda: None, lost.set)
        assert _terminate_others(postgres_url, killer) >= 1
        assert lost.wait(5) and not lead.active
        lead.stop()
        # and the lock went with the session: another one leads now
        assert Leadership(killer, "site", "http://k:8080").try_lead()


def test_a_standby_and_the_readers_come_back_after_the_server_drops_them(
    postgres_url: str, tmp_path: Path
) -> None:
    with Store(postgres_url) as holder, Store(postgres_url) as standby_store:
        assert Leadership(holder, "site", "http://a:8080").try_lead()
        standby = Leadership(standby_store, "site", "http://b:8080", poll_s=0.05)
        assert not standby.try_lead()
        assert standby_store.list_decisions().total == 0  # a reader session exists now
        took = threading.Event()
        standby.start(took.set, lambda: None)
        with Store(postgres_url) as killer:
            assert _terminate_others(postgres_url, killer) >= 3  # holder, standby, its reader
        # The dropped reader fails its next query (nothing tells a client sooner); the one
        # after gets a new session.
        with pytest.raises(standby_store.errors):
            standby_store.list_decisions()
        assert standby_store.list_decisions().total == 0
        assert took.wait(5), "the standby did not lead after its session came back"
        wait_for(lambda: standby.store_errors >= 1, 1, "the lost session to be counted")
        standby.stop()


def test_a_sqlite_store_always_leads_and_watches_nothing(tmp_path: Path) -> None:
    with Store(tmp_path / "voa.db") as s:
        lead = Leadership(s, "site", "http://a:8080")
        assert lead.try_lead() and lead.active
        lead.start(lambda: pytest.fail("nothing to take"), lambda: pytest.fail("nothing lost"))
        assert lead._thread is None
        assert lead.leader() is not None
