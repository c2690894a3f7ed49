"""``voa router`` and ``voa robot`` as real processes on 127.0.0.1, watched over Zenoh.

Every wait is bounded; every process is killed in ``finally``. Each test uses its own fleet
prefix so that one test's robots never show up in another's subscriptions.
"""

from __future__ import annotations

import argparse
import os
import signal
import threading
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from processes import free_port, voa, wait_for

from robots.model.motion import Plan
from robots.sim.scenario import ScenarioError, build_robots, load_cost_map, load_scenario
from robots.wire.bus import (
    Bus,
    BusOptions,
    BusSettings,
    RouterOptions,
    build_config,
    config_dict,
    open_session,
)
from robots.wire.config import load
from robots.wire.protocol import (
    AssistMsg,
    BeliefMsg,
    PlanMsg,
    TruthMsg,
    decode,
    encode,
    encoding_of,
)

ROOT = Path(__file__).resolve().parents[1]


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


def test_settings_come_from_env_and_options(monkeypatch: pytest.MonkeyPatch) -> None:
    for name in list(os.environ):
        if name.startswith("VOA_"):
            monkeypatch.delenv(name)
    monkeypatch.setenv("VOA_CONNECT", "tcp/10.0.0.1:7447, tcp/10.0.0.2:7447")
    monkeypatch.setenv("VOA_FLEET", "site/a")
    given = argparse.Namespace(connect=None, fleet=None)
    s = load(BusOptions, given).bus(lease_ms=2000)
    assert s.connect == ("tcp/10.0.0.1:7447", "tcp/10.0.0.2:7447") and s.fleet == "site/a"
    given = argparse.Namespace(connect=["tcp/127.0.0.1:1"], fleet=None)
    s = load(BusOptions, given).bus()
    assert s.connect == ("tcp/127.0.0.1:1",) and s.fleet == "site/a"
    monkeypatch.delenv("VOA_CONNECT")
    conf = config_dict(load(BusOptions, argparse.Namespace()).bus(lease_ms=2000))
    assert conf["scouting/multicast/enabled"] is False
    assert conf["scouting/gossip/enabled"] is False
    assert conf["connect/endpoints"] == ["tcp/127.0.0.1:7447"]
    assert conf["connect/timeout_ms"] == 10_000 and conf["transport/link/tx/lease"] == 2000
    monkeypatch.setenv("VOA_LISTEN", "tcp/[::]:9")
    routed = config_dict(load(RouterOptions, argparse.Namespace()).bus())
    assert routed["listen/endpoints"] == ["tcp/[::]:9"] and routed["connect/endpoints"] == []
    assert "transport/link/tx/lease" not in routed  # Zenoh's default lease for the router
    build_config(BusSettings())  # Zenoh accepts every key
    monkeypatch.setenv("VOA_FLEET", "a/*")
    with pytest.raises(ValueError, match="fleet"):
        load(BusOptions, argparse.Namespace())


SCENARIO = """
map: tiny.csv
robots:
  - id: slow
    waypoints: [[0.5, 0.5], [3.5, 0.5]]
    step_length: 0.5
    noise: {q: [[0.01, 0.0], [0.0, 0.002]], frame: path}
    speed: 0.5
    start_delay: 1.0
"""


def test_scenario_file_is_read_and_checked(tmp_path: Path) -> None:
    (tmp_path / "tiny.csv").write_text("1,2,3,4\n5,6,7,8\n")
    path = tmp_path / "fleet.yaml"
    path.write_text(SCENARIO)
    scenario, base = load_scenario(path)
    [robot] = build_robots(scenario, load_cost_map(scenario.map or "", base), seed=0)
    assert robot.plan.m == 6 and robot.noise.frame == "path" and robot.next_time == 1.0
    assert robot.step_duration() == 1.0  # 0.5 m at 0.5 m/s
    path.write_text(SCENARIO.replace("frame: path}", "frame: path, delta_sigma: 0.2}"))
    with pytest.raises(ScenarioError, match="exactly one of"):
        load_scenario(path)
    path.write_text(SCENARIO.replace("id: slow", "id: 'bad id'"))
    with pytest.raises(ScenarioError, match="id"):
        load_scenario(path)


def test_scenario_robot_refuses_bad_assists(shared_router: int, tmp_path: Path) -> None:
    fleet = "voa/t-scenario"
    path = tmp_path / "fleet.json"
    path.write_text(
        '{"robots": [{"id": "s1", "waypoints": [[10, 10], [40, 10]], "start_delay": 0.5}]}'
    )
    with watcher(shared_router, fleet) as w, robots(shared_router, fleet, tmp_path,
                                                    "--scenario", str(path)):  # fmt: skip
        wait_for(lambda: "s1" in w.plans and len(w.beliefs["s1"]) > 0, 15, "s1 publishing")
        assert w.plans["s1"].waypoints == [(10.0, 10.0), (40.0, 10.0)]
        key = w.bus.keys.assist("s1")
        w.bus.session.put(key, b"{not json", encoding=encoding_of("voa.assist/1"))
        stale = AssistMsg(
            schema="voa.assist/1", robot_id="s1", decision_id="d9", kind="localization",
            step=20, plan_id="another-plan",
        )  # fmt: skip
        w.bus.session.put(key, encode(stale), encoding=encoding_of(stale))
        log = tmp_path / "robot.log"
        wait_for(lambda: "refused: wrong_plan" in log.read_text(), 5, "the wrong_plan refusal")
        assert "assist rejected: malformed" in log.read_text()
        assert not any(b.correcting for b in w.beliefs["s1"])


def test_a_frozen_robot_is_seen_gone_within_the_lease(shared_router: int, tmp_path: Path) -> None:
    fleet = "voa/t-frozen"
    with watcher(shared_router, fleet) as w, robots(shared_router, fleet, tmp_path, "--robots",
                                                    "1") as proc:  # fmt: skip
        wait_for(lambda: w.alive == {"r1"}, 15, "the token")
        proc.send_signal(signal.SIGSTOP)
        try:
            started = time.monotonic()
            wait_for(lambda: not w.alive, 4, "the frozen robot's token to go")
            assert time.monotonic() - started < 3.5  # 2000 ms lease, not Zenoh's 10 s
        finally:
            proc.send_signal(signal.SIGCONT)
