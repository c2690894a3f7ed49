"""The ``voa`` command: one sub-command per job or process.

Each sub-command is registered below with its module and the names of its argument adder
and runner there; only the command being run is imported, and those modules keep heavy
imports inside the runner, so ``voa --help`` and the numeric commands start fast.
"""

from __future__ import annotations

import argparse
import importlib
import re
import sys
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class Command:
    """A sub-command: its module (imported only when the command runs) and the names of
    its argument adder and runner there."""

    name: str
    help: str
    module: str
    add: str = "add_arguments"
    run: str = "run"

    def load(
        self,
    ) -> tuple[Callable[[argparse.ArgumentParser], None], Callable[[argparse.Namespace], Any]]:
        module = importlib.import_module(self.module)
        return getattr(module, self.add), getattr(module, self.run)


#: Every sub-command, in the order ``voa --help`` lists them.
COMMANDS: list[Command] = [
    Command(
        "compute",
        "VOA for every candidate step of one path",
        "coordinator.cli.commands",
        "add_compute_arguments",
        "run_compute",
    ),
    Command(
        "aecd",
        "Monte Carlo AECD (the ground truth VOA must match)",
        "coordinator.cli.commands",
        "add_aecd_arguments",
        "run_aecd",
    ),
    Command(
        "map",
        "write a map (floorplan:SEED, paper:SEED, example:NAME, a file) for map_server",
        "coordinator.cli.commands",
        "add_map_arguments",
        "run_map",
    ),
    Command(
        "bench",
        "benchmark the engine against the direct-summation oracle",
        "coordinator.bench.voa_bench",
    ),
    Command(
        "reproduce",
        "the paper's evaluation, reproduced in one command",
        "coordinator.evaluation.reproduce",
    ),
    Command(
        "demo",
        "the whole fleet on loopback: router, robots, drone, coordinator",
        "coordinator.cli.demo",
    ),
    Command("token", "API tokens: create, list, revoke", "coordinator.cli.tokens"),
    Command(
        "security",
        "the bus's certificates and access control (and the drone link's key): init",
        "coordinator.cli.security",
    ),
    Command(
        "chaos",
        "the whole fleet under random process faults, its invariants checked",
        "coordinator.chaos.run",
    ),
    Command(
        "soak",
        "the demo fleet for an hour: memory and store growth measured",
        "coordinator.chaos.soak",
    ),
    Command(
        "healthcheck",
        "container health probes (HTTP, bus, MAVLink)",
        "coordinator.cli.healthcheck",
    ),
    Command("drone-sim", "the SITL-style MAVLink drone vehicle", "drone.vehicle.sim"),
    Command("drone-bench", "latency from decision to first COMMAND_ACK", "drone.bench"),
    Command(
        "load-bench",
        "fleet load: belief ingest, decision latency, REST latency",
        "coordinator.bench.load_bench",
    ),
    Command("fleet-bench", "planner vs greedy vs none, paired", "coordinator.bench.fleet_bench"),
    Command("router", "a Zenoh router for the fleet (routing only)", "robots.wire.router"),
    Command("robot", "simulated ground robots publishing their beliefs", "robots.sim.process"),
    Command(
        "ros2-adapter",
        "ROS 2 / Nav2 robots over rmw_zenoh in the fleet (plans, beliefs, initialpose)",
        "robots.ros2.adapter",
    ),
    Command("nav2-sim", "a simulated Nav2 robot speaking rmw_zenoh", "robots.ros2.nav2_sim"),
    Command(
        "coordinator",
        "the coordinator service: ingest, VOA, decisions, store, REST",
        "coordinator.api.process",
    ),
    Command(
        "record",
        "the fleet's bus to an MCAP file (Foxglove opens it)",
        "coordinator.cli.record",
        "add_record_arguments",
        "run_record",
    ),
    Command(
        "replay",
        "a recording's robots back onto the bus: plans, beliefs, truths, presence",
        "coordinator.cli.record",
        "add_replay_arguments",
        "run_replay",
    ),
]


#: A negative number or list of numbers ("-2", "-.5", "-2.0,0.55;2.0,0.55", "-1e-3,0").
_VALUE = re.compile(r"-\.?\d")


class _Parser(argparse.ArgumentParser):
    """Bad arguments exit 2 with a one-line reason (argparse's usage dump is noise in scripts)."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"voa: error: {message}\n")

    def _parse_optional(self, arg_string: str) -> Any:
        # argparse takes "-2.0,0.55;2.0,0.55" (a path: ROS maps mostly have negative origins)
        # for an option because it is not a plain number. No option of voa starts with a
        # digit or a dot, so a word that does after its minus sign is always a value.
        if _VALUE.match(arg_string):
            return None
        return super()._parse_optional(arg_string)


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """Every sub-command is listed, but only the one being run imports its module, so a
    command never pays for (or breaks on) another command's dependencies."""
    words = sys.argv[1:] if argv is None else argv
    chosen = next((w for w in words if not w.startswith("-")), None)
    parser = _Parser(prog="voa", description=(__doc__ or "").splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for command in COMMANDS:
        p = sub.add_parser(command.name, help=command.help, description=command.help)
        if command.name != chosen:
            continue
        add, run = command.load()
        add(p)
        p.set_defaults(_run=run)
    return parser


def main(argv: list[str] | None = None) -> int:
    # First thing: a child of `voa demo` (or of the tests' launcher) stops with it.
    from coordinator.cli.lifeline import watch_parent

    watch_parent()
    args = build_parser(argv).parse_args(argv)
    return int(args._run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
