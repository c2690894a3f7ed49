"""A decision in flight survives a ``kill -9`` of the coordinator (issue 10), as real processes
on 127.0.0.1: ``voa router`` + ``voa drone-sim`` + ``voa robot`` + ``voa coordinator --mavlink
--db``, the coordinator killed while the drone is en route and started again on the same
store.

- resumed: the drone kept flying GUIDED toward the intercept, so the restarted dispatcher
  takes the job back (a history entry says so) and the decision completes;
- ended: a ground station switched the drone to RTL while the coordinator was down, so the
  decision fails with ``coordinator restarted; drone not on the job``, the helper is free at
  once and the next decision follows.

Either way the restarted coordinator settles the reloaded decision within 5 s of its drone
link coming up and never holds two decisions at once.  The same holds when only the drone
link drops and comes back (a TCP relay in the test cuts it for a few seconds) while the
coordinator runs on: the job is taken back on the new link.  Every wait is bounded and every
process is killed on the way out.
"""

from __future__ import annotations

import datetime as dt
import json
import re
import signal
import socket
import subprocess
import threading
import time
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
from processes import (
    ACTIVE,
    Api,
    coordinator_args,
    free_port,
    one_active_at_a_time,
    operator_token,
    voa,
    wait_for,
)

#: The drone-sim's home, which is also the coordinator's default map origin.
ORIGIN = (-35.363261, 149.165230, 584.0)


def _scenario(tmp: Path, robots: list[tuple[str, float]]) -> Path:
    """Robots on straight 80 m paths at heights ``y``, 20–80 m from the drone's home."""
    path = tmp / "scenario.json"
    specs = [
        {"id": rid, "waypoints": [[10.0, y], [90.0, y]], "noise": {"delta_sigma": 0.2}}
        for rid, y in robots
    ]
    path.write_text(json.dumps({"map": "paper:0", "robots": specs}))
    return path


def _log_time(line: str) -> float:
    """Epoch seconds of a ``logging`` asctime prefix (``YYYY-MM-DD HH:MM:SS,mmm``)."""
    stamp = dt.datetime.strptime(line[:23], "%Y-%m-%d %H:%M:%S,%f")
    return stamp.timestamp()


@dataclass
class Loop:
    tmp: Path
    stack: ExitStack
    endpoint: str
    fleet: str
    mavlink_port: int
    gcs_port: int
    time_scale: str
    api: Api = field(default_factory=lambda: Api(""))
    coordinator_proc: subprocess.Popen | None = None
    coordinator_log: Path | None = None
    #: Where the coordinator reaches the drone (its own port, or a relay in front of it).
    link_port: int = 0
    relay: Relay | None = None

    def coordinator(self, name: str) -> None:
        """Start ``voa coordinator`` (log ``<name>.log``) on the shared store; wait for its
        REST and its drone link."""
        port = free_port()
        self.coordinator_log = self.tmp / f"{name}.log"
        cm = voa(
            *coordinator_args(self.endpoint, self.fleet, port, self.tmp / "voa.db"),
            "--mavlink",
            f"tcp:127.0.0.1:{self.link_port or self.mavlink_port}",
            log=self.coordinator_log,
            env={"VOA_DEBOUNCE_S": "0.05", "VOA_KINDS": "relocation"},
        )
        self.coordinator_proc = self.stack.enter_context(cm)
        self.api = Api(f"http://127.0.0.1:{port}", operator_token(self.tmp / "voa.db"))
        wait_for(lambda: self.api.get("/health", timeout=1).json()["ok"], 30, "health")
        wait_for(lambda: self.api.get("/drone", timeout=1).json()["link"], 15, "link")

    def kill_coordinator(self) -> None:
        assert self.coordinator_proc is not None
        self.coordinator_proc.send_signal(signal.SIGKILL)
        self.coordinator_proc.wait(timeout=5)

    def decisions(self) -> list[dict[str, Any]]:
        page = self.api.get("/decisions", params={"limit": 1000}, timeout=2).json()
        return list(page["items"])

    def decision(self, did: str) -> dict[str, Any]:
        return dict(self.api.get(f"/decisions/{did}", timeout=2).json())

    def link_up_at(self) -> float:
        """When the current coordinator's dispatcher first reached the drone (epoch s)."""
        assert self.coordinator_log is not None
        for line in self.coordinator_log.read_text().splitlines():
            if re.search(r"drone \S+ link up", line):
                return _log_time(line)
        raise AssertionError("no 'drone … link up' in the coordinator's log")


