"""Helpers for the tests that start real processes on 127.0.0.1: free ports, bounded waits,
``voa`` sub-commands run as processes (killed on the way out whatever happened), a
``voa drone-sim`` vehicle, a test fleet (router, coordinator, the test's own Zenoh session)
and robots played by that session.  The coordinator's REST API is called as an operator
would: with an operator token made in its database (:func:`operator_token`), through
:class:`Api`.  The one copy of each: test modules import them from here.
"""

from __future__ import annotations

import itertools
import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx

from coordinator.service.store import ACTIVE, Store
from coordinator.service.tokens import TokenRepository
from robots.wire.bus import Bus, BusSettings, open_session
from robots.wire.protocol import Keys

ROOT = Path(__file__).resolve().parents[1]


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    """A port on 127.0.0.1 that is free now for ``kind`` (TCP by default, or
    ``socket.SOCK_DGRAM``); the OS picks it, so parallel tests do not collide."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_for(condition: Callable[[], Any], timeout: float, what: str) -> Any:
    """Poll ``condition`` every 50 ms until it returns something true, and return that; an
    HTTP error or a missing key or index counts as "not yet".  Fails after ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            value = condition()
        except (httpx.HTTPError, KeyError, IndexError):
            value = None
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.05)


def clean_env(env: dict[str, str] | None = None) -> dict[str, str]:
    """This environment without the caller's ``VOA_*`` settings, plus ``env``: a process under
    test sees only what its test gives it."""
    return {k: v for k, v in os.environ.items() if not k.startswith("VOA_")} | (env or {})


@contextmanager
def voa(
    *args: str, log: Path, env: dict[str, str] | None = None
) -> Iterator[subprocess.Popen[bytes]]:
    """Run ``voa <args>``; kill it on the way out whatever happened."""
    with log.open("ab") as err:
        proc = subprocess.Popen(
            [sys.executable, "-m", "coordinator.cli.main", *args],
            cwd=ROOT,
            env=clean_env(env),
            stdout=subprocess.DEVNULL,
            stderr=err,
        )
        try:
            yield proc
        finally:
            if proc.poll() is None:
                proc.kill()
            proc.wait(timeout=10)


class DroneSim:
    """A ``voa drone-sim`` process serving MAVLink on ``urls``, its stderr in ``log_path``;
    started on construction and awaited (≤ 20 s) until it logs its last link open.  ``args``
    are more options (e.g. ``--signing-key FILE``)."""

    def __init__(
        self, log_path: Path, *urls: str, time_scale: float, args: tuple[str, ...] = ()
    ) -> None:
        self.log_path = log_path
        cmd = [sys.executable, "-m", "coordinator.cli.main", "drone-sim", *args]
        cmd += ["--time-scale", str(time_scale)]
        for url in urls:
            cmd += ["--mavlink", url]
        self._log = log_path.open("w")
        self.proc = subprocess.Popen(
            cmd, cwd=ROOT, env=clean_env(), stdout=subprocess.DEVNULL, stderr=self._log
        )
        self.wait_log(f"link {urls[-1]} open", 20.0)

    def wait_log(self, text: str, timeout: float) -> None:
        """Wait up to ``timeout`` s for ``text`` in the log; fail at once if the process exits."""
        deadline = time.monotonic() + timeout
        while text not in self.log_path.read_text():
            if self.proc.poll() is not None:
                raise AssertionError(f"drone-sim exited: {self.log_path.read_text()}")
            assert time.monotonic() < deadline, f"no {text!r} in {self.log_path.read_text()}"
            time.sleep(0.02)

    def stop(self) -> float:
        """:func:`stop` it; how long it took to exit, in seconds."""
        t = time.monotonic()
        stop(self.proc)
        self._log.close()
        return time.monotonic() - t


