"""``voa robot`` reads its options from the environment too; the command line wins."""

from __future__ import annotations

import argparse

import pytest

from robots.sim.process import RobotSettings, add_arguments, settings_from

pytestmark = pytest.mark.usefixtures("no_voa_environment")  # tests/conftest.py


def parse(*argv: str, env: dict[str, str] | None = None) -> RobotSettings:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(list(argv))
    with pytest.MonkeyPatch.context() as patch:
        for name, value in (env or {}).items():
            patch.setenv(name, value)
        return settings_from(args)


def test_defaults() -> None:
    s = parse()
    assert (s.robots, s.scenario, s.map, s.seed, s.time_scale, s.belief_rate) == (
        None,
        None,
        None,
        0,
        1.0,
        5.0,
    )
    assert (s.connect, s.fleet) == (["tcp/127.0.0.1:7447"], "voa/default")


def test_environment_fills_what_the_command_line_leaves() -> None:
    env = {"VOA_ROBOTS": "4", "VOA_SEED": "7", "VOA_TIME_SCALE": "20", "VOA_MAP": "paper:3"}
    s = parse("--seed", "2", env=env)
    assert (s.robots, s.seed, s.time_scale, s.map) == (4, 2, 20.0, "paper:3")
    s = parse("--connect", "tcp/127.0.0.1:1", env={"VOA_CONNECT": "tcp/a:1,tcp/b:2"})
    assert s.connect == ["tcp/127.0.0.1:1"]
    assert parse(env={"VOA_CONNECT": "tcp/a:1, tcp/b:2"}).connect == ["tcp/a:1", "tcp/b:2"]


def test_command_line_choice_of_robots_shadows_the_environment() -> None:
    s = parse("--scenario", "s.yaml", env={"VOA_ROBOTS": "4"})
    assert s.robots is None and s.scenario == "s.yaml"
    s = parse("--robots", "2", env={"VOA_SCENARIO": "s.yaml"})
    assert s.robots == 2 and s.scenario is None


def test_robots_and_scenario_exclude_each_other_on_the_command_line() -> None:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    with pytest.raises(SystemExit):
        parser.parse_args(["--robots", "2", "--scenario", "s.yaml"])


def test_bad_values_name_the_variable() -> None:
    with pytest.raises(ValueError, match="VOA_TIME_SCALE='fast'"):
        parse(env={"VOA_TIME_SCALE": "fast"})
    with pytest.raises(ValueError, match="not both"):
        parse(env={"VOA_ROBOTS": "2", "VOA_SCENARIO": "s.yaml"})
    with pytest.raises(ValueError, match="--belief-rate '0': Input should be greater than 0"):
        parse("--belief-rate", "0")
