"""Two coordinators on one PostgreSQL store: one active, one standby (issue 18), as real
processes on 127.0.0.1 — a throwaway PostgreSQL server (tests/postgres.py), ``voa router``,
``voa drone-sim``, ``voa robot`` and two ``voa coordinator --db postgresql://…``.

While the active one flies a decision the standby serves reads from the same store and
answers writes 503 naming the active one.  Then the active one is killed (SIGKILL) with the
drone en route: the standby takes the lead within 5 s, takes the drone's link and the job
back, and the decision completes (or ends with a reason); no decision is lost or made
twice, and the new active one takes writes.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from processes import ACTIVE, ROOT, Api, clean_env, free_port, one_active_at_a_time, voa, wait_for

pytestmark = pytest.mark.process


@dataclass
class Coordinator:
    proc: subprocess.Popen[bytes]
    api: Api
    log: Path

    def health(self) -> dict[str, Any]:
        return dict(self.api.get("/health", timeout=1).json())

    def decisions(self) -> list[dict[str, Any]]:
        page = self.api.get("/decisions", params={"limit": 1000}, timeout=2).json()
        return list(page["items"])


@dataclass
class Site:
    tmp: Path
    stack: ExitStack
    endpoint: str
    fleet: str
    db: str
    token: str
    mavlink_port: int

    def coordinator(self, name: str) -> Coordinator:
        port = free_port()
        url = f"http://127.0.0.1:{port}"
        log = self.tmp / f"{name}.log"
        proc = self.stack.enter_context(
            voa(
                "coordinator",
                *("--connect", self.endpoint, "--fleet", self.fleet),
                *("--api-port", str(port), "--db", self.db, "--advertise-url", url),
                *("--mavlink", f"tcp:127.0.0.1:{self.mavlink_port}"),
                log=log,
                env={"VOA_DEBOUNCE_S": "0.05", "VOA_KINDS": "relocation"},
            )
        )
        c = Coordinator(proc, Api(url, self.token), log)
        wait_for(lambda: c.health()["ok"], 30, f"{name}'s health")
        return c


@contextmanager
def site(tmp: Path, db: str) -> Iterator[Site]:
    from coordinator.service.store import Store
    from coordinator.service.tokens import TokenRepository

    with Store(db) as store:  # the token both coordinators take: they share the store
        token = TokenRepository(store).create("operator", "tests")[1]
    with ExitStack() as stack:
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        s = Site(tmp, stack, endpoint, "test/standby", db, token, free_port())
        stack.enter_context(voa("router", "--listen", endpoint, log=tmp / "router.log"))
        stack.enter_context(
            voa(
                "drone-sim",
                *("--mavlink", f"tcpin:127.0.0.1:{s.mavlink_port}", "--time-scale", "2"),
                log=tmp / "drone.log",
            )
        )
        yield s


def _robots(s: Site) -> None:
    scenario = s.tmp / "scenario.json"
    spec = {"id": "r1", "waypoints": [[10.0, 30.0], [90.0, 30.0]], "noise": {"delta_sigma": 0.2}}
    scenario.write_text(json.dumps({"map": "paper:0", "robots": [spec]}))
    s.stack.enter_context(
        voa(
            "robot",
            *("--scenario", str(scenario), "--time-scale", "2"),
            *("--connect", s.endpoint, "--fleet", s.fleet),
            log=s.tmp / "robot.log",
        )
    )


@pytest.mark.timeout(180)
def test_the_standby_takes_over_a_flight_when_the_active_coordinator_is_killed(
    tmp_path: Path, postgres_url: str
) -> None:
    with site(tmp_path, postgres_url) as s:
        a = s.coordinator("coordinator-a")
        assert a.health()["role"] == "active" and a.health()["active_url"] == a.api.url
        wait_for(lambda: a.api.get("/drone", timeout=1).json()["link"], 15, "a's drone link")
        b = s.coordinator("coordinator-b")
        health = b.health()
        assert health["role"] == "standby" and health["active_url"] == a.api.url, health
        _robots(s)
        flying = wait_for(
            lambda: [d for d in a.decisions() if d["status"] == "en_route"], 40, "en_route"
        )[0]

        # The standby reads the same store, sees the fleet, and refuses writes.
        assert flying["id"] in {d["id"] for d in b.decisions()}
        wait_for(lambda: b.api.get("/robots/r1", timeout=1).status_code == 200, 10, "r1 on b")
        refused = b.api.post("/dispatch/pause", json={"reason": "test"}, timeout=2)
        assert refused.status_code == 503, refused.text
        assert a.api.url in refused.json()["detail"] and "standby" in refused.json()["detail"]
        assert refused.headers["x-voa-active"] == a.api.url
        assert not a.api.get("/dispatch", timeout=1).json()["paused"]  # nothing happened
        # Reads of the operating state come from the store the active one writes.
        assert b.api.get("/policy", timeout=1).json() == a.api.get("/policy", timeout=1).json()
        assert b.api.get("/dispatch", timeout=1).json() == a.api.get("/dispatch", timeout=1).json()
        assert b.api.get("/audit", timeout=1).status_code == 200
        assert not b.api.get("/drone", timeout=1).json()["link"]  # the drone is a's alone

        killed_at = time.monotonic()
        a.proc.send_signal(signal.SIGKILL)
        a.proc.wait(timeout=5)
        wait_for(lambda: b.health()["role"] == "active", 10, "b to take the lead")
        took = time.monotonic() - killed_at
        print(f"\nthe standby took the lead {took:.2f} s after the kill")
        assert took <= 5.0, f"the standby took {took:.1f} s to take over"
        assert b.health()["active_url"] == b.api.url

        def settled() -> dict[str, Any] | None:
            d = dict(b.api.get(f"/decisions/{flying['id']}", timeout=2).json())
            return d if d["status"] not in ACTIVE else None

        done = wait_for(settled, 60, "the decision in flight to end under b")
        reasons = [h["reason"] for h in done["history"]]
        if done["status"] == "completed":  # taken back: resumed, not flown from scratch
            assert any("resumed after coordinator restart" in r for r in reasons), reasons
            assert [h["status"] for h in done["history"]][-1] == "completed"
        else:  # or ended, with a reason
            assert done["history"][-1]["reason"], done["history"]
        assert b.api.get("/drone", timeout=1).json()["link"]
        decisions = b.decisions()
        assert [d["id"] for d in decisions].count(flying["id"]) == 1
        one_active_at_a_time(decisions)

        # The new active coordinator takes writes.
        paused = b.api.post("/dispatch/pause", json={"reason": "after takeover"}, timeout=2)
        assert paused.status_code == 200, paused.text
        log = b.log.read_text()
        assert "taking over fleet test/standby as the active coordinator" in log
        assert "Traceback" not in log


@pytest.mark.timeout(60)
def test_a_coordinator_that_cannot_reach_its_postgresql_store_says_so(tmp_path: Path) -> None:
    port = free_port()
    done = subprocess.run(
        [
            sys.executable,
            *("-m", "coordinator.cli.main", "coordinator"),
            *("--api-port", str(free_port()), "--connect", "tcp/127.0.0.1:1"),
            *("--db", f"postgresql://voa:hunter2@127.0.0.1:{port}/voa"),
        ],
        capture_output=True,
        text=True,
        timeout=40,
        cwd=ROOT,
        env=clean_env(),
    )
    assert done.returncode != 0
    assert "voa: error: cannot open the store postgresql://voa:***@127.0.0.1" in done.stderr
    assert f"port {port}" in done.stderr and "hunter2" not in done.stderr
    assert "Traceback" not in done.stderr


@pytest.mark.timeout(90)
def test_an_active_coordinator_that_loses_its_store_session_stops(
    tmp_path: Path, postgres_url: str
) -> None:
    """Its lock went with the session, and so did its writes: it stops (SIGTERM's path, exit
    status 0) rather than decide blind, for its supervisor to start it again as a standby.
    Its tokens were made with ``voa token create`` on the same database."""
    import psycopg

    made = subprocess.run(
        [
            sys.executable,
            "-m",
            "coordinator.cli.main",
            "token",
            "create",
            "--role",
            "viewer",
            "--db",
            postgres_url,
        ],
        capture_output=True,
        text=True,
        timeout=30,
        cwd=ROOT,
        env=clean_env(),
    )
    assert made.returncode == 0, made.stderr
    token = made.stdout.strip().splitlines()[-1]
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    port = free_port()
    with ExitStack() as stack:
        stack.enter_context(voa("router", "--listen", endpoint, log=tmp_path / "router.log"))
        proc = stack.enter_context(
            voa(
                "coordinator",
                *("--connect", endpoint, "--fleet", "test/lost"),
                *("--api-port", str(port), "--db", postgres_url),
                log=tmp_path / "coordinator.log",
            )
        )
        api = Api(f"http://127.0.0.1:{port}", token)
        wait_for(lambda: api.get("/health", timeout=1).json()["role"] == "active", 30, "active")
        assert api.get("/decisions", timeout=2).status_code == 200  # the CLI's token works
        with psycopg.connect(postgres_url, autocommit=True) as conn:
            conn.execute(
                "SELECT pg_terminate_backend(pid) FROM pg_stat_activity "
                "WHERE datname = current_database() AND pid <> pg_backend_pid()"
            )
        assert proc.wait(timeout=20) == 0
    log = (tmp_path / "coordinator.log").read_text()
    assert "lost the store connection that holds the lead of fleet test/lost" in log
