"""``robots/wire/config.py``: one settings class gives a process its options and its variables;
the command line wins over the environment, which wins over the defaults; lists are
comma-separated or repeated; ``--help`` names each variable and default; a bad value is one
line naming its source, exit 2."""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path
from typing import Annotated, Literal

import pytest
from pydantic import Field
from pydantic_settings import SettingsConfigDict

from coordinator.cli.main import build_parser
from coordinator.settings import CoordinatorSettings
from drone.vehicle.sim import Settings as DroneSettings
from robots.sim.process import RobotSettings
from robots.wire.bus import BusOptions, RouterOptions
from robots.wire.config import (
    ConfigError,
    FleetSettings,
    Metavar,
    add_options,
    env_names,
    load,
    split_commas,
)

ROOT = Path(__file__).resolve().parents[1]


class Example(FleetSettings):
    model_config = SettingsConfigDict(env_prefix="VOA_EX_")

    api_port: Annotated[int, Field(ge=0, le=65535), Metavar("PORT")] = Field(
        8080, description="REST port"
    )
    rate: float = Field(0.5, description="how often, 100% = once a second")
    names: list[str] = Field(default_factory=lambda: ["a", "b"], description="some names")
    kinds: list[Literal["x", "y"]] = Field(default_factory=lambda: ["x"], description="kinds")
    point: tuple[float, float] = Field((0.0, 1.5), description="a point")
    mode: Literal["fast", "slow"] = Field("slow", description="a mode")
    label: str | None = Field(None, description="a label")


pytestmark = pytest.mark.usefixtures("no_voa_environment")  # tests/conftest.py


