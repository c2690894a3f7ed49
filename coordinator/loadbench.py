"""``voa load-bench``: the coordinator under fleet load — belief ingest, belief-to-VOA latency
and REST latency — each figure beside a baseline measured in the same run.

It starts a router and a coordinator (real ``voa`` processes on 127.0.0.1, free ports, a
temporary database and a small random map written to a temporary directory; VOA for
relocation only over at most ``--candidates`` candidates, so one robot's VOA is about a
millisecond), then, from its own Zenoh session, declares ``--robots`` simulated robots (plan,
plan queryable, liveliness token) and publishes one belief per robot every ``1/--rate`` s for
``--duration`` s, spread evenly in time (robot ``i`` at offset ``i/(N·rate)`` of each period).
Each belief advances its robot one step (cycling over the plan), so every belief changes the
VOA inputs and costs one engine call.

Figures:

- **ingest**: beliefs sent vs. beliefs the coordinator counted (``voa_messages_total`` of
  kind belief, which counts accepted and rejected ones alike); ``lost = sent − counted``.
- **belief → VOA latency** (every belief): from the coordinator's Zenoh callback receiving
  the belief to the VOA computed from that very belief (its ``seq``) being stored, i.e.
  visible to ``GET /robots/{id}/voa`` and to the next decision.  Measured inside the
  coordinator (``voa_belief_to_voa_seconds``); a belief replaced by a newer one of the same
  robot before its VOA was stored is counted as *superseded*, not timed.
- **end-to-end probe latency** (a few robots): from this process publishing a belief to
  ``GET /robots/{id}/voa`` answering with that belief's ``seq`` (polled every 5 ms, so it
  includes the bus hop, the REST call and up to 5 ms of polling).
- **REST**: ``GET /robots`` (every robot), ``GET /decisions`` (first page) and, as the
  baseline, ``GET /health`` — each at ``--rest-rps`` open-loop (requests leave on schedule
  whatever the answers do; latency counts from the scheduled time) for ``--rest-seconds``
  while the belief load runs.
- **bus baseline**: a bare Zenoh put → subscriber callback through the same router, between
  two sessions of this process, before the load.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--robots", type=int, default=1000, help="simulated robots (default 1000)")
    p.add_argument("--rate", type=float, default=1.0, help="beliefs per robot per s (1)")
    p.add_argument("--duration", type=float, default=30.0, help="seconds of belief load (30)")
    p.add_argument("--rest-rps", type=float, default=200.0, help="REST requests per s (200)")
    p.add_argument("--rest-seconds", type=float, default=5.0, help="seconds per REST endpoint (5)")
    p.add_argument("--map-size", type=int, default=16, help="cells per side of the map (16)")
    p.add_argument("--path-steps", type=int, default=10, help="steps of each robot's path (10)")
    p.add_argument("--candidates", type=int, default=5, help="VOA_MAX_CANDIDATES (5)")
    p.add_argument(
        "--debounce", type=float, default=0.02, help="VOA_DEBOUNCE_S (0.02, the service default)"
    )
    p.add_argument("--workers", type=int, default=1, help="VOA_WORKERS (1, the service default)")
    p.add_argument("--probes", type=int, default=5, help="robots probed end to end (5)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--verbose", action="store_true", help="echo the children's logs")


def _pct(values: list[float], q: float) -> float:
    """Nearest-rank percentile in ms (NaN when empty)."""
    if not values:
        return float("nan")
    data = sorted(values)
    return 1000 * data[min(len(data) - 1, max(0, int(q * len(data) + 0.5) - 1))]


def _metrics(url: str, timeout: float = 5.0) -> dict[str, float]:
    import httpx

    out: dict[str, float] = {}
    for line in httpx.get(f"{url}/metrics", timeout=timeout).text.splitlines():
        if line and not line.startswith("#"):
            name, value = line.rsplit(" ", 1)
            out[name] = float(value)
    return out


def _children(pid: int) -> list[int]:
    """Direct children of ``pid`` (the coordinator's VOA workers), from /proc."""
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1]) == pid:
                    out.append(int(entry.name))
            except (OSError, IndexError, ValueError):
                continue
    return out


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process so far (Linux /proc)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return float("nan")


