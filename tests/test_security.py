"""The secured bus (issue 14): ``voa security init``, mTLS at a real ``voa router``, Zenoh's own
access control by certificate name, ``--zenoh-config``, and the refusal of replayed beliefs and
assists by the coordinator and by the robots.

The process tests share one secured fleet (a router and a coordinator over mTLS, module
scope) and talk to it through sessions holding the identities of a security directory:
``robots-fake`` (robots a1, b2, played by the test), ``robots-sim`` (r1, a real ``voa robot``),
``robots-spare`` (z9, nobody's process here), ``coordinator`` and ``observer``.
"""

from __future__ import annotations

import json
import stat
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import json5
import numpy as np
import pytest
from cryptography import x509
from processes import (
    ROOT,
    Api,
    belief_bytes,
    clean_env,
    coordinator_args,
    free_port,
    metrics,
    operator_token,
    plan_bytes,
    voa,
    wait_for,
)

from coordinator.cli.security import init_directory
from coordinator.service.fleet import FleetState
from drone.signing import read_key_file
from robots.model.costmap import CostMap
from robots.model.motion import MotionNoise, Plan
from robots.sim.simulator import SimRobot
from robots.wire import security as sec
from robots.wire.bus import (
    Bus,
    BusOptions,
    BusSettings,
    RouterOptions,
    config_document,
    merge,
    nest,
    open_session,
)
from robots.wire.certs import alternative_names, common_name, issue, new_authority
from robots.wire.config import ConfigError
from robots.wire.protocol import AssistMsg, BeliefMsg, Keys, PlanMsg, decode, encode, encoding_of

VOA = [sys.executable, "-m", "coordinator.cli.main"]
FLEET = "test/secure"
KEYS = Keys(FLEET)
PROCESSES = ["fake=a1,b2", "sim=r1", "spare=z9"]


def init_cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*VOA, "security", "init", *args],
        cwd=ROOT,
        env=clean_env(),
        capture_output=True,
        text=True,
        timeout=120,
    )


# --- voa security init ----------------------------------------------------------------------


@pytest.mark.process
def test_init_writes_every_file_and_refuses_to_overwrite(tmp_path: Path) -> None:
    folder = tmp_path / "sec"
    argv = [str(folder), "--robot-process", "A=r1,r2", "--robot-process", "B=r3"]
    argv += ["--router-host", "zenoh", "--router-host", "10.1.2.3", "--fleet", "site/x"]
    done = init_cli(*argv)
    assert done.returncode == 0, done.stderr
    expected = {"ca.crt", "ca.key", "mavlink-signing.key", "router.json5"}
    for identity in ("router", "coordinator", "observer", "robots-A", "robots-B"):
        expected |= {f"{identity}.crt", f"{identity}.key"}
    assert {p.name for p in folder.iterdir()} == expected
    for name in expected:  # private keys and the passphrase are the owner's alone
        mode = stat.S_IMODE((folder / name).stat().st_mode)
        secret = name.endswith(".key")
        assert mode == (0o600 if secret else 0o644), (name, oct(mode))
    ca = x509.load_pem_x509_certificate((folder / "ca.crt").read_bytes())
    for identity in ("router", "coordinator", "observer", "robots-A", "robots-B"):
        pem = (folder / f"{identity}.crt").read_bytes()
        assert common_name(pem) == identity
        x509.load_pem_x509_certificate(pem).verify_directly_issued_by(ca)
    assert alternative_names((folder / "router.crt").read_bytes()) == ["zenoh", "10.1.2.3"]
    assert len(read_key_file(folder / "mavlink-signing.key")) == 32  # what the drone reads
    doc = json5.loads((folder / "router.json5").read_text())
    assert doc["transport"]["link"]["tls"]["enable_mtls"] is True
    assert doc["transport"]["link"]["tls"]["root_ca_certificate"] == str(folder / "ca.crt")
    acl = doc["access_control"]
    assert acl["enabled"] and acl["default_permission"] == "deny"
    assert {s["id"]: s["cert_common_names"] for s in acl["subjects"]} == {
        "robots-A": ["robots-A"],
        "robots-B": ["robots-B"],
        "coordinator": ["coordinator"],
        "observer": ["observer"],
    }
    publish = next(r for r in acl["rules"] if r["id"] == "robots-B-publish")
    assert publish["key_exprs"] == [
        "site/x/robots/r3/plan",
        "site/x/robots/r3/belief",
        "site/x/robots/r3/truth",
    ]
    # A second init over it is refused and leaves every file as it was; --force replaces all.
    before = {p.name: p.read_bytes() for p in folder.iterdir()}
    again = init_cli(*argv)
    assert again.returncode == 2 and "voa: error:" in again.stderr and "--force" in again.stderr
    assert {p.name: p.read_bytes() for p in folder.iterdir()} == before
    forced = init_cli(*argv, "--force")
    assert forced.returncode == 0, forced.stderr
    assert (folder / "ca.crt").read_bytes() != before["ca.crt"]
    # Bad input: one line, exit 2.
    for bad, words in [
        (["--robot-process", "A"], "NAME=ROBOT"),
        (["--robot-process", "A=r1", "--robot-process", "B=r1"], "r1 is in both"),
        (["--robot-process", "A/x=r1"], "robot process name"),
        ([], "at least one --robot-process"),
    ]:
        refused = init_cli(str(tmp_path / "other"), *bad)
        assert refused.returncode == 2 and words in refused.stderr, refused.stderr
        assert len(refused.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "other").exists()