def parse(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_options(parser, Example)
    return parser.parse_args(list(argv))


def test_command_line_over_environment_over_defaults(monkeypatch: pytest.MonkeyPatch) -> None:
    assert load(Example, parse()) == Example()
    assert load(Example, parse()).api_port == 8080 and Example().label is None
    monkeypatch.setenv("VOA_EX_API_PORT", "9000")
    monkeypatch.setenv("VOA_EX_RATE", "2.5")
    monkeypatch.setenv("VOA_EX_LABEL", "")  # empty: unset
    env = load(Example, parse())
    assert (env.api_port, env.rate, env.label) == (9000, 2.5, None)
    cli = load(Example, parse("--api-port", "9100", "--label", "L"))
    assert (cli.api_port, cli.rate, cli.label) == (9100, 2.5, "L")  # rate still from the env


def test_lists_are_comma_separated_or_repeated(monkeypatch: pytest.MonkeyPatch) -> None:
    assert split_commas(" a, b,,c ") == ["a", "b", "c"]
    monkeypatch.setenv("VOA_EX_NAMES", "p, q")
    monkeypatch.setenv("VOA_EX_POINT", "-1.5, 2")
    env = load(Example, parse())
    assert env.names == ["p", "q"] and env.point == (-1.5, 2.0)
    cli = load(Example, parse("--names", "r,s", "--names", "t", "--point", "3,4"))
    assert cli.names == ["r", "s", "t"] and cli.point == (3.0, 4.0)  # replaces the variable
    assert load(Example, parse("--point", "1,2", "--point", "5,6")).point == (5.0, 6.0)
    assert load(Example, parse("--kinds", "y,x,y")).kinds == ["y", "x", "y"]


def test_help_shows_description_variable_and_default(capsys: pytest.CaptureFixture[str]) -> None:
    parser = argparse.ArgumentParser(prog="ex")
    add_options(parser, Example)
    parser.print_help()
    # argparse wraps long lines; the words are what matters.
    text = " ".join(capsys.readouterr().out.split())
    assert "--api-port PORT REST port (env VOA_EX_API_PORT; default 8080)" in text
    assert "100% = once a second (env VOA_EX_RATE; default 0.5)" in text
    assert "(comma-separated or repeated; env VOA_EX_NAMES; default a,b)" in text
    assert "--point POINT a point (env VOA_EX_POINT; default 0,1.5)" in text
    assert "--mode {fast,slow} a mode (env VOA_EX_MODE; default slow)" in text
    assert "(env VOA_EX_LABEL; default: not set)" in text


def test_bad_values_are_one_line_naming_their_source(monkeypatch: pytest.MonkeyPatch) -> None:
    with pytest.raises(ConfigError, match=r"^--api-port 'x': Input should be a valid integer"):
        load(Example, parse("--api-port", "x"))
    monkeypatch.setenv("VOA_EX_API_PORT", "70000")
    with pytest.raises(ConfigError, match=r"^VOA_EX_API_PORT='70000': Input should be less"):
        load(Example, parse())
    with pytest.raises(ConfigError, match=r"^--point '1': wants 2 comma-separated values$"):
        load(Example, parse("--api-port", "1", "--point", "1"))
    with pytest.raises(ConfigError, match=r"^--kinds 'x,z': item 2: Input should be 'x' or 'y'"):
        load(Example, parse("--api-port", "1", "--kinds", "x,z"))
    with pytest.raises(ConfigError) as both:
        load(Example, parse("--mode", "quick"))
    message = str(both.value)
    assert "VOA_EX_API_PORT='70000'" in message and "--mode 'quick'" in message
    assert "\n" not in message


def test_ignored_variables_take_their_defaults(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("VOA_EX_LABEL", "from env")
    assert load(Example, parse(), ignore_env=["label"]).label is None
    assert load(Example, parse("--label", "cli"), ignore_env=["label"]).label == "cli"


def test_every_process_keeps_its_variable_names() -> None:
    """The names docs/protocol.md, docker-compose.yml and the modules' docstrings use."""
    assert env_names(BusOptions) == {
        "connect": "VOA_CONNECT", "fleet": "VOA_FLEET", "security": "VOA_SECURITY",
        "zenoh_config": "VOA_ZENOH_CONFIG",
    }  # fmt: skip
    assert env_names(RouterOptions)["listen"] == "VOA_LISTEN"
    assert set(env_names(RobotSettings).values()) == {
        "VOA_CONNECT", "VOA_FLEET", "VOA_SECURITY", "VOA_ZENOH_CONFIG", "VOA_ROBOTS",
        "VOA_SCENARIO", "VOA_MAP", "VOA_SEED", "VOA_TIME_SCALE", "VOA_BELIEF_RATE",
        "VOA_IDENTITY", "VOA_LANDMARKS",
    }  # fmt: skip
    assert set(env_names(DroneSettings).values()) == {
        "VOA_DRONE_MAVLINK", "VOA_DRONE_TIME_SCALE", "VOA_DRONE_HOME",
        "VOA_DRONE_BATTERY_CAPACITY_S", "VOA_DRONE_SYSID", "VOA_DRONE_PREARM_FAIL",
        "VOA_DRONE_SIGNING_KEY", "VOA_DRONE_SECURITY", "VOA_DRONE_CHARGE_RATE",
    }  # fmt: skip
    names = env_names(CoordinatorSettings)
    assert names["api_port"] == "VOA_API_PORT" and names["helper_home"] == "VOA_HELPER_HOME"
    assert names["mavlink"] == "VOA_MAVLINK" and names["flight_assists"] == "VOA_FLIGHT_ASSISTS"
    assert names["helper_charge_rate"] == "VOA_HELPER_CHARGE_RATE"


@pytest.mark.parametrize(
    ("command", "settings"),
    [
        ("coordinator", CoordinatorSettings),
        ("robot", RobotSettings),
        ("drone-sim", DroneSettings),
        ("router", RouterOptions),
    ],
)
def test_every_field_is_an_option_of_its_process(
    command: str, settings: type[FleetSettings]
) -> None:
    """No hand-written mirror to fall behind: each process takes an option per field, and
    the defaults of a bare command line are the class's own."""
    words = [command]
    args = build_parser(words).parse_args(words)
    assert set(settings.model_fields) <= set(vars(args))
    assert load(settings, args) == settings()


def test_router_options_listen_where_clients_connect(monkeypatch: pytest.MonkeyPatch) -> None:
    router = load(RouterOptions, argparse.Namespace()).bus()
    assert router.mode == "router" and router.connect == ()
    assert router.listen == ("tcp/127.0.0.1:7447",)
    monkeypatch.setenv("VOA_LISTEN", "tcp/[::]:9, tcp/127.0.0.1:8")
    assert load(RouterOptions, argparse.Namespace()).listen == ["tcp/[::]:9", "tcp/127.0.0.1:8"]
    client = load(BusOptions, argparse.Namespace()).bus(lease_ms=2000)
    assert client.connect == ("tcp/127.0.0.1:7447",) and client.lease_ms == 2000


@pytest.mark.parametrize(
    ("args", "env", "expected"),
    [
        (["robot", "--robots", "0"], {}, "voa: error: --robots '0': Input should be greater"),
        (["robot"], {"VOA_TIME_SCALE": "fast"}, "voa: error: VOA_TIME_SCALE='fast': "),
        (["drone-sim", "--home", "1,2"], {}, "voa: error: --home '1,2': wants 3 comma-sep"),
        (["drone-sim"], {"VOA_DRONE_SYSID": "300"}, "voa: error: VOA_DRONE_SYSID='300': "),
        (["router", "--fleet", "a/*"], {}, "voa: error: --fleet 'a/*': bad fleet prefix"),
        (["healthcheck", "--alive", "x"], {"VOA_FLEET": "a/*"}, "voa: error: VOA_FLEET='a/*'"),
    ],
)
def test_processes_refuse_bad_settings_in_one_line_with_exit_2(
    args: list[str], env: dict[str, str], expected: str
) -> None:
    clean = {k: v for k, v in os.environ.items() if not k.startswith("VOA_")} | env
    done = subprocess.run(
        [sys.executable, "-m", "coordinator.cli.main", *args],
        cwd=ROOT,
        env=clean,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 2, (args, done.stderr)
    assert done.stderr.startswith(expected) and done.stderr.count("\n") == 1, done.stderr