def _bus_baseline(bus: Any, endpoint: str, fleet: str, n: int = 300, hz: float = 200.0) -> Any:
    """Bare put → subscriber callback latencies (s) between two sessions via the router."""
    from robots.bus import BusSettings, open_session

    key = f"{fleet}/bench/ping"
    got: dict[int, float] = {}
    done = threading.Event()

    def on_ping(sample: Any) -> None:
        t = time.perf_counter()
        i = int(sample.payload.to_bytes()[:8])
        got[i] = t
        if len(got) >= n:
            done.set()

    sent: dict[int, float] = {}
    with open_session(BusSettings(connect=(endpoint,), fleet=fleet)) as other:
        other.subscribe(key, on_ping)
        time.sleep(0.5)  # let the subscription reach the router
        pub = bus.publisher(key, "application/octet-stream")
        filler = b"x" * 112  # about one belief's size
        for i in range(n):
            sent[i] = time.perf_counter()
            pub.put(b"%08d" % i + filler)
            time.sleep(1.0 / hz)
        done.wait(5.0)
    return [got[i] - sent[i] for i in sent if i in got], n - len(got)


def run(args: argparse.Namespace) -> int:
    if args.robots < 1 or not args.rate > 0 or not args.duration > 0 or not args.rest_rps > 0:
        print(
            "voa: error: --robots, --rate, --duration and --rest-rps must be positive",
            file=sys.stderr,
        )
        return 2
    if args.path_steps < 4 or args.map_size < args.path_steps + 6:
        print(
            "voa: error: need --path-steps >= 4 and --map-size >= path-steps + 6", file=sys.stderr
        )
        return 2
    with tempfile.TemporaryDirectory(prefix="voa-loadbench-") as tmp:
        return _run(args, Path(tmp))