def stop(proc: subprocess.Popen[Any], timeout: float = 5.0) -> None:
    """SIGTERM (after SIGCONT, in case a test froze it), SIGKILL if it is not gone within
    ``timeout`` s."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGCONT)
        proc.terminate()
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout)


@contextmanager
def program(argv: list[str], log: Path) -> Iterator[subprocess.Popen[bytes]]:
    """Run ``argv`` (any program: e.g. ``dask scheduler``), its output in ``log``; :func:`stop`
    it on the way out whatever happened (SIGTERM first: it may have children to end)."""
    with log.open("ab") as out:
        proc = subprocess.Popen(
            argv, cwd=ROOT, env=clean_env(), stdout=out, stderr=subprocess.STDOUT
        )
        try:
            yield proc
        finally:
            stop(proc, timeout=10.0)


def coordinator_args(endpoint: str, fleet: str, api_port: int, db: Path) -> tuple[str, ...]:
    """``voa coordinator`` on ``endpoint``'s router for ``fleet``, REST on ``api_port``."""
    return (
        "coordinator",
        *("--connect", endpoint, "--fleet", fleet),
        *("--api-port", str(api_port), "--db", str(db)),
    )


#: The operator token made in each coordinator database (the store keeps only its hash, so
#: a coordinator restarted on the same database is called with the token made first).
_TOKENS: dict[Path, str] = {}


def operator_token(db: Path) -> str:
    """An operator token in the coordinator database ``db`` (made as ``voa token create``
    makes it, the first time ``db`` is asked for)."""
    key = db.resolve()
    if key not in _TOKENS:
        with Store(db) as store:
            _TOKENS[key] = TokenRepository(store).create("operator", "tests")[1]
    return _TOKENS[key]


@dataclass(frozen=True)
class Api:
    """A running coordinator's REST API, called with ``token`` (None: without one)."""

    url: str
    token: str | None = None

    def __str__(self) -> str:
        return self.url

    @property
    def headers(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.token}"} if self.token else {}

    def get(
        self, path: str, params: dict[str, Any] | None = None, timeout: float = 5.0
    ) -> httpx.Response:
        return httpx.get(f"{self.url}{path}", params=params, headers=self.headers, timeout=timeout)

    def post(self, path: str, json: Any = None, timeout: float = 5.0) -> httpx.Response:
        return httpx.post(f"{self.url}{path}", json=json, headers=self.headers, timeout=timeout)

    def as_(self, token: str | None) -> Api:
        """The same API called with another token."""
        return Api(self.url, token)


class Fleet:
    """A router and the endpoints of one test's fleet."""

    def __init__(self, tmp: Path, fleet: str) -> None:
        self.tmp = tmp
        self.fleet = fleet
        self.keys = Keys(fleet)
        self.zport = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.zport}"

    def router(self) -> Any:
        return voa("router", "--listen", self.endpoint, log=self.tmp / "router.log")

    @contextmanager
    def coordinator(self, db: Path, **env: str) -> Iterator[tuple[subprocess.Popen[bytes], Api]]:
        """``voa coordinator`` on ``db`` once its ``/health`` is ok, and its API called with an
        operator token made in ``db`` before it started."""
        port = free_port()
        token = operator_token(db)
        with voa(
            *coordinator_args(self.endpoint, self.fleet, port, db),
            log=self.tmp / "coordinator.log",
            env={"VOA_DEBOUNCE_S": "0.05"} | env,
        ) as proc:
            api = Api(f"http://127.0.0.1:{port}", token)
            # Generous: on a loaded 2-core machine the start-up alone has taken 30 s.
            wait_for(lambda: api.get("/health", timeout=1).json()["ok"], 60, "health")
            yield proc, api

    @contextmanager
    def session(self) -> Iterator[Bus]:
        with open_session(BusSettings(connect=(self.endpoint,), fleet=self.fleet)) as bus:
            yield bus


PLAN = {
    "schema": "voa.plan/1",
    "plan_id": "p1",
    "waypoints": [[2.0, 2.0], [26.0, 20.0]],
    "noise": {"q": [[0.2, 0.0], [0.0, 0.2]]},
}


def plan_bytes(rid: str, **over: Any) -> bytes:
    return json.dumps(PLAN | {"robot_id": rid} | over).encode()


