"""``voa router`` and ``voa robot`` as real processes on 127.0.0.1, watched over Zenoh.

Every wait is bounded; every process is killed in ``finally``. Each test uses its own fleet
prefix so that one test's robots never show up in another's subscriptions.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from robots.bus import Bus, BusSettings, open_session
from robots.motion import Plan
from robots.protocol import AssistMsg, BeliefMsg, PlanMsg, TruthMsg, decode, encode, encoding_of

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_for(condition: Callable[[], bool], timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.02)


@contextmanager
def voa(*args: str, log: Path) -> Iterator[subprocess.Popen[bytes]]:
    """Run ``voa <args>``; kill it on the way out whatever happened."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("VOA_")}
    with log.open("wb") as err:
        proc = subprocess.Popen(
            [sys.executable, "-m", "coordinator.cli", *args],
            cwd=ROOT,
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=err,
        )
        try:
            yield proc
        finally:
            if proc.poll() is None:
                proc.kill()
            proc.wait(timeout=10)


def router(port: int, tmp: Path, name: str = "router") -> Any:
    return voa("router", "--listen", f"tcp/127.0.0.1:{port}", log=tmp / f"{name}.log")


def robots(port: int, fleet: str, tmp: Path, *extra: str) -> Any:
    return voa(
        "robot", "--connect", f"tcp/127.0.0.1:{port}", "--fleet", fleet, *extra,
        log=tmp / "robot.log",
    )  # fmt: skip


class Watcher:
    """A test-side client session collecting plans, beliefs, truths and tokens."""

    def __init__(self, bus: Bus) -> None:
        self.bus = bus
        self.lock = threading.Lock()
        self.plans: dict[str, PlanMsg] = {}
        self.beliefs: dict[str, list[BeliefMsg]] = defaultdict(list)
        self.truths: dict[str, list[TruthMsg]] = defaultdict(list)
        self.alive: set[str] = set()
        #: Samples whose encoding or payload was wrong (a callback cannot fail the test).
        self.bad: list[str] = []
        keys = bus.keys
        bus.subscribe(keys.all_plans(), self._on(PlanMsg))
        bus.subscribe(keys.all_beliefs(), self._on(BeliefMsg))
        bus.subscribe(keys.all_truths(), self._on(TruthMsg))
        bus.subscribe_liveliness(keys.all_alive_robots(), self._on_token)

    def _on(self, kind: type[Any]) -> Callable[[Any], None]:
        def receive(sample: Any) -> None:
            wanted = encoding_of(kind.model_fields["schema_"].default)
            try:
                assert str(sample.encoding) == wanted, f"{sample.encoding} != {wanted}"
                msg = decode(sample.payload.to_bytes(), kind)
            except (AssertionError, ValueError) as exc:
                with self.lock:
                    self.bad.append(f"{sample.key_expr}: {exc}")
                return
            with self.lock:
                if isinstance(msg, PlanMsg):
                    self.plans[msg.robot_id] = msg
                elif isinstance(msg, BeliefMsg):
                    self.beliefs[msg.robot_id].append(msg)
                else:
                    self.truths[msg.robot_id].append(msg)

        return receive

    def _on_token(self, sample: Any) -> None:
        import zenoh

        rid = self.bus.keys.robot_of(str(sample.key_expr))
        assert rid is not None
        with self.lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add(rid)
            else:
                self.alive.discard(rid)

    def belief_count(self) -> int:
        with self.lock:
            return sum(len(v) for v in self.beliefs.values())

    def latest(self, rid: str) -> BeliefMsg:
        with self.lock:
            return self.beliefs[rid][-1]


@contextmanager
def watcher(port: int, fleet: str) -> Iterator[Watcher]:
    settings = BusSettings(connect=(f"tcp/127.0.0.1:{port}",), fleet=fleet)
    with open_session(settings) as bus:
        yield Watcher(bus)


@pytest.fixture(scope="module")
def shared_router(tmp_path_factory: pytest.TempPathFactory) -> Iterator[int]:
    port = free_port()
    with router(port, tmp_path_factory.mktemp("router")):
        yield port


