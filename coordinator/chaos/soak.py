"""``voa soak``: the demo fleet run for a long time, its memory and store measured.

Starts what ``voa demo`` starts (router, drone, coordinator, one robot process with
``--robots`` robots on the bundled map; missions restarted with the next seed whenever every
robot has finished, and a drone battery that lasts the run, so the fleet keeps working),
samples every ``--sample-every`` seconds the resident memory (RSS, from ``/proc``) of every
process and the store's size on disk (database and WAL), and prints each sample and, at the
end, the growth per hour of each after the warm-up (a least-squares slope over the samples,
relative to the mean).  Exit 1 when a growth exceeds ``--max-growth`` percent per hour, or a
process died.
"""

from __future__ import annotations

import argparse
import signal
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import httpx

MAP = "example:paper_map_seed0"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--duration", type=float, default=3600.0, help="seconds to run (3600)")
    p.add_argument("--robots", type=int, default=50, help="simulated robots (50)")
    p.add_argument("--sample-every", type=float, default=60.0, help="seconds between samples")
    p.add_argument("--warmup", type=float, default=600.0, help="seconds left out of the fit")
    p.add_argument("--time-scale", type=float, default=5.0, help="simulated s per wall s (5)")
    p.add_argument("--max-growth", type=float, default=5.0, help="allowed %% per hour (5)")
    p.add_argument(
        "--record-retention",
        type=int,
        default=100,
        help="the coordinator's --record-retention (100: reached within the hour, so the "
        "store's steady growth is measured)",
    )
    p.add_argument(
        "--battery-s",
        type=float,
        default=40000.0,
        help="the drone's flight time on a full battery, simulated s (40000: it flies the whole "
        "run, which the default 1200 s of one battery would not; the mock does not recharge)",
    )
    p.add_argument("--out", help="keep the store and a CSV of the samples here")


