"""``voa drone-bench``: latency from a decision handed to the pilot to its first COMMAND_ACK.

Starts ``voa drone-sim`` with two TCP links on free loopback ports, connects a
:class:`~drone.client.pilot.Pilot` to one and a bare pymavlink connection to the other, and times
``--repetitions`` cheap acknowledged commands on each, alternating so that both see the same
machine load: the pilot from the call into :meth:`Pilot.command` to the ACK its reader thread
received; the baseline from ``command_long_send`` to ``recv_match`` returning the ACK. The
ratio is what the pilot's threading and bookkeeping cost over the bare round trip.

Exit status: 0 when the pilot's p99 is within ``--budget-ms`` (the issue's 50 ms), 1 when it
is not, 2 for bad options or when the simulator does not come up.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

COMMANDS = ("set-mode", "request-message")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--repetitions", type=int, default=200, help="commands timed per side (200)")
    p.add_argument(
        "--command",
        choices=COMMANDS,
        default="set-mode",
        help="DO_SET_MODE to GUIDED (the mode it is in) or REQUEST_MESSAGE (default set-mode)",
    )
    p.add_argument("--time-scale", type=float, default=10.0, help="simulator speed-up (10)")
    p.add_argument("--budget-ms", type=float, default=50.0, help="allowed pilot p99 (50 ms)")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextmanager
def _simulator(ports: Sequence[int], time_scale: float) -> Iterator[None]:
    """A ``voa drone-sim`` subprocess listening on ``ports``, stopped on exit."""
    urls = [f"tcpin:127.0.0.1:{port}" for port in ports]
    cmd = [
        sys.executable,
        "-m",
        "coordinator.cli.main",
        "drone-sim",
        "--time-scale",
        str(time_scale),
    ]
    for url in urls:
        cmd += ["--mavlink", url]
    with tempfile.TemporaryDirectory() as tmp:
        log_path = Path(tmp) / "sim.log"
        with log_path.open("w") as log:
            proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=log)
            try:
                deadline = time.monotonic() + 20.0
                while f"link {urls[-1]} open" not in log_path.read_text():
                    if proc.poll() is not None or time.monotonic() > deadline:
                        raise RuntimeError(f"drone-sim did not start: {log_path.read_text()}")
                    time.sleep(0.02)
                yield
            finally:
                proc.terminate()
                try:
                    proc.wait(5)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait(5)


def _summary(latencies_s: Sequence[float]) -> dict[str, float]:
    import numpy as np

    ms = np.asarray(latencies_s) * 1e3
    return {
        "p50_ms": float(np.percentile(ms, 50)),
        "p99_ms": float(np.percentile(ms, 99)),
        "max_ms": float(ms.max()),
        "mean_ms": float(ms.mean()),
    }


def run(args: argparse.Namespace) -> int:
    if args.repetitions < 1 or not 0 < args.time_scale <= 1000:
        print(
            "voa drone-bench: error: need --repetitions ≥ 1, 0 < --time-scale ≤ 1000",
            file=sys.stderr,
        )
        return 2
    os.environ["MAVLINK20"] = "1"  # before pymavlink picks its protocol version
    from pymavlink import mavutil
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    from drone.client.mapframe import MapFrame
    from drone.client.pilot import Pilot, PilotConfig
    from drone.frames import Geodetic
    from drone.vehicle.sim import DEFAULT_HOME

    if args.command == "set-mode":
        command = mavlink.MAV_CMD_DO_SET_MODE
        params: tuple[float, ...] = (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4)  # GUIDED
    else:
        command = mavlink.MAV_CMD_REQUEST_MESSAGE
        params = (mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,)
    p7 = [float(v) for v in params] + [0.0] * (7 - len(params))
    pilot_port, bare_port = _free_port(), _free_port()
    pilot_s: list[float] = []
    bare_s: list[float] = []
    try:
        with _simulator((pilot_port, bare_port), args.time_scale):
            frame = MapFrame(Geodetic(*DEFAULT_HOME))
            bare: Any = mavutil.mavlink_connection(
                f"tcp:127.0.0.1:{bare_port}", source_system=201, retries=0
            )
            try:
                with Pilot(PilotConfig(f"tcp:127.0.0.1:{pilot_port}", frame)) as pilot:
                    pilot.wait_ready(20.0)
                    pilot.set_mode("GUIDED")
                    if bare.wait_heartbeat(timeout=10) is None:
                        raise RuntimeError("no HEARTBEAT on the baseline link")
                    for _ in range(args.repetitions):
                        pilot_s.append(_time_pilot(pilot, command, params))
                        bare_s.append(_time_bare(bare, command, p7))
            finally:
                bare.close()
    except Exception as exc:  # the simulator, the link or the pilot: one line, exit 2
        print(f"voa drone-bench: error: {exc}", file=sys.stderr)
        return 2
    pilot_sum, bare_sum = _summary(pilot_s), _summary(bare_s)
    result = {
        "command": mavlink.enums["MAV_CMD"][command].name,
        "repetitions": args.repetitions,
        "time_scale": args.time_scale,
        "pilot": pilot_sum,
        "baseline": bare_sum,
        "ratio": {k: pilot_sum[k] / bare_sum[k] for k in ("p50_ms", "p99_ms")},
        "budget_ms": args.budget_ms,
        "within_budget": pilot_sum["p99_ms"] <= args.budget_ms,
    }
    if args.json:
        print(json.dumps(result))
    else:
        scale = f"time scale {args.time_scale:g}"
        print(f"{result['command']} × {args.repetitions}, loopback TCP, {scale}")
        for name, s in (
            ("pilot (decision → first ACK)", pilot_sum),
            ("bare pymavlink round trip", bare_sum),
        ):
            print(
                f"  {name:<30} p50 {s['p50_ms']:7.3f} ms  p99 {s['p99_ms']:7.3f} ms  "
                f"max {s['max_ms']:7.3f} ms"
            )
        r = result["ratio"]
        verdict = "within" if result["within_budget"] else "OVER"
        ratios = f"ratio p50 {r['p50_ms']:.2f}×  p99 {r['p99_ms']:.2f}×"
        print(f"  {ratios};  p99 {verdict} {args.budget_ms:g} ms")
    return 0 if result["within_budget"] else 1


def _time_pilot(pilot: Any, command: int, params: tuple[float, ...]) -> float:
    t0 = time.perf_counter()  # the decision is handed over here
    timing = pilot.command(command, *params)
    if timing.acked_at is None:
        raise RuntimeError("pilot command without ACK")
    return float(timing.acked_at - t0)


def _time_bare(conn: Any, command: int, p7: list[float]) -> float:
    t0 = time.perf_counter()
    conn.mav.command_long_send(conn.target_system, conn.target_component, command, 0, *p7)
    deadline = t0 + 2.0
    while (left := deadline - time.perf_counter()) > 0:
        ack = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=left)
        if ack is not None and ack.command == command:
            return time.perf_counter() - t0
    raise RuntimeError("baseline command without ACK")