def test_plans_beliefs_and_tokens(shared_router: int, tmp_path: Path) -> None:
    fleet = "voa/t-basic"
    with watcher(shared_router, fleet) as w, robots(shared_router, fleet, tmp_path, "--robots",
                                                    "3", "--time-scale", "20"):  # fmt: skip
        ids = {"r1", "r2", "r3"}
        wait_for(lambda: set(w.plans) == ids, 15, "three plans")
        wait_for(lambda: w.alive == ids, 5, "three liveliness tokens")
        wait_for(lambda: all(len(w.beliefs[r]) >= 10 for r in ids), 10, "ten beliefs each")
        with w.lock:
            for rid in ids:
                seqs = [b.seq for b in w.beliefs[rid]]
                steps = [b.step for b in w.beliefs[rid]]
                assert seqs == sorted(set(seqs)), seqs
                assert steps == sorted(steps) and steps[-1] > steps[0], steps
                assert all(b.plan_id == w.plans[rid].plan_id for b in w.beliefs[rid])
            assert len({tuple(p.waypoints) for p in w.plans.values()}) == 3  # distinct paths
            assert not w.bad, w.bad
        # A late joiner gets every plan from the queryables.
        replies = list(w.bus.session.get(w.bus.keys.all_plans(), timeout=3.0))
        late = {decode(r.ok.payload.to_bytes(), PlanMsg).robot_id for r in replies if r.ok}
        assert late == ids


def test_relocation_assist_resets_the_belief(shared_router: int, tmp_path: Path) -> None:
    fleet = "voa/t-assist"
    with watcher(shared_router, fleet) as w, robots(shared_router, fleet, tmp_path, "--robots",
                                                    "3", "--time-scale", "20"):  # fmt: skip
        wait_for(lambda: "r2" in w.plans and len(w.beliefs["r2"]) > 2, 15, "r2 moving")
        plan_msg = w.plans["r2"]
        plan = Plan.from_waypoints(plan_msg.waypoints, plan_msg.step_length)
        l = w.latest("r2").step + 15  # 0.75 s of wall time ahead at 20× speed
        assert l < plan.m
        assist = AssistMsg(
            schema="voa.assist/1", robot_id="r2", decision_id="d1", kind="relocation", step=l,
            plan_id=plan_msg.plan_id,
        )  # fmt: skip
        w.bus.session.put(w.bus.keys.assist("r2"), encode(assist), encoding=encoding_of(assist))
        wait_for(lambda: w.latest("r2").step >= l, 10, f"r2 at step {l}")
        with w.lock:
            at_l = next(b for b in w.beliefs["r2"] if b.step == l)
            truth = next(t for t in w.truths["r2"] if t.seq == at_l.seq)
        assert at_l.cov == ((0.0, 0.0), (0.0, 0.0))
        np.testing.assert_allclose(at_l.mean, plan.points[l])
        np.testing.assert_allclose(truth.position, plan.points[l])
        # Belief grows again from zero after the relocation.
        wait_for(lambda: w.latest("r2").step >= l + 2, 5, "two more steps")
        assert 0 < w.latest("r2").cov[0][0] < 0.2 * (l + 2)
    assert "relocation at step" in (tmp_path / "robot.log").read_text()


def test_sigterm_exits_cleanly_and_tokens_vanish(shared_router: int, tmp_path: Path) -> None:
    fleet = "voa/t-term"
    with watcher(shared_router, fleet) as w, robots(shared_router, fleet, tmp_path, "--robots",
                                                    "3", "--time-scale", "20") as proc:  # fmt: skip
        wait_for(lambda: len(w.alive) == 3, 15, "three tokens")
        started = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=5) == 0
        took = time.monotonic() - started
        wait_for(lambda: not w.alive, 3, "tokens to disappear")
    assert took < 5
    assert "stopped" in (tmp_path / "robot.log").read_text()


def test_router_restart_beliefs_resume(tmp_path: Path) -> None:
    port, fleet = free_port(), "voa/t-restart"
    with router(port, tmp_path, "router1") as first:
        with watcher(port, fleet) as w, robots(port, fleet, tmp_path, "--robots", "1",
                                               "--time-scale", "5"):  # fmt: skip
            wait_for(lambda: w.belief_count() >= 3, 15, "beliefs before the restart")
            first.send_signal(signal.SIGKILL)
            first.wait(timeout=5)
            time.sleep(0.5)
            before = w.latest("r1").seq
            with router(port, tmp_path, "router2"):
                wait_for(lambda: w.latest("r1").seq > before + 2, 20, "beliefs after restart")
                wait_for(lambda: w.alive == {"r1"}, 5, "the token back")
