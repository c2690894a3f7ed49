"""``voa demo``: the whole fleet on this machine with embedded defaults — a Zenoh router, a
robot process with a few robots, the SITL-style drone, and the coordinator with its REST
API — all on loopback, with the bundled paper map.  Prints the API URL, runs until Ctrl-C or
``--duration`` seconds, then stops every process and prints what the coordinator decided.
"""

from __future__ import annotations

import argparse
import signal
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

MAP = str(Path(__file__).resolve().parents[1] / "examples" / "paper_map_seed0.npy")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--api-port", type=int, default=8080, help="REST port (default 8080)")
    p.add_argument("--robots", type=int, default=3, help="number of robots (default 3)")
    p.add_argument("--duration", type=float, help="stop after this many seconds (default: Ctrl-C)")
    p.add_argument("--seed", type=int, default=0, help="seed of the robots' missions")
    p.add_argument("--time-scale", type=float, default=10.0, help="simulated s per wall s")
    p.add_argument("--db", help="decision store (default: a temporary file)")


def run(args: argparse.Namespace) -> int:
    import httpx

    from coordinator.launcher import Launcher, free_port, wait_for_port, wait_until

    if (
        args.robots < 1
        or args.time_scale <= 0
        or (args.duration is not None and args.duration <= 0)
    ):
        print("voa: error: --robots, --time-scale and --duration must be positive", file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    router_port, mavlink_port = free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{router_port}"
    api = f"http://127.0.0.1:{args.api_port}"
    with tempfile.TemporaryDirectory(prefix="voa-demo-") as tmp, Launcher() as fleet:
        db = args.db or str(Path(tmp) / "voa.db")
        fleet.start("router", "router", "--listen", endpoint)
        if not wait_for_port(router_port, 10):
            print("voa: error: the router did not start", file=sys.stderr)
            return 1
        fleet.start(
            "drone",
            "drone-sim",
            "--mavlink",
            f"tcpin:127.0.0.1:{mavlink_port}",
            "--time-scale",
            str(args.time_scale),
        )
        fleet.start(
            "coordinator",
            "coordinator",
            "--connect",
            endpoint,
            "--api-port",
            str(args.api_port),
            "--db",
            db,
            "--map",
            MAP,
        )
        if not wait_until(lambda: _healthy(httpx, api), 30):
            print("voa: error: the coordinator's API did not come up", file=sys.stderr)
            return 1
        fleet.start(
            "robots",
            "robot",
            "--connect",
            endpoint,
            "--robots",
            str(args.robots),
            "--seed",
            str(args.seed),
            "--time-scale",
            str(args.time_scale),
            "--map",
            MAP,
        )
        print(f"VOA demo running: API {api} (docs {api}/docs); Ctrl-C to stop", flush=True)
        started = time.monotonic()
        while not stop.is_set():
            if args.duration is not None and time.monotonic() - started >= args.duration:
                break
            if not all(fleet.alive(name) for name in fleet.children):
                dead = [n for n in fleet.children if not fleet.alive(n)]
                print(f"voa: error: {', '.join(dead)} stopped unexpectedly", file=sys.stderr)
                break
            stop.wait(0.2)
        summary = _summary(httpx, api)
        codes = fleet.stop_all()
    print(summary)
    unclean = {n: c for n, c in codes.items() if c not in (0, -signal.SIGTERM)}
    if unclean:
        print(f"processes that did not stop cleanly: {unclean}", file=sys.stderr)
    return 0


def _healthy(httpx: Any, api: str) -> bool:
    try:
        return bool(httpx.get(f"{api}/health", timeout=1.0).status_code == 200)
    except httpx.HTTPError:
        return False


def _summary(httpx: Any, api: str) -> str:
    try:
        robots = httpx.get(f"{api}/robots", timeout=2.0).json()
        decisions = httpx.get(f"{api}/decisions", params={"limit": 1000}, timeout=2.0).json()
    except (httpx.HTTPError, ValueError) as exc:
        return f"could not read the coordinator's results: {exc}"
    by_status: dict[str, int] = {}
    for d in decisions["items"]:
        by_status[d["status"]] = by_status.get(d["status"], 0) + 1
    lines = [
        f"robots: {robots['total']}, decisions: {decisions['total']} "
        f"({', '.join(f'{k} {v}' for k, v in sorted(by_status.items())) or 'none'})"
    ]
    for d in decisions["items"][:10]:
        lines.append(
            f"  {d['id']}: {d['robot_id']} {d['kind']} at step {d['step']} → {d['status']}"
        )
    return "\n".join(lines)
