"""The ``voa`` command: one sub-command per job or process.

Each sub-command is registered below with a loader that imports its module and returns its
argument adder and runner; only the command being run is loaded, and those modules keep
heavy imports inside the runner, so ``voa --help`` and the numeric commands start fast.
"""

from __future__ import annotations

import argparse
import re
import sys
from collections.abc import Callable
from typing import Any

#: A sub-command's argument adder and runner.
Handlers = tuple[
    Callable[[argparse.ArgumentParser], None], Callable[[argparse.Namespace], "int | None"]
]


# One loader per sub-command: it imports the command's module only when that command runs.
def _compute() -> Handlers:
    from coordinator.cli import commands

    return commands.add_compute_arguments, commands.run_compute


def _aecd() -> Handlers:
    from coordinator.cli import commands

    return commands.add_aecd_arguments, commands.run_aecd


def _map() -> Handlers:
    from coordinator.cli import commands

    return commands.add_map_arguments, commands.run_map


def _bench() -> Handlers:
    from coordinator.bench import voa_bench

    return voa_bench.add_arguments, voa_bench.run


def _reproduce() -> Handlers:
    from coordinator.evaluation import reproduce

    return reproduce.add_arguments, reproduce.run


def _demo() -> Handlers:
    from coordinator.cli import demo

    return demo.add_arguments, demo.run


def _healthcheck() -> Handlers:
    from coordinator.cli import healthcheck

    return healthcheck.add_arguments, healthcheck.run


def _drone_sim() -> Handlers:
    from drone.vehicle import sim

    return sim.add_arguments, sim.run


def _drone_bench() -> Handlers:
    from drone import bench

    return bench.add_arguments, bench.run


def _load_bench() -> Handlers:
    from coordinator.bench import load_bench

    return load_bench.add_arguments, load_bench.run


def _router() -> Handlers:
    from robots.wire import router

    return router.add_arguments, router.run


def _robot() -> Handlers:
    from robots.sim import process

    return process.add_arguments, process.run


def _coordinator() -> Handlers:
    from coordinator.api import process

    return process.add_arguments, process.run


#: (name, one-line help, loader), in the order ``voa --help`` lists them.
COMMANDS: list[tuple[str, str, Callable[[], Handlers]]] = [
    ("compute", "VOA for every candidate step of one path", _compute),
    ("aecd", "Monte Carlo AECD (the ground truth VOA must match)", _aecd),
    ("map", "write a map (floorplan:SEED, paper:SEED, a file) for map_server", _map),
    ("bench", "benchmark the engine against the direct-summation oracle", _bench),
    ("reproduce", "the paper's evaluation, reproduced in one command", _reproduce),
    ("demo", "the whole fleet on loopback: router, robots, drone, coordinator", _demo),
    ("healthcheck", "container health probes (HTTP, bus, MAVLink)", _healthcheck),
    ("drone-sim", "the SITL-style MAVLink drone vehicle", _drone_sim),
    ("drone-bench", "latency from decision to first COMMAND_ACK", _drone_bench),
    ("load-bench", "fleet load: belief ingest, decision latency, REST latency", _load_bench),
    ("router", "a Zenoh router for the fleet (routing only)", _router),
    ("robot", "simulated ground robots publishing their beliefs", _robot),
    ("coordinator", "the coordinator service: ingest, VOA, decisions, store, REST", _coordinator),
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
    for name, help_text, load in COMMANDS:
        p = sub.add_parser(name, help=help_text, description=help_text)
        if name != chosen:
            continue
        add, run = load()
        add(p)
        p.set_defaults(_run=run)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser(argv).parse_args(argv)
    return int(args._run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
