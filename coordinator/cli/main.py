"""The ``voa`` command: one sub-command per job or process.

Each sub-command lives in its own module exposing ``add_arguments(parser)`` and
``run(args) -> int``; those modules keep heavy imports inside ``run`` so that
``voa --help`` and the numeric commands start fast.
"""

from __future__ import annotations

import argparse
import importlib
import re
import sys
from typing import Any

#: (name, module, one-line help). The module provides add_arguments() and run().
COMMANDS: list[tuple[str, str, str]] = [
    ("compute", "coordinator.cli.commands", "VOA for every candidate step of one path"),
    ("aecd", "coordinator.cli.commands", "Monte Carlo AECD (the ground truth VOA must match)"),
    (
        "map",
        "coordinator.cli.commands",
        "write a map (floorplan:SEED, paper:SEED, a file) for map_server",
    ),
    (
        "bench",
        "coordinator.bench.voa_bench",
        "benchmark the engine against the direct-summation oracle",
    ),
    (
        "reproduce",
        "coordinator.evaluation.reproduce",
        "the paper's evaluation, reproduced in one command",
    ),
    (
        "demo",
        "coordinator.cli.demo",
        "the whole fleet on loopback: router, robots, drone, coordinator",
    ),
    ("healthcheck", "coordinator.cli.healthcheck", "container health probes (HTTP, bus, MAVLink)"),
    ("drone-sim", "drone.vehicle.sim", "the SITL-style MAVLink drone vehicle"),
    ("drone-bench", "drone.bench", "latency from decision to first COMMAND_ACK"),
    (
        "load-bench",
        "coordinator.bench.load_bench",
        "fleet load: belief ingest, decision latency, REST latency",
    ),
    ("router", "robots.wire.router", "a Zenoh router for the fleet (routing only)"),
    ("robot", "robots.sim.process", "simulated ground robots publishing their beliefs"),
    (
        "coordinator",
        "coordinator.api.process",
        "the coordinator service: ingest, VOA, decisions, store, REST",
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
    for name, module_name, help_text in COMMANDS:
        p = sub.add_parser(name, help=help_text, description=help_text)
        if name != chosen:
            continue
        module = importlib.import_module(module_name)
        adder = getattr(module, f"add_{name.replace('-', '_')}_arguments", None)
        (adder or module.add_arguments)(p)
        p.set_defaults(_module=module, _name=name)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser(argv).parse_args(argv)
    runner = getattr(args._module, f"run_{args._name.replace('-', '_')}", None)
    return int((runner or args._module.run)(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