def belief_bytes(rid: str, seq: int, step: int, plan_id: str = "p1") -> bytes:
    v = 0.2 * step
    doc = {
        "schema": "voa.belief/1",
        "robot_id": rid,
        "plan_id": plan_id,
        "seq": seq,
        "stamp": float(seq),
        "step": step,
        "mean": [2.0, 2.0],
        "cov": [[v, 0], [0, v]],
    }
    return json.dumps(doc).encode()


def fake_robot(bus: Bus, rid: str, steps: int = 3, known: Callable[[], bool] | None = None) -> Any:
    """Plan, token and ``steps`` beliefs of robot ``rid`` published from the test's session.

    ``known`` (e.g. "the coordinator lists rid online") is awaited before the beliefs: on a
    loaded machine they could otherwise overtake the token and the plan and be refused, as
    the coordinator must refuse beliefs of a robot it does not know yet."""
    keys = bus.keys
    if rid not in _QUERYABLES.setdefault(id(bus), set()):
        bus.queryable(keys.plan(rid), lambda q: q.reply(keys.plan(rid), plan_bytes(rid)))
        _QUERYABLES[id(bus)].add(rid)
    token = bus.token(keys.alive_robot(rid))
    bus.session.put(keys.plan(rid), plan_bytes(rid))
    if known is not None:
        wait_for(known, 10, f"the coordinator to know {rid}")
    for seq in range(steps):
        bus.session.put(keys.belief(rid), belief_bytes(rid, seq, seq))
    return token


#: Plan queryables already declared per bus session (one per robot is enough).
_QUERYABLES: dict[int, set[str]] = {}


def online(api: Api, rid: str) -> Callable[[], bool]:
    def check() -> bool:
        r = api.get(f"/robots/{rid}", timeout=2).json()
        return bool(r.get("online") and r.get("plan"))

    return check


def metrics(api: Api) -> dict[str, float]:
    out = {}
    response = api.get("/metrics", timeout=2)
    response.raise_for_status()
    for line in response.text.splitlines():
        if line and not line.startswith("#"):
            name, value = line.rsplit(" ", 1)
            out[name] = float(value)
    return out


@contextmanager
def two_robots_decided(tmp: Path, fleet_name: str) -> Iterator[Api]:
    """A router, a coordinator (4 candidates, its store in ``tmp``) and two fake robots on
    ``fleet_name``, once the coordinator has decided something: its API (operator token)."""
    fleet = Fleet(tmp, fleet_name)
    with (
        fleet.router(),
        fleet.coordinator(tmp / "voa.db", VOA_MAX_CANDIDATES="4") as (_proc, api),
        fleet.session() as bus,
    ):
        fake_robot(bus, "a1", steps=3, known=online(api, "a1"))
        fake_robot(bus, "b2", steps=2, known=online(api, "b2"))
        wait_for(lambda: api.get("/decisions").json()["total"], 30, "a decision")
        yield api


def one_active_at_a_time(decisions: list[dict[str, Any]]) -> None:
    """No decision twice with one helper: distinct ids, at most one active (the store's
    ``ACTIVE`` statuses), and each made only after the one before it had ended."""
    assert len({d["id"] for d in decisions}) == len(decisions)
    assert sum(d["status"] in ACTIVE for d in decisions) <= 1
    ordered = sorted(decisions, key=lambda d: d["created_at"])
    for before, after in itertools.pairwise(ordered):
        ended = [h["at"] for h in before["history"] if h["status"] not in ACTIVE]
        assert ended and ended[0] <= after["created_at"], (before, after)


def round_trip_scenario(tmp: Path, routes: dict[str, list[list[float]]]) -> Path:
    """A scenario file on ``paper:0``: each robot drives its route there and back three
    times (so the fleet keeps moving through a test)."""
    robots = [
        {"id": rid, "waypoints": (w + w[::-1]) * 3, "noise": {"delta_sigma": 0.2}}
        for rid, w in routes.items()
    ]
    path = tmp / "robots.json"
    path.write_text(json.dumps({"map": "paper:0", "robots": robots}))
    return path