def rss_kib(pid: int) -> int | None:
    """Resident memory of ``pid`` in KiB (None when it is gone)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except (OSError, ValueError):
        return None
    return None


def growth_per_hour(times: list[float], values: list[float]) -> float:
    """Least-squares slope of ``values`` over ``times`` (s), as % of their mean per hour."""
    n = len(times)
    if n < 2:
        return 0.0
    mt, mv = sum(times) / n, sum(values) / n
    var = sum((t - mt) ** 2 for t in times)
    if var == 0 or mv == 0:
        return 0.0
    slope = sum((t - mt) * (v - mv) for t, v in zip(times, values, strict=True)) / var
    return 100.0 * slope * 3600.0 / mv


def run(args: argparse.Namespace) -> int:
    if min(args.duration, args.sample_every, args.time_scale) <= 0 or args.robots < 1:
        print("voa: error: durations, --robots and --time-scale must be positive", file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    if args.out:
        Path(args.out).mkdir(parents=True, exist_ok=True)
        return _soak(args, Path(args.out), stop)
    with tempfile.TemporaryDirectory(prefix="voa-soak-") as tmp:
        return _soak(args, Path(tmp), stop)


def _soak(args: argparse.Namespace, work: Path, stop: threading.Event) -> int:
    import httpx

    from coordinator.cli.launcher import Launcher, free_port, wait_for_port, wait_until
    from coordinator.service.store import Store
    from coordinator.service.tokens import TokenRepository

    db = work / "voa.db"
    with Store(db) as store:
        token = TokenRepository(store).create("viewer", "voa soak")[1]
    router, mav, api_port = free_port(), free_port(), free_port()
    endpoint, api = f"tcp/127.0.0.1:{router}", f"http://127.0.0.1:{api_port}"
    ts = str(args.time_scale)
    rest = httpx.Client(headers={"Authorization": f"Bearer {token}"}, timeout=5.0)
    seed = 0
    names = ("router", "drone", "coordinator", "robots")
    samples: Samples = []
    csv = (work / "soak.csv").open("w", encoding="utf-8")
    csv.write("t_s," + ",".join(f"{n}_rss_kib" for n in names) + ",store_bytes,decisions\n")
    t0 = time.monotonic()

    def robots_args() -> list[str]:
        return [
            *("robot", "--connect", endpoint, "--robots", str(args.robots), "--map", MAP),
            *("--seed", str(seed), "--time-scale", ts),
        ]

    with rest, csv, Launcher(echo=None) as fleet:
        fleet.start("router", "router", "--listen", endpoint)
        wait_for_port(router, 15)
        battery = str(args.battery_s)
        fleet.start(
            "drone",
            *("drone-sim", "--mavlink", f"tcpin:127.0.0.1:{mav}", "--time-scale", ts),
            *("--battery-capacity-s", battery),
        )
        fleet.start(
            "coordinator",
            *("coordinator", "--connect", endpoint, "--api-port", str(api_port)),
            *("--db", str(db), "--map", MAP, "--mavlink", f"tcp:127.0.0.1:{mav}"),
            *("--kinds", "relocation", "--helper-battery-s", battery),
            *("--record-retention", str(args.record_retention)),
        )
        wait_until(lambda: _ok(rest, f"{api}/health"), 60)
        fleet.start("robots", *robots_args())
        print(f"soak: {args.robots} robots for {args.duration:g} s; work dir {work}", flush=True)
        next_sample = time.monotonic() - t0
        dead: list[str] = []
        while not stop.is_set() and time.monotonic() - t0 < args.duration:
            now = time.monotonic() - t0
            dead = [n for n in names if not fleet.alive(n)]
            if dead:
                print(f"soak: {', '.join(dead)} died", flush=True)
                break
            if _all_finished(rest, api, args.robots):
                seed += 1
                fleet.stop("robots")
                fleet.start("robots", *robots_args())
            if now >= next_sample:
                next_sample += args.sample_every
                row = {n: float(rss_kib(fleet.children[n].proc.pid) or 0) for n in names}
                size = sum(p.stat().st_size for p in work.glob("voa.db*") if p.exists())
                row["store"] = float(size)
                row["decisions"] = float(_decisions(rest, api))
                samples.append((now, row))
                csv.write(
                    f"{now:.0f},"
                    + ",".join(f"{row[n]:.0f}" for n in names)
                    + f",{size},{row['decisions']:.0f}\n"
                )
                csv.flush()
                print(
                    f"[{now:6.0f} s] "
                    + " ".join(f"{n} {row[n] / 1024:.1f} MiB" for n in names)
                    + f"; store {size / 1e6:.2f} MB, {row['decisions']:.0f} decisions",
                    flush=True,
                )
            stop.wait(1.0)
    return report(samples, args, bool(dead))


Samples = list[tuple[float, dict[str, float]]]


def report(samples: Samples, args: argparse.Namespace, died: bool) -> int:
    kept = [(t, row) for t, row in samples if t >= args.warmup]
    if len(kept) < 2:
        print("soak: too few samples after the warm-up for a growth figure")
        return 1 if died else 0
    times = [t for t, _ in kept]
    worst = 0.0
    print(f"growth after {args.warmup:g} s of warm-up, per hour ({len(kept)} samples):")
    for key in ("router", "drone", "coordinator", "robots", "store"):
        values = [row[key] for _, row in kept]
        g = growth_per_hour(times, values)
        note = ""
        if key == "robots":  # a new process per round of missions: its level, not a trend
            # Fitted over the samples of a running process only: one taken while the next
            # round's process was starting (a few MiB) is not memory given back.
            up = [(t, v) for t, v in zip(times, values, strict=True) if v >= max(values) / 2]
            g = growth_per_hour([t for t, _ in up], [v for _, v in up])
            note = f"; restarted per round of missions, {min(values):.0f}–{max(values):.0f} KiB"
        elif key != "store":
            worst = max(worst, g)
        print(f"  {key:12s} {g:+6.2f} %/h  (from {values[0]:.0f} to {values[-1]:.0f}{note})")
    per_decision = _bytes_per_decision(kept)
    if per_decision is not None:
        print(f"  store grows with the decisions: {per_decision:.0f} bytes per decision")
    ok = worst <= args.max_growth and not died
    print("soak: " + ("memory growth within bounds" if ok else "FAILED"))
    return 0 if ok else 1


def _bytes_per_decision(kept: Samples) -> float | None:
    d = kept[-1][1]["decisions"] - kept[0][1]["decisions"]
    if d <= 0:
        return None
    return (kept[-1][1]["store"] - kept[0][1]["store"]) / d


def _ok(rest: httpx.Client, url: str) -> bool:
    import httpx

    try:
        return rest.get(url).status_code == 200
    except httpx.HTTPError:
        return False


def _decisions(rest: httpx.Client, api: str) -> int:
    import httpx

    try:
        return int(rest.get(f"{api}/decisions", params={"limit": 1}).json()["total"])
    except (httpx.HTTPError, ValueError, KeyError):
        return 0


def _all_finished(rest: httpx.Client, api: str, count: int) -> bool:
    import httpx

    try:
        items = rest.get(f"{api}/robots", params={"limit": 1000}).json()["items"]
    except (httpx.HTTPError, ValueError, KeyError):
        return False
    return missions_finished(items, count)


def missions_finished(robots: list[dict[str, Any]], count: int) -> bool:
    """All ``count`` robots (``GET /robots`` entries) online at the end of their missions."""
    return len(robots) >= count and all(
        r.get("online") and (r.get("progress") or 0) >= 1.0 for r in robots
    )