def test_the_access_control_gives_each_identity_its_part_only() -> None:
    keys = Keys("f")
    acl = sec.access_control(keys, [sec.RobotProcess.parse("A=r1,r2")])
    rules = {r["id"]: r for r in acl["rules"]}
    policies = {p["id"]: set(p["rules"]) for p in acl["policies"]}

    def allowed(identity: str, message: str, flow: str) -> set[str]:
        return {
            k
            for rid in policies[identity]
            if message in rules[rid]["messages"] and flow in rules[rid]["flows"]
            for k in rules[rid]["key_exprs"]
        }

    own = {f"f/robots/{r}/{m}" for r in ("r1", "r2") for m in ("plan", "belief", "truth")}
    assert allowed("robots-A", "put", "ingress") == own
    assert allowed("robots-A", "declare_subscriber", "ingress") == {
        "f/robots/r1/assist",
        "f/robots/r2/assist",
    }
    assert allowed("robots-A", "liveliness_token", "ingress") == {
        "f/alive/robots/r1",
        "f/alive/robots/r2",
    }
    assert allowed("robots-A", "reply", "ingress") == {"f/robots/r1/plan", "f/robots/r2/plan"}
    assert allowed("coordinator", "put", "ingress") == {
        "f/robots/*/assist",
        "f/decisions",
        "f/drones/*",
    }
    assert allowed("observer", "put", "ingress") == set()
    # Publishers learn of subscribers from their declarations; the observer publishes nothing.
    assert allowed("robots-A", "declare_subscriber", "egress") == {"f/**"}
    assert allowed("coordinator", "declare_subscriber", "egress") == {"f/**"}
    assert allowed("observer", "declare_subscriber", "egress") == set()
    assert allowed("observer", "declare_subscriber", "ingress") == {"f/**"}
    for message in ("delete", "liveliness_query"):  # nothing a robot process needs
        assert allowed("robots-A", message, "ingress") == set()
    with pytest.raises(sec.SecurityError, match="r1 is in both"):
        sec.access_control(keys, [sec.RobotProcess.parse(t) for t in ("A=r1", "B=r2,r1")])


def test_docs_security_md_tables_every_rule() -> None:
    """docs/security.md's table names each rule with its flow, messages and key expressions
    as robots/wire/security.py writes them (for a process NAME with robots r…, fleet F)."""
    text = (ROOT / "docs" / "security.md").read_text()
    acl = sec.access_control(Keys("F"), [sec.RobotProcess.parse("NAME=r1")])
    for rule in acl["rules"]:
        row = next((line for line in text.splitlines() if f"| `{rule['id']}` |" in line), None)
        assert row is not None, f"docs/security.md has no row for {rule['id']}"
        cells = [c.strip() for c in row.split("|")]
        assert cells[3] == rule["flows"][0], rule["id"]
        assert cells[4] == ", ".join(f"`{m}`" for m in rule["messages"]), rule["id"]
        for key in rule["key_exprs"]:
            short = key.replace("F/robots/r1/", "F/robots/r…/").replace("/r1", "/r…")
            assert f"`{short}`" in cells[5] or f"`…/{short.rsplit('/', 1)[-1]}`" in cells[5], (
                rule["id"],
                key,
            )


# --- --zenoh-config -------------------------------------------------------------------------