def _run(args: argparse.Namespace, tmp: Path) -> int:
    import httpx
    import numpy as np

    from coordinator.launcher import Launcher, free_port, wait_for_port, wait_until
    from coordinator.restload import PROBE_TIMEOUT_S, RestLoad
    from robots.bus import BusSettings, open_session
    from robots.protocol import Keys, encoding_of

    def log(msg: str) -> None:
        print(f"load-bench: {msg}", file=sys.stderr, flush=True)

    n, rate, size, m = args.robots, args.rate, args.map_size, args.path_steps
    map_path = tmp / "map.npy"
    np.save(map_path, np.random.default_rng(0).random((size, size)))
    fleet = f"loadbench/p{os.getpid()}"
    keys = Keys(fleet)
    zport, aport = free_port(), free_port()
    endpoint, url = f"tcp/127.0.0.1:{zport}", f"http://127.0.0.1:{aport}"
    env = {
        "VOA_MAX_CANDIDATES": str(args.candidates),
        "VOA_DEBOUNCE_S": str(args.debounce),
        "VOA_WORKERS": str(args.workers),
        "VOA_HELPER_HOME": f"{size / 2},{size / 2}",
        "VOA_HELPER_SPEED": "10",
        "VOA_THRESHOLD": "0",
        "VOA_NORMALISATION": "path_length",
    }
    setting = (
        f"{n} robots at {rate:g} Hz for {args.duration:g} s; map {size}x{size} random (seed 0), "
        f"paths of {m} steps, VOA_KINDS=relocation, VOA_MAX_CANDIDATES={args.candidates}, "
        f"VOA_DEBOUNCE_S={args.debounce:g}, VOA_WORKERS={args.workers}; REST {args.rest_rps:g} rps"
    )

    # Plans: straight lines of m one-metre steps from 16 start points, all inside the map.
    plans: dict[str, bytes] = {}
    for i in range(n):
        sx, sy = 2.0 + (i % 4), 2.0 + (i // 4) % 4
        plan_doc = {
            "schema": "voa.plan/1",
            "robot_id": f"r{i}",
            "plan_id": f"lb-{i}",
            "waypoints": [[sx, sy], [sx + 0.8 * m, sy + 0.6 * m]],
            "step_length": 1.0,
            "noise": {"q": [[0.2, 0.0], [0.0, 0.2]]},
            "speed": 1.0,
        }
        plans[f"r{i}"] = json.dumps(plan_doc).encode()

    def belief(i: int, seq: int) -> bytes:
        step = 1 + seq % (m - 2)
        v = round(0.2 * step, 6)
        return json.dumps(
            {
                "schema": "voa.belief/1",
                "robot_id": f"r{i}",
                "plan_id": f"lb-{i}",
                "seq": seq,
                "stamp": float(seq) / rate,
                "step": step,
                "mean": [2.0, 2.0],
                "cov": [[v, 0.0], [0.0, v]],
            }
        ).encode()

    doc: dict[str, Any] = {
        "setting": setting,
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, "
        f"Python {platform.python_version()}",
        "robots": n,
        "rate": rate,
        "duration_s": args.duration,
        "map_size": size,
        "path_steps": m,
        "max_candidates": args.candidates,
        "debounce_s": args.debounce,
    }
    with Launcher(echo=sys.stderr if args.verbose else None, env=env) as fleet_procs:
        log(f"router on {endpoint}, coordinator on {url}")
        router = fleet_procs.start("router", "router", "--listen", endpoint)
        if not wait_for_port(zport, 15):
            log("the router did not come up")
            return 1
        coord = fleet_procs.start(
            "coordinator",
            "coordinator",
            "--connect",
            endpoint,
            "--fleet",
            fleet,
            "--api-port",
            str(aport),
            "--db",
            str(tmp / "voa.db"),
            "--map",
            str(map_path),
            "--kinds",
            "relocation",
        )

        def healthy() -> bool:
            try:
                return bool(httpx.get(f"{url}/health", timeout=1).json().get("ok"))
            except (httpx.HTTPError, ValueError):
                return False

        if not wait_until(healthy, 30):
            log("the coordinator did not become healthy")
            print("\n".join(coord.lines[-20:]), file=sys.stderr)
            return 1

        with open_session(BusSettings(connect=(endpoint,), fleet=fleet)) as bus:
            log("bus baseline: bare put → subscriber via the router")
            bus_lat, bus_lost = _bus_baseline(bus, endpoint, fleet)

            def on_plan_query(query: Any) -> None:
                rid = keys.robot_of(str(query.key_expr))
                if rid in plans:
                    query.reply(keys.plan(rid), plans[rid], encoding=encoding_of("voa.plan/1"))

            bus.queryable(keys.all_plans(), on_plan_query)
            log(f"declaring {n} robots")
            pubs = []
            for i in range(n):
                rid = f"r{i}"
                bus.token(keys.alive_robot(rid))
                bus.session.put(keys.plan(rid), plans[rid], encoding=encoding_of("voa.plan/1"))
                pubs.append(bus.publisher(keys.belief(rid), encoding_of("voa.belief/1")))

            def fleet_known() -> bool:
                try:
                    mm = _metrics(url)
                except httpx.HTTPError:
                    return False
                return bool(
                    mm.get("voa_robots_online", 0) >= n
                    and httpx.get(f"{url}/robots", timeout=10).json()["total"] >= n
                )

            if not wait_until(fleet_known, 60, interval=0.5):
                log("the coordinator did not see every robot online with its plan")
                return 1

            probes = {f"r{i}" for i in range(0, n, max(1, n // max(1, args.probes)))}
            probes = set(sorted(probes, key=lambda r: int(r[1:]))[: args.probes])
            total = max(1, round(n * rate * args.duration))
            interval = 1.0 / (n * rate)
            stats = {"sent": 0, "max_lag": 0.0}
            with RestLoad(url) as rest:

                def publish() -> None:
                    t0 = time.perf_counter()
                    for k in range(total):
                        target = t0 + k * interval
                        delay = target - time.perf_counter()
                        if delay > 0:
                            time.sleep(delay)
                        else:
                            stats["max_lag"] = max(stats["max_lag"], -delay)
                        i, seq = k % n, k // n
                        payload = belief(i, seq)
                        t_sent = time.perf_counter()
                        pubs[i].put(payload)
                        stats["sent"] += 1
                        if f"r{i}" in probes:
                            rest.probe(f"r{i}", seq, t_sent)

                workers = _children(coord.proc.pid)

                def cpu() -> dict[str, float]:
                    return {
                        "coordinator": _cpu_s(coord.proc.pid),
                        "voa_workers": sum(_cpu_s(w) for w in workers),
                        "router": _cpu_s(router.proc.pid),
                        "load_bench": _cpu_s(os.getpid()),
                        "rest_client": _cpu_s(rest.pid),
                    }

                cpu0 = cpu()
                wall0 = time.perf_counter()
                log(f"publishing {total} beliefs over {args.duration:g} s")
                pub_thread = threading.Thread(target=publish, name="beliefs", daemon=True)
                pub_thread.start()
                warm = min(2.0, 0.2 * args.duration)
                window = min(args.rest_seconds, max(0.3, (args.duration - warm - 0.5) / 3))
                time.sleep(warm)
                rest_res: dict[str, tuple[list[float], int]] = {}
                for name, path in (
                    ("health", "/health"),
                    ("robots", "/robots"),
                    ("decisions", "/decisions"),
                ):
                    log(f"GET {path} at {args.rest_rps:g} rps for {window:g} s")
                    rest_res[name] = rest.load(path, args.rest_rps, window)
                pub_thread.join()
                load_wall = time.perf_counter() - wall0
                cpu1 = cpu()
                probe_lat, probe_missed = rest.probes(PROBE_TIMEOUT_S + 1)
                sent = stats["sent"]

                # Drain: until every belief is counted or the count stops moving.
                def drained() -> bool:
                    try:
                        mm = _metrics(url)
                    except httpx.HTTPError:
                        return False
                    return mm.get('voa_messages_total{kind="belief"}', 0) >= sent

                log("draining")
                wait_until(drained, 30, interval=0.2)
                time.sleep(1.0)  # the last cycle stores the last VOAs
                mm = _metrics(url, timeout=30)
        if coord.proc.poll() is not None:
            log("the coordinator died during the run")
            return 1

    counted = int(mm.get('voa_messages_total{kind="belief"}', 0))
    rejected = {
        k.split('reason="')[1].rstrip('"}'): int(v)
        for k, v in mm.items()
        if k.startswith('voa_messages_rejected_total{kind="belief"')
    }
    timed = int(mm.get("voa_belief_to_voa_seconds_count", 0))
    superseded = int(mm.get("voa_beliefs_superseded_total", 0))
    accepted = counted - sum(rejected.values())
    voa_n = mm.get("voa_computation_seconds_count", 0)
    bus_p50, bus_p99 = _pct(bus_lat, 0.5), _pct(bus_lat, 0.99)

    def q(name: str) -> float:
        return 1000 * mm.get(f'voa_belief_to_voa_seconds{{quantile="{name}"}}', float("nan"))

    doc.update(
        sent=sent,
        accounted=counted,
        lost=sent - counted,
        rejected=rejected,
        accepted=accepted,
        timed=timed,
        superseded=superseded,
        untimed=accepted - timed - superseded,
        publisher_max_lag_ms=1000 * stats["max_lag"],
        latency_p50_ms=q("0.5"),
        latency_p90_ms=q("0.9"),
        latency_p99_ms=q("0.99"),
        latency_p999_ms=q("0.999"),
        e2e_probe_n=len(probe_lat),
        e2e_probe_missed=probe_missed,
        e2e_probe_p50_ms=_pct(probe_lat, 0.5),
        e2e_probe_p99_ms=_pct(probe_lat, 0.99),
        voa_computations=int(voa_n),
        voa_compute_mean_ms=1000 * mm.get("voa_computation_seconds_sum", 0) / max(1, voa_n),
        decisions=int(sum(v for k, v in mm.items() if k.startswith("voa_decisions{"))),
        cpu_cores={k: (cpu1[k] - cpu0[k]) / load_wall for k in cpu0},
        rest_rps=args.rest_rps,
        rest_seconds=window,
        baseline_bus_p50_ms=bus_p50,
        baseline_bus_p99_ms=bus_p99,
        baseline_bus_lost=bus_lost,
    )
    for name, (lat, bad) in rest_res.items():
        doc[f"rest_{name}_p50_ms"] = _pct(lat, 0.5)
        doc[f"rest_{name}_p99_ms"] = _pct(lat, 0.99)
        doc[f"rest_{name}_failed"] = bad
    health99 = doc["rest_health_p99_ms"]
    doc["baseline_rest_health_p99_ms"] = health99
    doc["ratios"] = {
        "latency_p99_vs_bus_p99": doc["latency_p99_ms"] / bus_p99,
        "e2e_probe_p99_vs_bus_p99": doc["e2e_probe_p99_ms"] / bus_p99,
        "rest_robots_p99_vs_health_p99": doc["rest_robots_p99_ms"] / health99,
        "rest_decisions_p99_vs_health_p99": doc["rest_decisions_p99_ms"] / health99,
    }
    doc["targets"] = {
        "no_lost_beliefs": doc["lost"] == 0 and doc["untimed"] <= 0,
        "latency_p99_le_100ms": doc["latency_p99_ms"] <= 100,
        "rest_robots_p99_le_20ms": doc["rest_robots_p99_ms"] <= 20,
        "rest_decisions_p99_le_20ms": doc["rest_decisions_p99_ms"] <= 20,
    }
    if args.json:
        print(json.dumps(doc, allow_nan=True))
    else:
        _table(doc)
    return 0


def _table(d: dict[str, Any]) -> None:
    r = d["ratios"]
    rows = [
        ("belief → VOA p50 (coordinator)", d["latency_p50_ms"], d["baseline_bus_p50_ms"], None),
        (
            "belief → VOA p99 (coordinator)",
            d["latency_p99_ms"],
            d["baseline_bus_p99_ms"],
            r["latency_p99_vs_bus_p99"],
        ),
        (
            "publish → REST shows it p99 (probes)",
            d["e2e_probe_p99_ms"],
            d["baseline_bus_p99_ms"],
            r["e2e_probe_p99_vs_bus_p99"],
        ),
        (
            "GET /robots p99",
            d["rest_robots_p99_ms"],
            d["rest_health_p99_ms"],
            r["rest_robots_p99_vs_health_p99"],
        ),
        (
            "GET /decisions p99",
            d["rest_decisions_p99_ms"],
            d["rest_health_p99_ms"],
            r["rest_decisions_p99_vs_health_p99"],
        ),
    ]
    print(f"{d['setting']}\n{d['machine']}")
    print(f"{'figure':<38}{'ms':>10}{'baseline ms':>14}{'ratio':>9}")
    for name, v, b, ratio in rows:
        rt = f"{ratio:>8.1f}×" if ratio is not None else f"{'':>9}"
        print(f"{name:<38}{v:>10.2f}{b:>14.2f}{rt}")
    print(
        "(baselines: bare Zenoh put → subscriber via the router, idle; GET /health at the same "
        "rate under the same load)"
    )
    print(
        f"beliefs: sent {d['sent']}, counted {d['accounted']}, lost {d['lost']}, rejected "
        f"{sum(d['rejected'].values())} {d['rejected'] or ''}, timed {d['timed']}, superseded "
        f"{d['superseded']}, untimed {d['untimed']}"
    )
    print(
        f"VOA: {d['voa_computations']} computations, mean {d['voa_compute_mean_ms']:.2f} ms; "
        f"decisions {d['decisions']}; CPU cores used: "
        + ", ".join(f"{k} {v:.2f}" for k, v in d["cpu_cores"].items())
        + f"; publisher max lag {d['publisher_max_lag_ms']:.1f} ms"
    )
    p50, p99 = d["e2e_probe_p50_ms"], d["e2e_probe_p99_ms"]
    print(
        f"probes: {d['e2e_probe_n']} (missed {d['e2e_probe_missed']}), "
        f"p50 {p50:.1f} ms, p99 {p99:.1f} ms"
    )
    print(
        "targets: "
        + ", ".join(f"{k} {'met' if ok else 'NOT met'}" for k, ok in d["targets"].items())
    )
