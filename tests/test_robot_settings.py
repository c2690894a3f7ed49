"""``voa robot`` reads its options from the environment too; the command line wins."""

from __future__ import annotations

import argparse

import pytest

from robots.sim.process import add_arguments, resolve_environment


def parse(*argv: str, env: dict[str, str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(list(argv))
    resolve_environment(args, env or {})
    return args


def test_defaults() -> None:
    args = parse()
    assert (args.robots, args.scenario, args.seed, args.time_scale, args.belief_rate) == (
        None,
        None,
        0,
        1.0,
        5.0,
    )


def test_environment_fills_what_the_command_line_leaves() -> None:
    env = {"VOA_ROBOTS": "4", "VOA_SEED": "7", "VOA_TIME_SCALE": "20", "VOA_MAP": "paper:3"}
    args = parse("--seed", "2", env=env)
    assert (args.robots, args.seed, args.time_scale, args.map) == (4, 2, 20.0, "paper:3")


def test_command_line_choice_of_robots_shadows_the_environment() -> None:
    args = parse("--scenario", "s.yaml", env={"VOA_ROBOTS": "4"})
    assert args.robots is None and args.scenario == "s.yaml"


def test_bad_values_name_the_variable() -> None:
    with pytest.raises(ValueError, match="VOA_TIME_SCALE='fast'"):
        parse(env={"VOA_TIME_SCALE": "fast"})
    with pytest.raises(ValueError, match="not both"):
        parse(env={"VOA_ROBOTS": "2", "VOA_SCENARIO": "s.yaml"})