class Relay:
    """A TCP relay on 127.0.0.1 in front of the drone's MAVLink port that can cut the link:
    ``cut(seconds)`` closes every relayed connection and refuses new ones (closes them at
    once) for that long, as a radio that drops out and comes back."""

    def __init__(self, target_port: int) -> None:
        self.target = target_port
        self.server = socket.create_server(("127.0.0.1", 0))
        self.port = int(self.server.getsockname()[1])
        self._down_until = 0.0
        self._lock = threading.Lock()
        self._open: list[socket.socket] = []
        self._closed = False
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while not self._closed:
            try:
                client, _ = self.server.accept()
            except OSError:
                return
            if time.monotonic() < self._down_until:
                client.close()
                continue
            try:
                upstream = socket.create_connection(("127.0.0.1", self.target), timeout=2)
            except OSError:
                client.close()
                continue
            with self._lock:
                self._open += [client, upstream]
            for a, b in ((client, upstream), (upstream, client)):
                threading.Thread(target=self._pipe, args=(a, b), daemon=True).start()

    @staticmethod
    def _pipe(src: socket.socket, dst: socket.socket) -> None:
        try:
            while data := src.recv(65536):
                dst.sendall(data)
        except OSError:
            pass
        for sock in (src, dst):
            try:
                sock.close()
            except OSError:
                pass

    def cut(self, seconds: float) -> None:
        self._down_until = time.monotonic() + seconds
        with self._lock:
            socks, self._open = self._open, []
        for sock in socks:
            try:
                sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            sock.close()

    def close(self) -> None:
        self._closed = True
        self.server.close()
        self.cut(0)


@contextmanager
def fleet_loop(
    tmp: Path, name: str, robots: list[tuple[str, float]], relay: bool = False
) -> Iterator[Loop]:
    """Router, drone (a second MAVLink port for the test's own ground station), robots, and
    a first coordinator (reaching the drone through a :class:`Relay` with ``relay``)."""
    time_scale = "2"
    with ExitStack() as stack:
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        loop = Loop(tmp, stack, endpoint, f"test/{name}", free_port(), free_port(), time_scale)
        if relay:
            r = Relay(loop.mavlink_port)
            stack.callback(r.close)
            loop.relay = r
            loop.link_port = r.port
        stack.enter_context(voa("router", "--listen", endpoint, log=tmp / "router.log"))
        stack.enter_context(
            voa(
                "drone-sim",
                "--mavlink",
                f"tcpin:127.0.0.1:{loop.mavlink_port}",
                "--mavlink",
                f"tcpin:127.0.0.1:{loop.gcs_port}",
                "--time-scale",
                time_scale,
                log=tmp / "drone.log",
            )
        )
        loop.coordinator("coordinator-1")
        stack.enter_context(
            voa(
                "robot",
                "--scenario",
                str(_scenario(tmp, robots)),
                "--time-scale",
                time_scale,
                "--connect",
                endpoint,
                "--fleet",
                loop.fleet,
                log=tmp / "robot.log",
            )
        )
        yield loop


def _en_route(loop: Loop) -> dict[str, Any]:
    found = wait_for(
        lambda: [d for d in loop.decisions() if d["status"] == "en_route"], 30, "en_route"
    )
    assert len(found) == 1
    return dict(found[0])