def test_zenoh_config_is_merged_over_the_fleet_s_own(tmp_path: Path) -> None:
    assert nest({"a/b": 1, "a/c": {"d": 2}, "e": 3}) == {"a": {"b": 1, "c": {"d": 2}}, "e": 3}
    assert merge({"a": {"b": 1, "c": [1, 2]}, "x": 1}, {"a": {"c": [3]}, "y": 2}) == {
        "a": {"b": 1, "c": [3]},
        "x": 1,
        "y": 2,
    }
    path = tmp_path / "zenoh.json5"
    path.write_text(
        """// JSON5: comments, unquoted keys, trailing commas
        {
          connect: { endpoints: ["tcp/127.0.0.1:9"], },
          transport: { link: { tx: { lease: 3000 } } },
          queries_default_timeout: 2500,
        }
        """
    )
    plain = BusOptions(connect=["tcp/127.0.0.1:1"]).bus(lease_ms=2000)
    merged = BusOptions(connect=["tcp/127.0.0.1:1"], zenoh_config=str(path)).bus(lease_ms=2000)
    base, doc = config_document(plain), config_document(merged)
    assert base["connect"]["endpoints"] == ["tcp/127.0.0.1:1"]
    assert doc["connect"]["endpoints"] == ["tcp/127.0.0.1:9"]  # the file's list wins whole
    assert doc["connect"]["timeout_ms"] == base["connect"]["timeout_ms"]  # the rest stays ours
    assert doc["transport"]["link"]["tx"]["lease"] == 3000
    assert doc["queries_default_timeout"] == 2500
    assert (
        doc["scouting"]
        == base["scouting"]
        == {
            "multicast": {"enabled": False},
            "gossip": {"enabled": False},
        }
    )
    for text, words in [
        ("{connect: ", "zenoh.json5"),
        ("[1, 2]", "not a JSON5 object"),
        ('{"no_such_zenoh_key": 1}', "Zenoh refuses it"),
    ]:
        path.write_text(text)
        with pytest.raises(ConfigError, match=words):
            BusOptions(zenoh_config=str(path)).bus()
    with pytest.raises(ConfigError, match="zenoh-config"):
        BusOptions(zenoh_config=str(tmp_path / "missing.json5")).bus()


@pytest.mark.process
def test_a_router_listens_where_its_zenoh_config_says(tmp_path: Path) -> None:
    given, chosen = free_port(), free_port()
    path = tmp_path / "router.json5"
    path.write_text(f'{{listen: {{endpoints: ["tcp/127.0.0.1:{chosen}"]}}}}')
    args = ("router", "--listen", f"tcp/127.0.0.1:{given}", "--zenoh-config", str(path))
    with voa(*args, log=tmp_path / "router.log"):
        wait_for(lambda: "listening" in (tmp_path / "router.log").read_text(), 30, "the router")
        settings = BusSettings(connect=(f"tcp/127.0.0.1:{chosen}",), connect_timeout_ms=5000)
        with open_session(settings) as bus:
            assert bus.session.info.routers_zid()  # connected to it on the file's port


# --- the security options of every process --------------------------------------------------


@pytest.fixture(scope="module")
def folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("security") / "sec"
    processes = [sec.RobotProcess.parse(p) for p in PROCESSES]
    init_directory(
        path,
        processes,
        hosts=["localhost", "127.0.0.1"],
        keys=KEYS,
        days=30,
        router_dir=None,
        force=False,
    )
    return path


def test_security_options_make_an_mtls_session(folder: Path) -> None:
    robot = BusOptions(connect=["tls/127.0.0.1:1"], security=str(folder)).bus(
        identity="robots-fake"
    )
    doc = config_document(robot)
    tls = doc["transport"]["link"]["tls"]
    assert tls["connect_certificate"] == str(folder / "robots-fake.crt")
    assert tls["enable_mtls"] is True and doc["transport"]["link"]["protocols"] == ["tls"]
    router = RouterOptions(listen=["tls/127.0.0.1:1"], security=str(folder)).bus()
    rdoc = config_document(router)
    assert rdoc["access_control"]["default_permission"] == "deny"
    assert rdoc["transport"]["link"]["tls"]["listen_certificate"] == str(folder / "router.crt")
    with pytest.raises(ConfigError, match="every endpoint is tls"):
        BusOptions(connect=["tcp/127.0.0.1:1"], security=str(folder)).bus(identity="observer")
    with pytest.raises(ConfigError, match="every endpoint is tls"):
        RouterOptions(listen=["tcp/127.0.0.1:1"], security=str(folder)).bus()
    with pytest.raises(ConfigError, match=r"lacks robots-nobody\.crt"):
        BusOptions(connect=["tls/127.0.0.1:1"], security=str(folder)).bus(identity="robots-nobody")


