"""``voa coordinator`` as a real process on 127.0.0.1: hostile input over Zenoh, SIGTERM,
SIGKILL and restart.

Every wait is bounded, every process is killed in ``finally`` and every test uses its own
fleet prefix, database and free ports.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from processes import (
    ROOT,
    Api,
    Fleet,
    belief_bytes,
    fake_robot,
    metrics,
    online,
    plan_bytes,
    wait_for,
)

from coordinator.service.shared import BaseDispatcher
from robots.wire.bus import Bus

# --- hostile input --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def hostile(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Fleet, Bus, Api, Any]]:
    tmp = tmp_path_factory.mktemp("hostile")
    fleet = Fleet(tmp, "test/hostile")
    with fleet.router(), fleet.coordinator(tmp / "voa.db", VOA_KINDS="relocation") as (proc, api):
        with fleet.session() as bus:
            fake_robot(bus, "good", steps=4, known=online(api, "good"))
            wait_for(
                lambda: api.get("/robots/good").json()["belief"]["seq"] == 3,
                10,
                "the good robot's belief",
            )
            yield fleet, bus, api, proc


junk = st.one_of(
    st.binary(max_size=300),
    st.text(max_size=200).map(str.encode),
    st.dictionaries(
        st.text(max_size=8),
        st.none() | st.integers() | st.floats() | st.text(max_size=8),
        max_size=6,
    ).map(lambda d: json.dumps(d | {"schema": "voa.belief/1"}).encode()),
    st.builds(
        lambda seq, step, a: json.dumps(
            {
                "schema": "voa.belief/1",
                "robot_id": "good",
                "plan_id": "p1",
                "seq": seq,
                "stamp": 0.0,
                "step": step,
                "mean": [0.0, 0.0],
                "cov": [[a, 1.0], [1.0, a]],
            }
        ).encode(),
        st.integers(-5, 3),
        st.integers(-3, 200),
        st.floats(-1, 0.99),
    ),
)


@settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(payload=junk, plan=st.booleans())
def test_hostile_payloads_are_refused(hostile: Any, payload: bytes, plan: bool) -> None:
    fleet, bus, _api, _proc = hostile
    key = fleet.keys.plan("good") if plan else fleet.keys.belief("good")
    bus.session.put(key, payload)


def test_after_the_storm_state_is_intact_and_rejections_counted(hostile: Any) -> None:
    fleet, bus, api, proc = hostile
    keys = fleet.keys
    named = {
        "out_of_order": belief_bytes("good", 1, 1),
        "plan_mismatch": belief_bytes("good", 99, 1, plan_id="other"),
        "step_out_of_range": belief_bytes("good", 99, 500),
        "non_finite": belief_bytes("good", 99, 1).replace(b"0.2", b"NaN"),
        "unknown_robot": belief_bytes("ghost", 0, 0),
        # Last: Zenoh's default congestion control may drop small samples queued behind it.
        "oversized": b" " * (70 * 1024),
    }
    bus.session.put(keys.plan("good"), plan_bytes("good", waypoints=[[1, 1], [1, 1]], plan_id="x"))
    for reason, payload in named.items():
        bus.session.put(keys.belief("ghost" if reason == "unknown_robot" else "good"), payload)
        time.sleep(0.02)

    def counted() -> dict[str, float] | None:
        m = metrics(api)
        want = [f'voa_messages_rejected_total{{kind="belief",reason="{r}"}}' for r in named]
        want.append('voa_messages_rejected_total{kind="plan",reason="bad_plan"}')
        return m if all(m.get(w, 0) >= 1 for w in want) else None

    m = wait_for(counted, 10, "every rejection reason counted")
    assert proc.poll() is None
    robot = api.get("/robots/good").json()
    assert robot["plan"]["plan_id"] == "p1" and robot["belief"]["seq"] == 3 and robot["online"]
    assert api.get("/robots/ghost").status_code == 404
    rejected = sum(v for k, v in m.items() if k.startswith("voa_messages_rejected_total"))
    received = sum(v for k, v in m.items() if k.startswith("voa_messages_total"))
    assert rejected >= 60 and received >= rejected + 5
    # Good input still flows.
    bus.session.put(keys.belief("good"), belief_bytes("good", 4, 4))
    wait_for(lambda: api.get("/robots/good").json()["belief"]["seq"] == 4, 5, "seq 4")


# --- lifecycle ------------------------------------------------------------------------------


def test_sigterm_is_clean_and_sigkill_restart_keeps_history(tmp_path: Path) -> None:
    fleet = Fleet(tmp_path, "test/restart")
    db = tmp_path / "voa.db"
    with fleet.router(), fleet.session() as bus:
        token = fake_robot(bus, "r1", steps=2)
        with fleet.coordinator(db, VOA_KINDS="relocation") as (proc, api):
            # A late joiner: the plan comes from the queryable, the belief is the next one.
            wait_for(lambda: api.get("/robots/r1").json()["online"], 10, "r1 online")
            bus.session.put(fleet.keys.belief("r1"), belief_bytes("r1", 2, 1))
            first = wait_for(lambda: api.get("/decisions").json()["items"], 15, "a decision")
            d = first[0]
            assert d["robot_id"] == "r1" and d["status"] == "proposed"
            proc.send_signal(signal.SIGKILL)
            proc.wait(timeout=5)
        with fleet.coordinator(db, VOA_KINDS="relocation") as (proc, api):
            page = api.get("/decisions").json()
            assert page["total"] == 1 and page["items"][0]["id"] == d["id"]
            # Fleet picked up again (the plan by query, presence by liveliness history) and the
            # reloaded decision still holds r1: the same belief does not decide twice.
            wait_for(lambda: api.get("/robots/r1").json()["online"], 10, "r1 online")
            bus.session.put(fleet.keys.belief("r1"), belief_bytes("r1", 5, 1))
            wait_for(lambda: api.get("/robots/r1").json()["belief"]["seq"] == 5, 5, "seq")
            time.sleep(0.5)
            assert api.get("/decisions").json()["total"] == 1
            assert api.get("/robots/r1").json()["active_decision"] == d["id"]
            # The robot goes: offline at once and its decision is cancelled with a reason.
            token.undeclare()
            wait_for(
                lambda: api.get(f"/decisions/{d['id']}").json()["status"] == "cancelled",
                3,
                "cancellation",
            )
            gone = api.get(f"/decisions/{d['id']}").json()
            assert gone["history"][-1]["reason"] == "robot offline"
            assert not api.get("/robots/r1").json()["online"]
            t0 = time.monotonic()
            proc.send_signal(signal.SIGTERM)
            assert proc.wait(timeout=8) == 0
            assert time.monotonic() - t0 < 5
    log = (tmp_path / "coordinator.log").read_text()
    assert "coordinator stopped" in log and "Traceback" not in log


def test_router_restart_is_survived(tmp_path: Path) -> None:
    fleet = Fleet(tmp_path, "test/router")
    with fleet.router() as router, fleet.coordinator(tmp_path / "voa.db") as (proc, api):
        router.kill()
        router.wait(timeout=5)
        r = wait_for(
            lambda: (h := api.get("/health")).status_code == 503 and h,
            10,
            "unhealthy without a router",
        )
        assert r.json()["bus_connected"] is False and r.json()["store_open"] is True
        with fleet.router():
            wait_for(lambda: api.get("/health").status_code == 200, 10, "reconnected")
            with fleet.session() as bus:
                fake_robot(bus, "r1", steps=2, known=online(api, "r1"))
        assert proc.poll() is None


class RecordingDispatcher(BaseDispatcher):
    """A stand-in for a dispatcher without flight phases: accepts at once, then completes."""

    def __init__(self) -> None:
        self.cancelled: list[tuple[str, str]] = []

    def dispatch(self, decision: Any, report: Callable[[str, Any, str], None]) -> None:
        report(decision.id, "dispatched", "helper on its way")
        report(decision.id, "completed", "assisted")

    def cancel(self, decision_id: str, reason: str) -> None:
        self.cancelled.append((decision_id, reason))


def _online_in(service: Any, rid: str) -> bool:
    view = service.robot(rid)
    return view is not None and view.online and view.plan is not None


def test_an_attached_dispatcher_moves_decisions_on(tmp_path: Path) -> None:
    from coordinator.service.core import Service
    from coordinator.service.store import Store
    from coordinator.settings import CoordinatorSettings
    from robots.model.mapfiles import load_map

    fleet = Fleet(tmp_path, "test/dispatch")
    conf = CoordinatorSettings(
        connect=[fleet.endpoint],
        fleet=fleet.fleet,
        debounce_s=0.05,
        kinds=["relocation"],
        db=str(tmp_path / "voa.db"),
    )
    with fleet.router(), Store(conf.db) as store:
        with Service(conf, store, load_map(conf.map), RecordingDispatcher()) as service:
            with fleet.session() as bus:
                fake_robot(bus, "r1", steps=2, known=lambda: _online_in(service, "r1"))
                done = wait_for(
                    lambda: store.list_decisions(status="completed").items, 10, "completed"
                )
        d = done[0]
        assert [h.status for h in d.history] == ["proposed", "dispatched", "completed"]
        assert d.history[1].reason == "helper on its way"
        assert service.active() == {}


def test_options_win_over_environment_which_wins_over_defaults(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from coordinator.cli.main import build_parser
    from coordinator.settings import CoordinatorSettings
    from robots.wire.config import load

    def _parse(argv: list[str]) -> Any:
        return build_parser(argv).parse_args(argv)

    def _settings(args: Any) -> CoordinatorSettings:
        return load(CoordinatorSettings, args)

    for name in list(os.environ):
        if name.startswith("VOA_"):
            monkeypatch.delenv(name)
    defaults = _settings(_parse(["coordinator"]))
    assert (defaults.api_host, defaults.api_port, defaults.db) == ("127.0.0.1", 8080, "voa.db")
    assert defaults.normalisation == "path_length"
    assert defaults.connect == ["tcp/127.0.0.1:7447"]
    monkeypatch.setenv("VOA_CONNECT", "tcp/10.0.0.1:7447, tcp/10.0.0.2:7447")
    monkeypatch.setenv("VOA_KINDS", "relocation")
    monkeypatch.setenv("VOA_API_PORT", "9000")
    monkeypatch.setenv("VOA_HELPER_HOME", "5,6")
    env = _settings(_parse(["coordinator"]))
    assert env.connect == ["tcp/10.0.0.1:7447", "tcp/10.0.0.2:7447"] and env.api_port == 9000
    assert env.kinds == ["relocation"] and env.helper_home == (5.0, 6.0)
    args = [
        "coordinator",
        "--connect",
        "tcp/127.0.0.1:1",
        "--connect",
        "tcp/127.0.0.1:2",
        "--api-port",
        "9100",
        "--fleet",
        "x/y",
        "--db",
        "a.db",
        "--map",
        "paper:3",
        "--helper-home",
        "-1.5,2",
    ]
    cli = _settings(_parse(args))
    assert cli.connect == ["tcp/127.0.0.1:1", "tcp/127.0.0.1:2"] and cli.api_port == 9100
    assert (cli.fleet, cli.db, cli.map, cli.kinds) == ("x/y", "a.db", "paper:3", ["relocation"])
    assert cli.helper_home == (-1.5, 2.0)


def test_bad_configuration_exits_2(tmp_path: Path) -> None:
    for args, env in [
        (["--map", str(tmp_path / "missing.npy")], {}),
        (["--kinds", "teleport"], {}),
        ([], {"VOA_API_PORT": "many"}),
        (["--fleet", "a/*"], {}),
    ]:
        clean = {k: v for k, v in os.environ.items() if not k.startswith("VOA_")} | env
        done = subprocess.run(
            [sys.executable, "-m", "coordinator.cli.main", "coordinator", *args],
            cwd=ROOT,
            env=clean,
            capture_output=True,
            text=True,
            timeout=30,
        )
        assert done.returncode == 2, (args, done.stderr)
        assert done.stderr.startswith("voa: error: ") and "Traceback" not in done.stderr


def test_a_restarted_robot_process_gets_decisions_again(tmp_path: Path) -> None:
    """A seeded robot repeats the same beliefs after a restart: that must not look like a
    replay of its old decision."""
    fleet = Fleet(tmp_path, "test/rerun")
    with (
        fleet.router(),
        fleet.coordinator(tmp_path / "voa.db", VOA_KINDS="relocation") as (_proc, api),
        fleet.session() as bus,
    ):
        token = fake_robot(bus, "r1", steps=2, known=online(api, "r1"))
        wait_for(lambda: api.get("/decisions").json()["total"] == 1, 10, "decision 1")
        token.undeclare()
        wait_for(
            lambda: api.get("/decisions", params={"status": "cancelled"}).json()["total"] == 1,
            5,
            "cancelled",
        )
        fake_robot(bus, "r1", steps=2, known=online(api, "r1"))
        page = wait_for(
            lambda: (p := api.get("/decisions").json())["total"] == 2 and p,
            10,
            "decision 2",
        )
        first, second = page["items"][1], page["items"][0]
        assert first["id"] != second["id"] and first["step"] == second["step"]
        assert second["status"] == "proposed"
