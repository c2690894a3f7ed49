"""docker-compose.yml and the Dockerfile stay true to the code: every service runs a real
``voa`` sub-command whose options parse, every variable it sets is one the code reads, and
the health probes it relies on work against live processes."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import yaml
from processes import program

from coordinator.cli.launcher import Launcher, free_port, wait_for_port, wait_until
from coordinator.cli.main import COMMANDS, build_parser
from coordinator.service.tokens import parse_tokens_file
from robots.wire.config import FleetSettings, env_names

ROOT = Path(__file__).resolve().parents[1]
VOA = [sys.executable, "-m", "coordinator.cli.main"]


def compose() -> dict[str, Any]:
    return yaml.safe_load((ROOT / "docker-compose.yml").read_text())


def voa_services() -> dict[str, dict[str, Any]]:
    """The services that run a ``voa`` sub-command (the Dask profile's run ``dask``)."""
    return {
        n: s
        for n, s in compose()["services"].items()
        if s.get("image") == "voa-fleet" and "entrypoint" not in s
    }


def known_variables() -> set[str]:
    """Every VOA_* variable some process reads: its settings class's fields (each process
    loads its settings through robots/wire/config.py), and any name a module spells out."""
    for command in COMMANDS:
        command.load()  # imports the command's module, and with it its settings class
    names: set[str] = set()
    classes: list[type[FleetSettings]] = [FleetSettings]
    while classes:
        cls = classes.pop()
        names |= set(env_names(cls).values())
        classes.extend(cls.__subclasses__())
    for path in [
        *ROOT.glob("robots/**/*.py"),
        *ROOT.glob("drone/**/*.py"),
        *ROOT.glob("coordinator/**/*.py"),
    ]:
        names |= set(re.findall(r'"(VOA_[A-Z0-9_]+)"', path.read_text()))
    return names


def test_services_and_policies() -> None:
    doc = compose()
    assert {"zenoh", "coordinator", "robots", "drone", "drone2"} <= set(doc["services"])
    assert doc["services"]["zenoh"]["image"].startswith("eclipse/zenoh")
    for name, service in doc["services"].items():
        assert service.get("restart") == "unless-stopped", name
        assert "healthcheck" in service, name
        for port in service.get("ports", []):
            assert port.startswith("127.0.0.1:"), f"{name} publishes {port} beyond loopback"
    assert "voa-data" in doc["volumes"]
    assert any(v.startswith("voa-data:") for v in doc["services"]["coordinator"]["volumes"])


@pytest.mark.parametrize("name", ["coordinator", "robots", "drone", "drone2"])
def test_commands_exist_and_parse(name: str) -> None:
    service = voa_services()[name]
    commands = {c.name for c in COMMANDS}
    for argv in (service["command"], service["healthcheck"]["test"][2:]):
        assert argv[0] in commands
        build_parser(argv).parse_args(argv)  # exits (fails the test) on an unknown option
    assert service["healthcheck"]["test"][:2] == ["CMD", "voa"]


def test_every_variable_is_read_by_the_code() -> None:
    known = known_variables()
    for name, service in voa_services().items():
        for var in service["environment"]:
            assert var in known, f"{name} sets {var}, which no module reads"


@pytest.mark.usefixtures("no_voa_environment")
def test_two_drones_each_with_its_own_id_home_and_probe_and_the_coordinator_flies_both(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """``drone`` and ``drone2``, their settings read from their environment as in their
    containers: the second has system id 2, a home at another point of the coordinator's map
    (where ``voa demo`` puts its second drone, to the centimetre of the file's seven decimals)
    and its own heartbeat port for its probe; the coordinator dials both, ``drone`` first
    (d1), and waits for both to start."""
    from coordinator.cli.demo import home_points, map_origin
    from drone.client.mapframe import MapFrame
    from drone.frames import Geodetic, geodetic_to_ned
    from drone.vehicle.sim import Settings
    from robots.model.mapfiles import load_map
    from robots.wire.config import load

    services = voa_services()
    coordinator = services["coordinator"]
    assert coordinator["environment"]["VOA_MAVLINK"] == "tcp:drone:5760,tcp:drone2:5760"
    assert {"drone", "drone2"} <= set(coordinator["depends_on"])
    drones: dict[str, Settings] = {}
    for name in ("drone", "drone2"):
        with monkeypatch.context() as env:
            for var, value in services[name]["environment"].items():
                env.setenv(var, str(value))
            drones[name] = load(Settings, build_parser(["drone-sim"]).parse_args(["drone-sim"]))
        assert "tcpin:0.0.0.0:5760" in drones[name].mavlink, name
        heartbeats = [u for u in drones[name].mavlink if u.startswith("udpout:127.0.0.1:")]
        probe_url = services[name]["healthcheck"]["test"][-1]
        assert [probe_url] == [u.replace("udpout:", "udpin:") for u in heartbeats], name
    assert (drones["drone"].sysid, drones["drone2"].sysid) == (1, 2)
    probes = {services[name]["healthcheck"]["test"][-1] for name in drones}
    assert len(probes) == 2  # each drone heartbeats to its own port
    origin = map_origin()
    assert Geodetic(*drones["drone"].home) == origin  # drone-sim's default: map point (0, 0)
    frame = MapFrame(origin)
    second = frame.from_local_ned(*geodetic_to_ned(Geodetic(*drones["drone2"].home), origin))
    cmap = load_map(coordinator["environment"]["VOA_MAP"])
    assert second[0] == pytest.approx(home_points(cmap, 2)[1][0], abs=0.01)
    assert second[1] == pytest.approx(home_points(cmap, 2)[1][1], abs=0.01)
    assert second[2] == pytest.approx(0.0)


def test_the_coordinator_takes_its_tokens_from_a_secret_file() -> None:
    """The API tokens come from a compose secret the coordinator reads as its tokens file;
    the file is kept out of git and the image, and the example beside it is a valid tokens
    file (comments only: no token anyone could copy)."""
    doc = compose()
    coordinator = doc["services"]["coordinator"]
    assert coordinator["secrets"] == ["voa_tokens"]
    assert coordinator["environment"]["VOA_TOKENS_FILE"] == "/run/secrets/voa_tokens"
    assert "VOA_PUBLIC_READ" not in coordinator["environment"]  # reads need a token too
    source = doc["secrets"]["voa_tokens"]["file"]
    assert source == "./secrets/tokens.txt"
    ignored = (ROOT / ".gitignore").read_text().splitlines()
    assert "/secrets/*" in ignored and "!/secrets/tokens.example" in ignored
    assert "secrets" in (ROOT / ".dockerignore").read_text().splitlines()
    example = (ROOT / "secrets" / "tokens.example").read_text()
    assert parse_tokens_file(example) == []
    # Every service's probe is open to it without a token: the coordinator's is /health.
    assert coordinator["healthcheck"]["test"][-1].endswith("/health")
    # Its placeholder lines, filled in as it says, make a file the coordinator takes.
    placeholder = "# operator:<64 hex digits from openssl rand -hex 32>"
    filled = example.replace(placeholder, "operator:" + "a1" * 32)
    line = example.splitlines().index(placeholder) + 1
    assert [(t.role, t.line) for t in parse_tokens_file(filled)] == [("operator", line)]


def test_dockerfile_installs_the_project() -> None:
    text = (ROOT / "Dockerfile").read_text()
    for package in ("coordinator", "robots", "drone"):  # the maps are package data of robots
        assert f"COPY {package} {package}" in text
    assert "pip install" in text and 'ENTRYPOINT ["voa"]' in text


def probe(*args: str) -> int:
    return subprocess.run([*VOA, "healthcheck", *args], capture_output=True, timeout=60).returncode


def test_health_probes_against_live_processes() -> None:
    router_port, udp_port, api_port = free_port(), free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{router_port}"
    with Launcher(echo=None) as fleet:
        fleet.start("router", "router", "--listen", endpoint)
        assert wait_for_port(router_port, 15)
        assert probe("--alive", "robots/*", "--connect", endpoint, "--timeout", "1") == 1
        fleet.start("robots", "robot", "--robots", "1", "--time-scale", "1", "--connect", endpoint)
        fleet.start("drone", "drone-sim", "--mavlink", f"udpout:127.0.0.1:{udp_port}")
        # Docker retries a failing probe; so does the test, while the robots start.
        assert wait_until(
            lambda: probe("--alive", "robots/*", "--connect", endpoint, "--timeout", "2") == 0, 30
        )
        assert probe("--mavlink", f"udpin:127.0.0.1:{udp_port}", "--timeout", "5") == 0
        assert probe("--http", f"http://127.0.0.1:{api_port}/health", "--timeout", "1") == 1


def test_the_commented_landmarks_example_uncommented_is_a_working_configuration() -> None:
    """docker-compose.yml's landmarks example (commented out): uncommented, it is valid
    compose YAML in which the coordinator and the robots read the same file, mounted where
    ``VOA_LANDMARKS`` says, and every variable it sets is one the code reads."""
    lines = (ROOT / "docker-compose.yml").read_text().splitlines()
    example = re.compile(
        r"^(\s*)# (\s*(?:- \./landmarks|VOA_|environment:|volumes:|<<: \*voa-env).*)$"
    )
    uncommented = [m.group(1) + m.group(2) if (m := example.match(ln)) else ln for ln in lines]
    assert uncommented != lines, "no commented landmarks example in docker-compose.yml"
    doc = yaml.safe_load("\n".join(uncommented))
    known = known_variables()
    for name in ("coordinator", "robots"):
        service = doc["services"][name]
        env = service["environment"]
        path = env["VOA_LANDMARKS"]
        assert f"./landmarks.yaml:{path}:ro" in service["volumes"], name
        assert env["VOA_CONNECT"] == "tcp/zenoh:7447", name  # the shared environment kept
        assert set(env) <= known, name
    coordinator = doc["services"]["coordinator"]
    assert "voa-data:/data" in coordinator["volumes"]
    assert tuple(float(v) for v in coordinator["environment"]["VOA_FIX_COV"].split(",")) == (
        0.01,
        0.0,
        0.01,
    )


def test_the_mesh_profile_adds_a_router_peered_with_the_first() -> None:
    services = compose()["services"]
    second = services["zenoh2"]
    assert second["profiles"] == ["mesh"] and second["image"] == services["zenoh"]["image"]
    command = second["command"]
    assert command[command.index("-e") + 1] == "tcp/zenoh:7447"
    assert "ports" not in second  # reached on compose's network, as the first is by services


def test_the_standby_override_puts_both_coordinators_on_one_postgresql_store() -> None:
    """docker-compose.standby.yml: a PostgreSQL service, the coordinator moved onto it and a
    second one beside it — real commands and options, variables the code reads, its own
    advertised URL and loopback port."""
    over = yaml.safe_load((ROOT / "docker-compose.standby.yml").read_text())["services"]
    base = compose()["services"]
    assert over["postgres"]["image"].startswith("postgres:") and "healthcheck" in over["postgres"]
    standby = over["coordinator-standby"]
    env = standby["environment"]
    assert env["VOA_DB"] == over["coordinator"]["environment"]["VOA_DB"]
    assert env["VOA_DB"].startswith("postgresql://")
    assert env["VOA_ADVERTISE_URL"] != over["coordinator"]["environment"]["VOA_ADVERTISE_URL"]
    assert env["VOA_MAVLINK"] == base["coordinator"]["environment"]["VOA_MAVLINK"]
    known = known_variables()
    for service in (standby, over["coordinator"]):
        assert set(service["environment"]) <= known
    for argv in (standby["command"], standby["healthcheck"]["test"][2:]):
        build_parser(argv).parse_args(argv)
    assert all(p.startswith("127.0.0.1:") for p in standby["ports"])
    assert standby["restart"] == "unless-stopped"


def test_the_dask_profile_runs_a_cluster_from_the_image_and_the_override_points_at_it() -> None:
    """The profile ``dask``: a scheduler and two single-threaded workers from the
    coordinator's image, dialling the scheduler's port; docker-compose.dask.yml gives the
    coordinator that scheduler and waits for it; without both the fleet is unchanged."""
    doc = compose()
    services = doc["services"]
    dask = {n: s for n, s in services.items() if "dask" in s.get("profiles", [])}
    assert set(dask) == {"dask-scheduler", "dask-worker"}
    optional = {"dask", "mesh"}  # the profiles; without them the fleet is unchanged
    assert all(set(s.get("profiles", [])) <= optional for s in services.values())
    assert all(not s.get("profiles") for n, s in services.items() if n not in {*dask, "zenoh2"})
    for service in dask.values():
        assert service["image"] == services["coordinator"]["image"] == "voa-fleet"
        assert service["build"] == "." and service["entrypoint"] == ["dask"]
    scheduler, worker = dask["dask-scheduler"]["command"], dask["dask-worker"]["command"]
    assert scheduler[:3] == ["scheduler", "--port", "8786"]
    assert worker[:2] == ["worker", "tcp://dask-scheduler:8786"]
    assert worker[worker.index("--nthreads") + 1] == "1"
    assert dask["dask-worker"]["deploy"]["replicas"] == 2
    for service in dask.values():  # each probe asks the process's own HTTP server
        command = service["command"]
        http = command[command.index("--dashboard-address") + 1]
        assert service["healthcheck"]["test"][-1] == f"http://{http}/health"
    assert "VOA_DASK_SCHEDULER" not in services["coordinator"]["environment"]
    over = yaml.safe_load((ROOT / "docker-compose.dask.yml").read_text())
    assert set(over["services"]) == {"coordinator"}
    coordinator = over["services"]["coordinator"]
    assert coordinator["environment"] == {"VOA_DASK_SCHEDULER": worker[1]}
    assert "VOA_DASK_SCHEDULER" in known_variables()
    assert coordinator["depends_on"]["dask-scheduler"]["condition"] == "service_healthy"
    assert "--profile dask" in (ROOT / "docker-compose.dask.yml").read_text()


def test_the_dask_services_commands_and_probes_work_against_live_processes(
    tmp_path: Path,
) -> None:
    """The profile's commands, run here as they are (on 127.0.0.1 and free ports instead of
    the containers' names and fixed ones), start a scheduler and a worker whose health
    probes answer where the services' probes ask."""
    services = compose()["services"]
    port, scheduler_http, worker_http = free_port(), free_port(), free_port()

    def local(argv: list[str], http: int) -> list[str]:
        at = argv.index("--dashboard-address") + 1
        argv = [*argv[:at], f"127.0.0.1:{http}", *argv[at + 1 :]]
        argv = [a.replace("dask-scheduler:8786", f"127.0.0.1:{port}") for a in argv]
        return [sys.executable, "-m", "dask", *argv]

    scheduler = local(services["dask-scheduler"]["command"], scheduler_http)
    scheduler[scheduler.index("--port") + 1] = str(port)
    worker = local(services["dask-worker"]["command"], worker_http)
    with program([*scheduler, "--host", "127.0.0.1"], tmp_path / "scheduler.log"):
        assert wait_for_port(port, 30)
        with program([*worker, "--host", "127.0.0.1"], tmp_path / "worker.log"):
            for name, http in (("dask-scheduler", scheduler_http), ("dask-worker", worker_http)):
                test = services[name]["healthcheck"]["test"]
                assert test[:4] == ["CMD", "voa", "healthcheck", "--http"]
                url = f"http://127.0.0.1:{http}/health"
                assert wait_until(lambda url=url: probe("--http", url, "--timeout", "2") == 0, 30)