@pytest.mark.process
@pytest.mark.parametrize(
    ("args", "words"),
    [
        (["robot", "--identity", "fake"], "every endpoint is tls"),
        (["robot", "--connect", "tls/127.0.0.1:9"], "--security needs --identity"),
        (["robot", "--connect", "tls/127.0.0.1:9", "--identity", "nobody"], "lacks robots-nobody"),
        (["router", "--listen", "tcp/127.0.0.1:9"], "every endpoint is tls"),
        (["coordinator", "--connect", "tcp/127.0.0.1:9"], "every endpoint is tls"),
        (["healthcheck", "--alive", "robots/*"], "every endpoint is tls"),
    ],
)
def test_a_bad_secured_command_line_exits_2(folder: Path, args: list[str], words: str) -> None:
    done = subprocess.run(
        [*VOA, *args, "--security", str(folder)],
        cwd=ROOT,
        env=clean_env(),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 2 and words in done.stderr, done.stderr


# --- a secured fleet ------------------------------------------------------------------------


class SecureFleet:
    def __init__(self, folder: Path, tmp: Path, endpoint: str, api: Api) -> None:
        self.folder, self.tmp, self.endpoint, self.api = folder, tmp, endpoint, api

    @contextmanager
    def session(self, identity: str | None, **tls: Any) -> Iterator[Bus]:
        """A client session with ``identity``'s certificate (None: ``tls`` as given)."""
        if identity is not None:
            options = BusOptions(connect=[self.endpoint], fleet=FLEET, security=str(self.folder))
            settings = options.bus(identity=identity)
        else:
            settings = BusSettings(
                connect=(self.endpoint,),
                fleet=FLEET,
                connect_timeout_ms=3000,
                extra={"transport/link/tls": tls},
            )
        with open_session(settings) as bus:
            yield bus

    def rejected(self, reason: str) -> float:
        name = f'voa_messages_rejected_total{{kind="belief",reason="{reason}"}}'
        return metrics(self.api).get(name, 0.0)


@pytest.fixture(scope="module")
def fleet(folder: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[SecureFleet]:
    tmp = tmp_path_factory.mktemp("fleet")
    port, api_port = free_port(), free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    db = tmp / "voa.db"
    token = operator_token(db)
    security = ("--security", str(folder))
    with voa("router", "--listen", endpoint, *security, log=tmp / "router.log"):
        wait_for(lambda: "listening" in (tmp / "router.log").read_text(), 30, "the router")
        with voa(
            *coordinator_args(endpoint, FLEET, api_port, db),
            *security,
            log=tmp / "coordinator.log",
            env={"VOA_DEBOUNCE_S": "0.05", "VOA_MAX_CANDIDATES": "4", "VOA_KINDS": "relocation"},
        ):
            api = Api(f"http://127.0.0.1:{api_port}", token)
            wait_for(lambda: api.get("/health", timeout=1).json()["ok"], 60, "health")
            yield SecureFleet(folder, tmp, endpoint, api)


def replier(rid: str) -> Any:
    """A plan queryable's callback: robot ``rid``'s plan on its own key."""
    key, plan = KEYS.plan(rid), plan_bytes(rid)
    return lambda query: query.reply(key, plan)


def robot_known(api: Api, rid: str) -> bool:
    r = api.get(f"/robots/{rid}", timeout=2)
    return r.status_code == 200 and bool(r.json().get("online") and r.json().get("plan"))


def belief_seq(api: Api, rid: str) -> int | None:
    r = api.get(f"/robots/{rid}", timeout=2)
    belief = r.json().get("belief") if r.status_code == 200 else None
    return None if belief is None else int(belief["seq"])


@pytest.mark.process
def test_clients_without_a_valid_certificate_cannot_connect(
    fleet: SecureFleet, folder: Path, tmp_path: Path
) -> None:
    import zenoh

    ca = str(folder / "ca.crt")
    other = new_authority("someone else's CA")
    forged = issue(other, "coordinator")  # the right name, the wrong CA
    (tmp_path / "forged.crt").write_bytes(forged.cert_pem)
    (tmp_path / "forged.key").write_bytes(forged.key_pem)
    attempts = {
        "no certificate": {"root_ca_certificate": ca},
        "another CA's certificate": {
            "root_ca_certificate": ca,
            "enable_mtls": True,
            "connect_certificate": str(tmp_path / "forged.crt"),
            "connect_private_key": str(tmp_path / "forged.key"),
        },
    }
    for what, tls in attempts.items():
        with pytest.raises(zenoh.ZError, match="Unable to connect"):
            with fleet.session(None, **tls):
                pass
        print("refused:", what)
    plain = BusSettings(connect=(fleet.endpoint.replace("tls/", "tcp/"),), connect_timeout_ms=3000)
    with pytest.raises(zenoh.ZError):  # plain tcp to the TLS port: no session either
        with open_session(plain):
            pass
    with fleet.session("observer") as bus:  # the fleet's own certificates do connect
        assert bus.session.info.routers_zid()


@pytest.mark.process
def test_the_coordinator_works_end_to_end_over_mtls(fleet: SecureFleet, tmp_path: Path) -> None:
    api = fleet.api
    decisions: list[bytes] = []
    with fleet.session("observer") as watcher, fleet.session("robots-fake") as robots:
        watcher.subscribe(KEYS.decisions, lambda s: decisions.append(s.payload.to_bytes()))
        for rid in ("a1", "b2"):
            robots.queryable(KEYS.plan(rid), replier(rid))
        # b2's plan is never published: the coordinator has it from its queryable, through
        # the router's query and reply rules.
        robots.session.put(KEYS.plan("a1"), plan_bytes("a1"))
        robots.token(KEYS.alive_robot("a1"))
        robots.token(KEYS.alive_robot("b2"))
        for rid in ("a1", "b2"):
            wait_for(lambda rid=rid: robot_known(api, rid), 30, f"{rid} online with its plan")
        for seq in range(3):
            robots.session.put(KEYS.belief("a1"), belief_bytes("a1", seq, seq))
            robots.session.put(KEYS.belief("b2"), belief_bytes("b2", seq, seq))
        wait_for(lambda: api.get("/decisions").json()["total"], 60, "a decision")
        wait_for(lambda: decisions, 10, "the decision on the bus, seen by the observer")
        assert json.loads(decisions[0])["schema"] == "voa.decision/1"
        assert api.as_(None).get("/robots").status_code == 401  # REST still wants its token
        # The health probe joins as the observer and sees the robots' tokens.
        probe = subprocess.run(
            [*VOA, "healthcheck", "--alive", "robots/*", "--timeout", "5"],
            cwd=ROOT,
            env=clean_env(
                {
                    "VOA_CONNECT": fleet.endpoint,
                    "VOA_FLEET": FLEET,
                    "VOA_SECURITY": str(fleet.folder),
                }
            ),
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert probe.returncode == 0, probe.stderr


@pytest.mark.process
def test_a_robot_process_speaks_only_for_its_robots(fleet: SecureFleet) -> None:
    api = fleet.api
    with fleet.session("robots-fake") as rogue:
        # Its own robot goes through (the positive control) ...
        rogue.session.put(KEYS.plan("b2"), plan_bytes("b2"))
        rogue.token(KEYS.alive_robot("b2"))
        wait_for(lambda: robot_known(api, "b2"), 30, "b2 known")
        # ... another process's robot does not: plan, token, belief all dropped by the router.
        rogue.session.put(KEYS.plan("z9"), plan_bytes("z9"))
        rogue.token(KEYS.alive_robot("z9"))
        rogue.session.put(KEYS.belief("z9"), belief_bytes("z9", 0, 0))
        # A forged decision is dropped too (an observer would have seen it).
        seen: list[bytes] = []
        with fleet.session("observer") as watcher:
            watcher.subscribe(KEYS.decisions, lambda s: seen.append(s.payload.to_bytes()))
            time.sleep(0.5)
            rogue.session.put(KEYS.decisions, b'{"schema": "voa.decision/1"}')
            base = belief_seq(api, "b2") or 0
            rogue.session.put(KEYS.belief("b2"), belief_bytes("b2", base + 100, 1))
            wait_for(lambda: belief_seq(api, "b2") == base + 100, 20, "b2's later belief")
            time.sleep(0.5)
        assert api.get("/robots/z9").status_code == 404
        assert all(b'"schema": "voa.decision/1"}' != s for s in seen)
        ids = [r["robot_id"] for r in api.get("/robots").json()["items"]]
        assert "z9" not in ids


@pytest.mark.process
def test_the_observer_may_watch_but_not_publish(fleet: SecureFleet) -> None:
    api = fleet.api
    beliefs: list[str] = []
    with fleet.session("robots-fake") as robots, fleet.session("observer") as observer:
        robots.session.put(KEYS.plan("a1"), plan_bytes("a1"))
        robots.token(KEYS.alive_robot("a1"))
        wait_for(lambda: robot_known(api, "a1"), 30, "a1 known")
        observer.subscribe(KEYS.all_beliefs(), lambda s: beliefs.append(str(s.key_expr)))
        time.sleep(0.5)
        base = (belief_seq(api, "a1") or 0) + 1
        robots.session.put(KEYS.belief("a1"), belief_bytes("a1", base, 1))
        wait_for(lambda: KEYS.belief("a1") in beliefs, 10, "the observer to see a1's belief")
        # The observer's belief with a far larger seq is dropped at the router: had the
        # coordinator taken it, the robot's next belief (a smaller seq) would be refused.
        observer.session.put(KEYS.belief("a1"), belief_bytes("a1", base + 10_000, 2))
        time.sleep(1.0)
        robots.session.put(KEYS.belief("a1"), belief_bytes("a1", base + 1, 2))
        wait_for(lambda: belief_seq(api, "a1") == base + 1, 20, "a1's next belief")
        time.sleep(0.5)
        assert belief_seq(api, "a1") == base + 1


@pytest.mark.process
def test_the_coordinator_refuses_a_belief_replayed_from_an_earlier_run(
    fleet: SecureFleet,
) -> None:
    api = fleet.api

    def belief(run: str, seq: int, step: int) -> bytes:
        doc = json.loads(belief_bytes("b2", seq, step))
        return json.dumps(doc | {"run_id": run}).encode()

    with fleet.session("robots-fake") as robots:
        robots.session.put(KEYS.plan("b2"), plan_bytes("b2"))
        robots.token(KEYS.alive_robot("b2"))
        wait_for(lambda: robot_known(api, "b2"), 30, "b2 known")
        stale, out_of_order = fleet.rejected("stale_run"), fleet.rejected("out_of_order")
        robots.session.put(KEYS.belief("b2"), belief("run-1", 50, 5))
        wait_for(lambda: belief_seq(api, "b2") == 50, 20, "run 1's belief")
        # The robot restarts: run 2 counts from 0 again and is taken.
        robots.session.put(KEYS.belief("b2"), belief("run-2", 0, 0))
        wait_for(lambda: belief_seq(api, "b2") == 0, 20, "run 2's first belief")
        # A belief of run 1 played back now is refused, whatever its seq ...
        robots.session.put(KEYS.belief("b2"), belief("run-1", 51, 6))
        wait_for(lambda: fleet.rejected("stale_run") == stale + 1, 20, "a stale_run refusal")
        # ... and so is one of run 2 played back (its seq is not above the last).
        robots.session.put(KEYS.belief("b2"), belief("run-2", 0, 0))
        wait_for(lambda: fleet.rejected("out_of_order") == out_of_order + 1, 20, "out_of_order")
        assert belief_seq(api, "b2") == 0


# --- the robot's side: a real voa robot refuses replayed assists ------------------------------


@pytest.mark.process
def test_a_robot_acts_on_an_assist_once_and_only_from_the_coordinator(
    fleet: SecureFleet, tmp_path: Path
) -> None:
    log = tmp_path / "robot.log"
    beliefs: list[Any] = []
    args = ("robot", "--robots", "1", "--time-scale", "4", "--identity", "sim")
    args += ("--connect", fleet.endpoint, "--fleet", FLEET, "--security", str(fleet.folder))
    with voa(*args, log=log) as proc, fleet.session("observer") as watcher:
        watcher.subscribe(
            KEYS.belief("r1"), lambda s: beliefs.append(decode(s.payload.to_bytes(), BeliefMsg))
        )
        wait_for(lambda: len(beliefs) > 2, 60, "r1's beliefs")
        [reply] = list(watcher.session.get(KEYS.plan("r1"), timeout=5))
        plan = decode(reply.ok.payload.to_bytes(), PlanMsg)
        # The coordinator has them too (the robot's declared publishers reach it).
        wait_for(lambda: (belief_seq(fleet.api, "r1") or 0) > 0, 30, "r1 at the coordinator")
        run = beliefs[-1].run_id
        assert run is not None and run.startswith("run-")

        def assist(decision: str, step: int, **over: Any) -> AssistMsg:
            doc = {"robot_id": "r1", "decision_id": decision, "kind": "relocation"}
            doc |= {"step": step, "plan_id": plan.plan_id, "run_id": run} | over
            return AssistMsg(**doc)

        def send(bus: Bus, msg: AssistMsg) -> None:
            bus.session.put(KEYS.assist("r1"), encode(msg), encoding=encoding_of(msg))

        def logged(text: str) -> bool:
            return text in log.read_text()

        l = beliefs[-1].step + 12  # 3 s ahead at 4 steps a second
        with fleet.session("coordinator") as coordinator:
            # Anyone else's assist never reaches the robot: not the observer's, not a robot
            # process's (the router drops both).
            with fleet.session("observer") as observer, fleet.session("robots-sim") as me:
                send(observer, assist("d-observer", l))
                send(me, assist("d-self", l))
            send(coordinator, assist("d-old-run", l, run_id="run-000000000000"))
            wait_for(lambda: logged("d-old-run relocation"), 20, "the other run's assist")
            send(coordinator, assist("d-1", l))
            wait_for(lambda: logged("d-1 relocation at step"), 20, "d-1")
            send(coordinator, assist("d-1", l))  # the dispatcher's repeat: changes nothing
            send(coordinator, assist("d-1", l + 1))  # the same decision, another step
            wait_for(lambda: logged("1 replayed so far"), 20, "the changed d-1 refused")
            wait_for(lambda: any(b.step >= l for b in beliefs), 30, f"r1 at step {l}")
            send(coordinator, assist("d-1", l))  # played back after it was acted on
            wait_for(lambda: logged("2 replayed so far"), 20, "the replayed d-1 refused")
            send(coordinator, assist("d-2", beliefs[-1].step - 1))  # a step behind the robot
            wait_for(lambda: logged("refused: passed"), 20, "the passed step refused")
        at_l = [b for b in beliefs if b.step == l]
        assert at_l and at_l[0].cov == ((0.0, 0.0), (0.0, 0.0))  # relocated once, at l
        proc.terminate()
        proc.wait(timeout=20)
    text = log.read_text()
    assert "d-observer" not in text and "d-self" not in text
    assert "refused: wrong_run" in text
    assert "assists: accepted 1, passed 1, pending 1, replayed 2, wrong_run 1" in text, text


@pytest.mark.process
def test_load_bench_runs_its_fleet_over_mtls() -> None:
    """``voa load-bench --secure``: router and coordinator secured, the bench's robots one robot
    process, its baseline's subscriber the observer; nothing lost, nothing refused."""
    argv = ["load-bench", "--robots", "10", "--duration", "3", "--rest-rps", "50"]
    done = subprocess.run(
        [*VOA, *argv, "--rest-seconds", "1", "--probes", "2", "--json", "--secure"],
        cwd=ROOT,
        env=clean_env(),
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    doc = json.loads(done.stdout)
    assert "bus over mTLS with access control" in doc["setting"]
    assert doc["sent"] == 30 and doc["lost"] == 0 and doc["accounted"] == 30
    assert doc["rejected"] == {}
    assert 0 < doc["baseline_bus_p99_ms"] < 5000  # the observer heard the bench's pings


# --- replays, unit ----------------------------------------------------------------------------


def _belief(seq: int, run: str | None, plan_id: str = "p1", step: int = 0) -> bytes:
    doc = json.loads(belief_bytes("r1", seq, step, plan_id))
    return json.dumps(doc | ({"run_id": run} if run else {})).encode()


def test_fleet_state_refuses_beliefs_replayed_from_another_run_or_plan() -> None:
    keys = Keys("f")
    f = FleetState(keys)
    key = keys.belief("r1")
    assert f.ingest("plan", keys.plan("r1"), plan_bytes("r1"), 0.0).accepted
    assert f.ingest("belief", key, _belief(5, "A"), 1.0).accepted
    assert f.ingest("belief", key, _belief(5, "A"), 1.1).reason == "out_of_order"
    assert f.ingest("belief", key, _belief(3, "A"), 1.2).reason == "out_of_order"
    assert f.ingest("belief", key, _belief(6, "A", plan_id="p0"), 1.3).reason == "plan_mismatch"
    # Offline and back: the run's last seq is kept (a restart would come with a new run).
    f.set_online("r1", False, 2.0)
    f.set_online("r1", True, 2.5)
    assert f.ingest("belief", key, _belief(0, "A"), 3.0).reason == "out_of_order"
    assert f.ingest("belief", key, _belief(0, "B"), 3.1).accepted  # the restarted process
    assert f.ingest("belief", key, _belief(9, "A"), 3.2).reason == "stale_run"
    assert f.ingest("belief", key, _belief(1, "B"), 3.3).accepted
    view = f.robot("r1")
    assert view is not None and view.belief is not None and view.belief.run_id == "B"
    assert f.rejected[("belief", "stale_run")] == 1
    assert f.rejected[("belief", "out_of_order")] == 3


def test_sim_robot_acts_on_a_decision_once() -> None:
    cmap = CostMap(np.zeros((20, 20)))
    plan = Plan.from_waypoints([(1.0, 1.0), (15.0, 1.0)], 1.0)
    robot = SimRobot("r1", plan, MotionNoise.isotropic(0.1), cmap, plan_id="p1")
    ok = robot.request_assist("relocation", 3, "r1", "p1", "d-1")
    assert ok.accepted and ok.reason == "accepted"
    assert robot.request_assist("relocation", 3, "r1", "p1", "d-1").reason == "pending"
    assert robot.request_assist("relocation", 4, "r1", "p1", "d-1").reason == "replayed"
    assert robot.request_assist("relocation", 4, "r1", "p0", "d-9").reason == "wrong_plan"
    while robot.step < 3:
        robot.advance()
    assert robot.pending is None and robot.belief().cov.sum() == 0  # relocated at step 3
    assert robot.request_assist("relocation", 6, "r1", "p1", "d-1").reason == "replayed"
    assert robot.request_assist("relocation", 3, "r1", "p1", "d-2").reason == "passed"
    # A replaced decision is done with too.
    assert robot.request_assist("relocation", 8, "r1", "p1", "d-3").accepted
    assert robot.request_assist("relocation", 9, "r1", "p1", "d-4").accepted
    assert robot.request_assist("relocation", 8, "r1", "p1", "d-3").reason == "replayed"
    assert robot.pending == ("relocation", 9)


# --- docker-compose.secure.yml (static: no container engine runs here) ------------------------


def compose_merge(base: Any, over: Any, key: str = "") -> Any:
    """What ``docker compose -f base -f over`` makes of two files, for what they use: mappings
    merged key by key, ``secrets`` and ``ports`` lists joined, other lists and values replaced."""
    if isinstance(base, dict) and isinstance(over, dict):
        out = dict(base)
        for k, v in over.items():
            out[k] = compose_merge(out[k], v, k) if k in out else v
        return out
    if key in ("secrets", "ports") and isinstance(base, list) and isinstance(over, list):
        return base + [v for v in over if v not in base]
    return over


def secure_compose() -> dict[str, Any]:
    import yaml

    base = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    over = yaml.safe_load((ROOT / "docker-compose.secure.yml").read_text())
    return dict(compose_merge(base, over))


def mounted(service: dict[str, Any]) -> set[str]:
    """The file names a service finds in /run/secrets."""
    return {m if isinstance(m, str) else m.get("target", m["source"]) for m in service["secrets"]}


def test_the_secure_compose_variant_gives_each_service_its_own_files_only(
    tmp_path: Path,
) -> None:
    from test_deployment import known_variables

    from coordinator.cli.main import build_parser

    doc = secure_compose()
    services = doc["services"]
    known = known_variables()
    # The README's command, as the compose file's header gives it.
    folder = tmp_path / "zenoh"
    init_directory(
        folder,
        [sec.RobotProcess.parse("sim=r1,r2,r3")],
        hosts=["zenoh", "localhost"],
        keys=Keys("voa/default"),
        days=30,
        router_dir="/run/secrets",
        force=False,
    )
    header = (ROOT / "docker-compose.secure.yml").read_text()
    assert "voa security init secrets/zenoh --robot-process sim=r1,r2,r3" in header
    assert "--router-host zenoh --router-host localhost --router-dir /run/secrets" in header
    need = {
        "zenoh": {p.name for p in sec.required_files(folder, sec.ROUTER)},
        "coordinator": {p.name for p in sec.required_files(folder, sec.COORDINATOR)}
        | {sec.MAVLINK_KEY, "voa_tokens"},
        "robots": {p.name for p in sec.required_files(folder, "robots-sim")}
        | {"observer.crt", "observer.key"},  # its health probe is the observer
        "drone": {sec.MAVLINK_KEY},
        "drone2": {sec.MAVLINK_KEY},  # every drone signs with the coordinator's passphrase
    }
    for name, files in need.items():
        assert mounted(services[name]) == files, name
    for secret in doc["secrets"].values():
        source = secret["file"]
        if source != "./secrets/tokens.txt":
            assert source.startswith("./secrets/zenoh/"), source
            assert (folder / source.rsplit("/", 1)[1]).is_file(), f"init writes no {source}"
    assert not any("ca.key" in s["file"] for s in doc["secrets"].values())
    # The router's configuration points at the files where they are mounted, listens on TLS
    # and holds the robots the robots service runs; clients dial a name in its certificate.
    router = json5.loads((folder / "router.json5").read_text())
    tls = router["transport"]["link"]["tls"]
    for key in ("root_ca_certificate", "listen_certificate", "listen_private_key"):
        assert tls[key].startswith("/run/secrets/")
        assert tls[key].rsplit("/", 1)[1] in mounted(services["zenoh"])
    assert router["listen"]["endpoints"] == ["tls/0.0.0.0:7447"]
    assert services["zenoh"]["command"][:2] == ["-c", "/run/secrets/router.json5"]
    assert "127.0.0.1:" in services["zenoh"]["command"][-1]  # REST on the loopback only
    acl = json5.dumps(router["access_control"])
    for rid in ("r1", "r2", "r3"):
        assert f"voa/default/robots/{rid}/belief" in acl
    assert "--robots" in services["robots"]["command"] and "3" in services["robots"]["command"]
    names = alternative_names((folder / "router.crt").read_bytes())
    for name, service in services.items():
        if service.get("image") != "voa-fleet" or "entrypoint" in service:
            continue  # the Dask profile's services run `dask`, off the bus
        env = service["environment"]
        for var in env:
            assert var in known, f"{name} sets {var}, which no module reads"
        for argv in (service["command"], service["healthcheck"]["test"][2:]):
            build_parser(argv).parse_args(argv)
        if name in ("drone", "drone2"):
            assert env["VOA_DRONE_SECURITY"] == "/run/secrets"
            continue
        assert env["VOA_SECURITY"] == "/run/secrets"
        assert env["VOA_CONNECT"].startswith("tls/")
        assert env["VOA_CONNECT"].split("/")[1].rsplit(":", 1)[0] in names
    assert services["robots"]["environment"]["VOA_IDENTITY"] == "sim"