@pytest.mark.timeout(150)
def test_a_decision_en_route_is_resumed_after_a_coordinator_restart(tmp_path: Path) -> None:
    with fleet_loop(tmp_path, "resume", [("r1", 30.0)]) as loop:
        flying = _en_route(loop)
        loop.kill_coordinator()
        loop.coordinator("coordinator-2")
        link_up = loop.link_up_at()

        def resumed() -> dict[str, Any] | None:
            d = loop.decision(flying["id"])
            notes = [h for h in d["history"] if "resumed after coordinator restart" in h["reason"]]
            return d if notes else None

        d = wait_for(resumed, 10, "the resumption in the decision's history")
        note = next(h for h in d["history"] if "resumed after coordinator restart" in h["reason"])
        assert note["at"] - link_up <= 5.0
        assert note["status"] in ("en_route", "assisting")
        done = wait_for(
            lambda: (x := loop.decision(flying["id"]))["status"] not in ACTIVE and x,
            40,
            "the resumed decision to end",
        )
        assert done["status"] == "completed", done["history"]
        statuses = [h["status"] for h in done["history"]]
        assert statuses[:3] == ["proposed", "dispatched", "en_route"]
        assert statuses[-2:] == ["assisting", "completed"]
        # The drone flew on rather than going home first.
        log = (tmp_path / "coordinator-2.log").read_text()
        head = log.split("resumed after coordinator restart")[0]
        assert "no job: returning home" not in head
        one_active_at_a_time(loop.decisions())
        assert "Traceback" not in log


@pytest.mark.timeout(150)
def test_a_decision_whose_drone_left_the_job_fails_and_the_next_one_follows(
    tmp_path: Path,
) -> None:
    from drone.client.mapframe import MapFrame
    from drone.client.pilot import Pilot, PilotConfig
    from drone.frames import Geodetic

    with fleet_loop(tmp_path, "ended", [("r1", 30.0), ("r2", 45.0)]) as loop:
        flying = _en_route(loop)
        loop.kill_coordinator()
        # While the coordinator is down a ground station takes the drone off the job.
        gcs = PilotConfig(
            url=f"tcp:127.0.0.1:{loop.gcs_port}",
            frame=MapFrame(Geodetic(*ORIGIN)),
            source_system=201,
        )
        with Pilot(gcs) as pilot:
            pilot.rtl()
            assert pilot.mode == "RTL"
        loop.coordinator("coordinator-2")
        link_up = loop.link_up_at()
        ended = wait_for(
            lambda: (x := loop.decision(flying["id"]))["status"] not in ACTIVE and x,
            10,
            "the reloaded decision to end",
        )
        last = ended["history"][-1]
        assert ended["status"] == "failed", ended["history"]
        assert last["reason"] == "coordinator restarted; drone not on the job"
        assert last["at"] - link_up <= 5.0
        # The helper is free at once: the next decision follows while robots have candidates.
        nxt = wait_for(
            lambda: [d for d in loop.decisions() if d["created_at"] > last["at"]],
            20,
            "the next decision",
        )
        assert nxt[0]["id"] != flying["id"]
        one_active_at_a_time(loop.decisions())
        assert "Traceback" not in (tmp_path / "coordinator-2.log").read_text()


@pytest.mark.timeout(150)
def test_a_decision_en_route_is_taken_back_when_the_drone_link_drops_and_returns(
    tmp_path: Path,
) -> None:
    with fleet_loop(tmp_path, "relink", [("r1", 30.0)], relay=True) as loop:
        flying = _en_route(loop)
        assert loop.relay is not None
        cut_at = time.time()
        loop.relay.cut(2.0)  # back before the dispatcher's relink window (5 s) runs out

        def taken_back() -> dict[str, Any] | None:
            d = loop.decision(flying["id"])
            notes = [h for h in d["history"] if "resumed after drone link loss" in h["reason"]]
            return d if notes else None

        d = wait_for(taken_back, 20, "the job taken back on the new link")
        note = next(h for h in d["history"] if "resumed after drone link loss" in h["reason"])
        assert note["at"] > cut_at and note["status"] in ("en_route", "assisting")
        done = wait_for(
            lambda: (x := loop.decision(flying["id"]))["status"] not in ACTIVE and x,
            40,
            "the taken-back decision to end",
        )
        assert done["status"] == "completed", done["history"]
        one_active_at_a_time(loop.decisions())
        log = (tmp_path / "coordinator-1.log").read_text()
        assert "drone link lost" in log and "Traceback" not in log
