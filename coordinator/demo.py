"""``voa demo``: the whole fleet on this machine with embedded defaults — a Zenoh router, a
robot process with a few robots, the SITL-style drone, and the coordinator with its REST
API — all on loopback, with the bundled paper map.  Prints the API URL, runs until Ctrl-C or
``--duration`` seconds, then stops every process and prints what the coordinator decided.
The coordinator flies the drone (``--mavlink``), so decisions go on to ``completed``.

``--compare`` also prints the realised effect of the assistance: the same seeded missions run
without assistance (the same robot simulator, same seed, so the same noise — common random
numbers), and the fleet's executed cost with minus without, beside the predicted VOA sum of the
completed decisions.  With ``--compare`` the demo ends once every robot has finished its
mission (or at ``--duration``).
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
    p.add_argument(
        "--kinds",
        default="relocation",
        help="assistance kinds (default relocation: localization VOA costs seconds per robot "
        "on a small machine, longer than the demo's missions at time scale 10)",
    )
    p.add_argument(
        "--compare",
        action="store_true",
        help="also run the missions unassisted and print the realised cost reduction",
    )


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
            "--mavlink",
            f"tcp:127.0.0.1:{mavlink_port}",
            "--kinds",
            args.kinds,
        )
        if not wait_until(lambda: _healthy(httpx, api), 30):
            print("voa: error: the coordinator's API did not come up", file=sys.stderr)
            return 1
        if not wait_until(lambda: _drone_linked(httpx, api), 15):
            print("voa: warning: no drone link yet; decisions wait for it", file=sys.stderr)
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
            if args.compare and _all_finished(httpx, api, args.robots):
                break
            if not all(fleet.alive(name) for name in fleet.children):
                dead = [n for n in fleet.children if not fleet.alive(n)]
                print(f"voa: error: {', '.join(dead)} stopped unexpectedly", file=sys.stderr)
                break
            stop.wait(0.2)
        summary = _summary(httpx, api)
        if args.compare:
            summary += "\n" + _comparison(httpx, api, args.robots, args.seed)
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


def _drone_linked(httpx: Any, api: str) -> bool:
    try:
        return bool(httpx.get(f"{api}/drone", timeout=1.0).json().get("link"))
    except (httpx.HTTPError, ValueError):
        return False


def _all_finished(httpx: Any, api: str, count: int) -> bool:
    """Every robot's belief is at the last step of its plan, no drone job is open and every
    completed decision has its final executed cost."""
    try:
        robots = httpx.get(f"{api}/robots", timeout=1.0).json()["items"]
        busy = httpx.get(f"{api}/drone", timeout=1.0).json().get("job") is not None
        done = httpx.get(
            f"{api}/decisions", params={"status": "completed", "limit": 1000}, timeout=1.0
        ).json()["items"]
    except (httpx.HTTPError, ValueError, KeyError):
        return False
    if busy or len(robots) < count:
        return False
    if not all((d.get("outcome") or {}).get("finished") for d in done):
        return False
    return all(r.get("progress") is not None and r["progress"] >= 1.0 for r in robots)


def unassisted_costs(count: int, seed: int) -> dict[str, float]:
    """Each robot's executed cost on its mission without any assistance: the robot process's
    own simulator, scenario and seed, run to the end here (deterministic)."""
    from robots.scenario import build_robots, generated_scenario, load_cost_map

    robots = build_robots(generated_scenario(count, seed), load_cost_map(MAP), seed)
    costs = {}
    for robot in robots:
        while not robot.finished:
            robot.advance()
        costs[robot.robot_id] = robot.truth().executed_cost
    return costs


def _comparison(httpx: Any, api: str, count: int, seed: int) -> str:
    """Realised cost reduction (unassisted − assisted) of the robots the drone assisted, beside
    the predicted VOA sum of their completed decisions."""
    try:
        page = httpx.get(
            f"{api}/decisions", params={"status": "completed", "limit": 1000}, timeout=2.0
        ).json()
    except (httpx.HTTPError, ValueError) as exc:
        return f"compare: could not read the decisions: {exc}"
    without = unassisted_costs(count, seed)
    predicted = 0.0
    final: dict[str, float] = {}
    unfinished = 0
    for d in sorted(page["items"], key=lambda d: d["created_at"]):
        outcome = d.get("outcome") or {}
        predicted += float(outcome.get("predicted_voa") or 0.0)
        if outcome.get("finished"):
            final[d["robot_id"]] = float(outcome["executed_cost"])  # the last one counts
        else:
            unfinished += 1
    realised = sum(without[rid] - cost for rid, cost in final.items())
    lines = [
        f"compare (seed {seed}, {count} robots): unassisted fleet cost {sum(without.values()):.4f}",
        f"  completed decisions: {page['total']}, predicted VOA sum {predicted:.4f}",
        f"  realised cost reduction {realised:.4f} over {len(final)} assisted robot(s)"
        + (f" ({unfinished} mission(s) not finished yet)" if unfinished else ""),
    ]
    return "\n".join(lines)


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
    ack = _first_ack(httpx, api)
    if ack:
        lines.append(ack)
    return "\n".join(lines)


def _first_ack(httpx: Any, api: str) -> str:
    """The coordinator's decision → first COMMAND_ACK summary, from ``/metrics``."""
    try:
        text = httpx.get(f"{api}/metrics", timeout=2.0).text
    except httpx.HTTPError:
        return ""
    name = "voa_decision_to_first_ack_seconds"
    values = {}
    for line in text.splitlines():
        if line.startswith(name) and " " in line:
            key, value = line.rsplit(" ", 1)
            values[key] = float(value)
    count = int(values.get(f"{name}_count", 0))
    if not count:
        return ""
    p50 = values[f'{name}{{quantile="0.5"}}'] * 1000
    p99 = values[f'{name}{{quantile="0.99"}}'] * 1000
    return f"decision → first COMMAND_ACK over {count}: p50 {p50:.2f} ms, p99 {p99:.2f} ms"
