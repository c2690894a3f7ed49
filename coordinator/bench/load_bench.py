"""``voa load-bench``: the coordinator under fleet load — belief ingest, belief-to-decision
latency and REST latency — each figure beside a baseline measured in the same run.

It starts a router and a coordinator (real ``voa`` processes on 127.0.0.1, free ports, a
temporary database), then, from its own Zenoh session, declares ``--robots`` simulated robots
(plan, plan queryable, liveliness token) and publishes one belief per robot every ``1/--rate``
s for ``--duration`` s, spread evenly in time (robot ``i`` at offset ``i/(N·rate)`` of each
period).

The setting:

- without ``--map`` (the small default): a ``--map-size`` square random map at 1 m (seed 0),
  straight plans of ``--path-steps`` one-metre steps from 16 start points, driven there and
  back;
- with ``--map`` (any map the project takes: a file, ``paper:SEED``, ``floorplan:SEED[:WxH]``):
  random waypoint paths of ``--path-length`` metres inside its free space
  (``mapgen.FreeSpace``) at ``--step-length`` metres per step, each robot's next plan
  starting where its last one ended.

Each belief advances its robot one step; a robot that reaches the last step ``m`` starts its
next plan (a new plan id, published half a period before the plan's first belief: the
coordinator's subscriber callbacks run on more than one thread, so a belief sent right after
its plan may reach the fleet state first and be refused as ``plan_mismatch``).  Robot ``i``
starts at step ``⌊i·m/N⌋`` of its first plan, so plans end evenly spread in time.
Beliefs follow the model (spec §3): the belief at step ``k`` is centred on the plan, ``p_k``,
with the predicted covariance ``Σ_k = Σ_{j≤k} Q_j`` (``robots.model.motion.belief_covariances``,
Σ_0 = 0), so the coordinator may score it from the robot's VOA table.  Noise: ``voa
compute``'s flags (``--delta-sigma | --q | --q-path``), by default ΔΣ = 0.2 m² per metre
driven (0.2 per 1 m step, 0.05 per 0.25 m step).  With ``--landmarks FILE`` the coordinator
is given the file too, and the robots (declaring no sensing of their own: the file's) take
the fixes it gives (docs/model.md §11): the belief at a fixed step is the covariance after
its fix, ``P_k`` of ``robots.model.sensing.predict``, marked ``fixed``, so beliefs still
follow the coordinator's prediction.  The robots drive ``--step-length ·
--rate`` m/s (one step per belief), the helper waits at the map's centre and flies 10 m/s.

Figures (the coordinator's from ``/metrics`` after the load has drained):

- **ingest**: beliefs sent vs. beliefs the coordinator counted (``voa_messages_total`` of
  kind belief, which counts accepted and rejected ones alike); ``lost = sent − counted``.
- **belief → decision latency**, the issue's figure: from the coordinator's Zenoh callback
  receiving a belief to the first decision cycle whose inputs include that belief's seq,
  split into beliefs scored from a VOA table their robot already had when they came in
  (``voa_belief_to_decision_table_seconds``) and those that waited for the engine
  (``..._recompute_seconds``: a new table, a piece of one, or a job of their robot that
  was out as they arrived), each with its share; a belief replaced by a newer one of the
  same robot before it was scored is *superseded* (counted, not timed), and every other
  accepted belief that no decision cycle took is *unaccounted*.
- **table**: hits (``voa_table_hits_total``), tables computed by reason, fill pieces, and
  the hit rate = hits / accepted beliefs.
- **belief → VOA latency** (``voa_belief_to_voa_seconds``): to the VOA from that belief
  being stored, i.e. visible to ``GET /robots/{id}/voa``.
- **end-to-end probe latency** (a few robots): from this process publishing a belief to
  ``GET /robots/{id}/voa`` answering with that belief's ``seq`` (polled every 5 ms, after
  0.25 s every 50 ms, so it includes the bus hop, the REST call and the polling period; one
  probe per robot at a time).
- **REST**: ``GET /robots`` (every robot), ``GET /decisions`` (first page) and, as the
  baseline, ``GET /health`` — each at ``--rest-rps`` open-loop (requests leave on schedule
  whatever the answers do; latency counts from the scheduled time) for ``--rest-seconds``
  while the belief load runs.
- **bus baseline**: a bare Zenoh put → subscriber callback through the same router, between
  two sessions of this process, before the load.
- **CPU**: cores used by each process over the load (coordinator, its VOA workers, router,
  this publisher, the REST client), and the machine's load average before and after.
- **/events** (``--sse-clients N``): N clients reading the live event stream for the run, in
  a process of their own (``sse_client.py``): events and bytes each received, streams the
  server ended (drops; they resume with ``Last-Event-ID``), id gaps and resyncs, the
  coordinator's own count of dropped clients, and the belief → stream lag (a belief sent →
  the ``robot`` event carrying it received, robots r0–r9 in every client; the per-robot
  bound ``VOA_EVENTS_ROBOT_HZ`` included) at p50, p99 and max.

The coordinator's summaries cover its whole run, the first table of every robot included.
Targets (``targets`` in ``--json``): ``no_lost_beliefs`` (none lost, rejected, unaccounted or
left without a VOA), ``table_p99_le_250ms``, ``recompute_p99_le_1s``,
``rest_robots_p99_le_20ms``, ``rest_decisions_p99_le_20ms``; a split with no beliefs meets
its target vacuously only if no belief needed it.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import platform
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import numpy as np

    from coordinator.bench.dask_bench import Cluster
    from robots.model.costmap import CostMap
    from robots.model.motion import MotionNoise, Plan
    from robots.model.sensing import Landmarks

#: Kinds of assistance the coordinator may be asked to consider.
KINDS = ("relocation", "localization", "approx_localization")
#: Default noise: the paper's ΔΣ = 0.2 m² per 1 m step, i.e. per metre driven.
NOISE_PER_M = 0.2
#: How long to wait, after the load, for the last beliefs to be scored (s).
DRAIN_S = 60.0


def add_arguments(p: argparse.ArgumentParser) -> None:
    from coordinator.cli.commands import add_noise_arguments

    p.add_argument("--robots", type=int, default=1000, help="simulated robots (default 1000)")
    p.add_argument("--rate", type=float, default=1.0, help="beliefs per robot per s (1)")
    p.add_argument("--duration", type=float, default=30.0, help="seconds of belief load (30)")
    p.add_argument("--rest-rps", type=float, default=200.0, help="REST requests per s (200)")
    p.add_argument("--rest-seconds", type=float, default=5.0, help="seconds per REST endpoint (5)")
    p.add_argument(
        "--map",
        help="cost map: .npy, .csv, ROS .yaml, paper:SEED or floorplan:SEED[:WxH]; random "
        "paths in its free space (overrides --map-size and --path-steps)",
    )
    p.add_argument("--path-length", type=float, help="metres of each plan, with --map (default 20)")
    p.add_argument("--step-length", type=float, help="metres per step, with --map (default 0.25)")
    p.add_argument("--map-size", type=int, default=16, help="cells per side, no --map (16)")
    p.add_argument("--path-steps", type=int, default=10, help="steps per plan, no --map (10)")
    p.add_argument(
        "--kinds",
        default="relocation",
        help="VOA_KINDS: relocation, localization, approx_localization, comma-separated "
        "(relocation)",
    )
    p.add_argument(
        "--landmarks",
        metavar="FILE",
        help="landmarks file with a sensing model, for the coordinator (VOA_LANDMARKS) and "
        "the robots' fixes",
    )
    p.add_argument(
        "--fix-cov",
        metavar="RXX,RXY,RYY",
        help="VOA_FIX_COV: the helper's fix covariance of approx_localization (the default's)",
    )
    add_noise_arguments(p, required=False)
    p.add_argument("--candidates", type=int, default=5, help="VOA_MAX_CANDIDATES (5)")
    p.add_argument(
        "--debounce", type=float, default=0.02, help="VOA_DEBOUNCE_S (0.02, the service default)"
    )
    p.add_argument("--workers", type=int, default=1, help="VOA_WORKERS (1, the service default)")
    p.add_argument(
        "--dask-workers",
        type=int,
        default=0,
        metavar="N",
        help="VOA on a Dask LocalCluster of N worker processes (VOA_DASK_SCHEDULER) instead "
        "of VOA_WORKERS (0: the local pool)",
    )
    p.add_argument(
        "--dask-overhead",
        action="store_true",
        help="no fleet: time chunks through the local pool and a LocalCluster of "
        "--dask-workers (else --workers) workers each (coordinator/bench/dask_bench.py)",
    )
    p.add_argument("--probes", type=int, default=5, help="robots probed end to end (5)")
    p.add_argument(
        "--sse-clients",
        type=int,
        default=0,
        help="clients reading GET /events during the run (0)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the robots' paths (0)")
    p.add_argument(
        "--secure",
        action="store_true",
        help="run the fleet over mTLS with the router's access control (a temporary voa "
        "security init; the bench's robots are one robot process, its baseline's "
        "subscriber the observer)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--verbose", action="store_true", help="echo the children's logs")


class BenchError(ValueError):
    """A setting the bench cannot run; reported in one line (exit 2)."""


@dataclass(frozen=True)
class Setting:
    """What the simulated fleet drives: the map, each robot's plans in order, the noise."""

    cmap: CostMap
    map_spec: str  # what the coordinator is given (--map)
    description: str
    plans: list[list[Plan]]  # per robot, in the order driven
    noise: MotionNoise
    kinds: list[str]
    helper_home: tuple[float, float]  # m, map frame
    #: ``--landmarks``, resolved, and its landmarks in the map's frame (None: none).
    landmarks_path: str | None = None
    landmarks: Landmarks | None = None


def parse_kinds(text: str) -> list[str]:
    """``"relocation,localization"`` → the kinds, each known and named once."""
    kinds = [k.strip() for k in text.split(",") if k.strip()]
    bad = [k for k in kinds if k not in KINDS]
    if not kinds or bad or len(set(kinds)) != len(kinds):
        raise BenchError(
            "--kinds must be relocation, localization, approx_localization or several "
            f"comma-separated, got {text!r}"
        )
    return kinds


def start_steps(robots: int, m: int) -> list[int]:
    """Robot ``i``'s first step, ``⌊i·m/N⌋``: the fleet's plan ends spread over time.  Never
    the last step ``m``: a robot's first belief there gets no table (the engine refuses a
    belief with no step ahead), though one that reaches it on its plan is scored."""
    return [(i * m) // robots for i in range(robots)]


def plans_needed(start: int, beliefs: int, m: int) -> int:
    """Plans of ``m`` steps a robot starting at step ``start`` drives in ``beliefs`` beliefs
    (one per step ``0…m`` of each plan)."""
    return max(1, math.ceil((start + beliefs) / (m + 1)))


def cut_polyline(points: np.ndarray, length: float, pieces: int) -> list[np.ndarray]:
    """``pieces`` consecutive polylines (N_i, 2), each ``length`` long along ``points``
    (which must be at least ``pieces·length`` long), keeping the interior vertices."""
    import numpy as np

    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    out = []
    for j in range(pieces):
        a, b = j * length, (j + 1) * length
        ends = np.stack(
            [np.interp([a, b], arc, points[:, 0]), np.interp([a, b], arc, points[:, 1])], axis=1
        )
        inner = (arc > a) & (arc < b)
        out.append(np.concatenate([ends[:1], points[inner], ends[1:]]))
    return out


def build_setting(args: argparse.Namespace, log: Any = None) -> Setting:
    """The fleet of ``args``: its map, each robot's plans, its noise (BenchError when
    the arguments make no sense)."""
    import numpy as np

    from coordinator.cli.commands import UsageError, noise_of
    from robots.model.costmap import CostMap, MapError
    from robots.model.mapfiles import is_named, load_map
    from robots.model.mapgen import FreeSpace
    from robots.model.motion import ModelError, MotionNoise, Plan
    from robots.model.sensing import load_landmarks

    n, rate = args.robots, args.rate
    kinds = parse_kinds(args.kinds)
    beliefs = max(1, round(rate * args.duration))
    try:
        if args.map is None:
            if args.path_length is not None or args.step_length is not None:
                raise BenchError(
                    "--path-length and --step-length need --map (without it plans have "
                    "--path-steps one-metre steps)"
                )
            size, m = args.map_size, args.path_steps
            if m < 4 or size < m + 6:
                raise BenchError("need --path-steps >= 4 and --map-size >= path-steps + 6")
            cmap = CostMap(np.random.default_rng(0).random((size, size)))
            spec, step = "", 1.0
            firsts = start_steps(n, m)
            plans = []
            for i in range(n):
                # Straight lines of m one-metre steps from 16 start points, there and back.
                a = np.array([2.0 + (i % 4), 2.0 + (i // 4) % 4])
                b = a + np.array([0.8 * m, 0.6 * m])
                count = plans_needed(firsts[i], beliefs, m)
                plans.append(
                    [Plan.from_waypoints([a, b] if j % 2 == 0 else [b, a]) for j in range(count)]
                )
            description = f"map {size}x{size} random (seed 0), straight paths of {m} steps"
        else:
            length = 20.0 if args.path_length is None else args.path_length
            step = 0.25 if args.step_length is None else args.step_length
            if not (length > 0 and step > 0 and math.isfinite(length + step)):
                raise BenchError("--path-length and --step-length must be positive")
            m = max(1, round(length / step))
            if m < 4:
                raise BenchError(f"a plan needs at least 4 steps, got m = {m}")
            spec = args.map if is_named(args.map) else str(Path(args.map).resolve())
            cmap = load_map(spec)
            space = FreeSpace.of(cmap)
            firsts = start_steps(n, m)
            plans = []
            t0 = time.perf_counter()
            for i in range(n):
                count = plans_needed(firsts[i], beliefs, m)
                route = space.path(np.random.default_rng([args.seed, i]), count * length)
                pieces = cut_polyline(route, length, count)
                plans.append([Plan.from_waypoints(w, step) for w in pieces])
                if log is not None and time.perf_counter() - t0 > 10:
                    log(f"paths: {i + 1} of {n} robots")
                    t0 = time.perf_counter()
            ny, nx = cmap.shape
            description = (
                f"map {args.map} ({nx}x{ny} at {cmap.resolution:g} m), random free-space "
                f"paths of {length:g} m at {step:g} m steps (m = {m})"
            )
        noise = noise_of(args, cmap) or MotionNoise.isotropic(NOISE_PER_M * step)
        landmarks_path: str | None = None
        landmarks: Landmarks | None = None
        if getattr(args, "landmarks", None):
            landmarks_path = str(Path(args.landmarks).resolve())
            landmarks = load_landmarks(landmarks_path, cmap)
            if landmarks.sensing is None:
                raise BenchError(
                    f"--landmarks {args.landmarks}: the file has no sensing model (sensing: "
                    "{range, cov}); the bench's robots take the fleet's"
                )
    except (MapError, ModelError, UsageError, OSError) as exc:
        raise BenchError(str(exc)) from None
    ny, nx = cmap.shape
    ox, oy = cmap.origin
    home = (ox + nx * cmap.resolution / 2, oy + ny * cmap.resolution / 2)
    return Setting(cmap, spec, description, plans, noise, kinds, home, landmarks_path, landmarks)


def _noise_text(noise: MotionNoise) -> str:
    q = noise.q
    if noise.is_isotropic:
        return f"ΔΣ {q[0, 0]:g} m²/step"
    if noise.frame == "path":
        return f"path-frame Q along {q[0, 0]:g}, cross {q[1, 1]:g} m²/step"
    return f"world Q [{q[0, 0]:g}, {q[0, 1]:g}; {q[1, 1]:g}] m²/step"


def plan_message(rid: str, plan_id: str, plan: Plan, noise: MotionNoise, speed: float) -> bytes:
    """The wire form (voa.plan/1) of one plan; floats as ``repr`` (exact round trip), so the
    coordinator rebuilds the very same steps and predicted covariances."""
    q = noise.q
    doc = {
        "schema": "voa.plan/1",
        "robot_id": rid,
        "plan_id": plan_id,
        "waypoints": [[float(x), float(y)] for x, y in plan.waypoints],
        "step_length": plan.step_length,
        "noise": {"frame": noise.frame, "q": [[float(v) for v in row] for row in q]},
        "speed": speed,
    }
    return json.dumps(doc).encode()


def predicted_beliefs(
    plan: Plan, noise: MotionNoise, landmarks: Landmarks | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """The covariances a robot on ``plan`` reports at steps 0…m from Σ_0 = 0, and which
    steps have a fix: §3's ``Σ_k``, or with ``landmarks`` (their own sensing) §11's
    ``P_k``, the covariance after step k's fix."""
    import numpy as np

    from robots.model.motion import belief_covariances, step_covariances
    from robots.model.sensing import plan_fixes, predict

    fixes = None if landmarks is None else plan_fixes(plan, landmarks, landmarks.sensing)
    if fixes is None:
        return belief_covariances(plan, noise), np.zeros(plan.m + 1, dtype=bool)
    return predict(step_covariances(plan, noise), fixes, 0, np.zeros((2, 2)))[1], fixes.steps


def robot_schedule(
    rid: str,
    plans: list[Plan],
    noise: MotionNoise,
    first: int,
    beliefs: int,
    rate: float,
    landmarks: Landmarks | None = None,
) -> list[tuple[bytes | None, bytes]]:
    """Robot ``rid``'s ``beliefs`` messages in order: (a new plan to publish first or None,
    the belief).  It starts at step ``first`` of ``plans[0]``, one step per belief, each
    plan's steps 0…m, then the next plan; the belief at step k is ``N(p_k, Σ_k)`` with the
    model's predicted ``Σ_k`` (Σ_0 = 0; with ``landmarks`` the post-fix ``P_k``, and
    ``fixed`` at a fixed step); seq counts on across plans."""
    speed = plans[0].step_length * rate
    out: list[tuple[bytes | None, bytes]] = []
    j, k = 0, first
    covs, fixed = predicted_beliefs(plans[0], noise, landmarks)
    for seq in range(beliefs):
        new_plan = None
        if k > plans[j].m:
            j, k = j + 1, 0
            covs, fixed = predicted_beliefs(plans[j], noise, landmarks)
            new_plan = plan_message(rid, f"lb-{rid}-{j}", plans[j], noise, speed)
        cov = covs[k]
        belief = {
            "schema": "voa.belief/1",
            "robot_id": rid,
            "plan_id": f"lb-{rid}-{j}",
            "seq": seq,
            "stamp": seq / rate,
            "step": k,
            "mean": [float(v) for v in plans[j].points[k]],
            "cov": [[float(cov[0, 0]), float(cov[0, 1])], [float(cov[1, 0]), float(cov[1, 1])]],
        }
        if fixed[k]:
            belief["fixed"] = True
        out.append((new_plan, json.dumps(belief).encode()))
        k += 1
    return out


def _pct(values: list[float], q: float) -> float:
    """Nearest-rank percentile in ms (NaN when empty)."""
    if not values:
        return float("nan")
    data = sorted(values)
    return 1000 * data[min(len(data) - 1, max(0, int(q * len(data) + 0.5) - 1))]


def viewer_token(db: Path) -> str:
    """A viewer token in the benchmark coordinator's database, made before it starts (as
    ``voa token create --role viewer`` would): the REST probes and load present it."""
    from coordinator.service.store import Store
    from coordinator.service.tokens import TokenRepository

    with Store(db) as store:
        return TokenRepository(store).create("viewer", "voa load-bench")[1]


def _metrics(url: str, headers: dict[str, str], timeout: float = 5.0) -> dict[str, float]:
    import httpx

    out: dict[str, float] = {}
    response = httpx.get(f"{url}/metrics", headers=headers, timeout=timeout)
    response.raise_for_status()
    for line in response.text.splitlines():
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


def _bus_baseline(bus: Any, other_bus: Any, key: str, n: int = 300, hz: float = 200.0) -> Any:
    """Bare put → subscriber callback latencies (s) between two sessions via the router:
    ``bus`` puts on ``key``, a session of ``other_bus`` (BusSettings) subscribes."""
    from robots.wire.bus import open_session

    got: dict[int, float] = {}
    done = threading.Event()

    def on_ping(sample: Any) -> None:
        t = time.perf_counter()
        i = int(sample.payload.to_bytes()[:8])
        got[i] = t
        if len(got) >= n:
            done.set()

    sent: dict[int, float] = {}
    with open_session(other_bus) as other:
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


#: With ``--secure``: the robot process the bench's robots belong to, and its baseline's robot.
BENCH_PROCESS = "bench"
PING_ROBOT = "bench-ping"


def _security_dir(tmp: Path, keys: Any, robots: int) -> Path:
    """A security directory for the bench's fleet: robots r0… and the ping robot in one robot
    process."""
    from coordinator.cli.security import init_directory
    from robots.wire.security import RobotProcess

    ids = ",".join([*(f"r{i}" for i in range(robots)), PING_ROBOT])
    folder = tmp / "security"
    init_directory(
        folder,
        [RobotProcess.parse(f"{BENCH_PROCESS}={ids}")],
        hosts=["127.0.0.1"],
        keys=keys,
        days=2,
        router_dir=None,
        force=False,
    )
    return folder


def run(args: argparse.Namespace) -> int:
    def log(msg: str) -> None:
        print(f"load-bench: {msg}", file=sys.stderr, flush=True)

    if args.robots < 1 or not args.rate > 0 or not args.duration > 0 or not args.rest_rps > 0:
        print(
            "voa: error: --robots, --rate, --duration and --rest-rps must be positive",
            file=sys.stderr,
        )
        return 2
    if args.sse_clients < 0 or args.dask_workers < 0:
        print("voa: error: --sse-clients and --dask-workers must not be negative", file=sys.stderr)
        return 2
    if args.dask_overhead:
        from coordinator.bench.dask_bench import overhead

        return overhead(args)
    try:
        setting = build_setting(args, log)
    except BenchError as exc:
        print(f"voa: error: {exc}", file=sys.stderr)
        return 2
    with contextlib.ExitStack() as stack:
        tmp = stack.enter_context(tempfile.TemporaryDirectory(prefix="voa-loadbench-"))
        cluster = None
        if args.dask_workers:
            from coordinator.bench.dask_bench import local_cluster

            log(f"Dask LocalCluster of {args.dask_workers} workers")
            cluster = stack.enter_context(local_cluster(args.dask_workers))
        return _run(args, setting, Path(tmp), log, cluster)


def _run(
    args: argparse.Namespace, setting: Setting, tmp: Path, log: Any, cluster: Cluster | None
) -> int:
    import httpx
    import numpy as np

    from coordinator.bench.rest_client import PROBE_TIMEOUT_S, RestLoad
    from coordinator.bench.sse_client import READERS_NICE, SseClients
    from coordinator.cli.launcher import Launcher, free_port, wait_for_port, wait_until
    from coordinator.settings import CoordinatorSettings
    from robots.wire.bus import BusOptions, BusSettings, open_session
    from robots.wire.protocol import Keys, encoding_of
    from robots.wire.security import OBSERVER, robots_identity

    n, rate = args.robots, args.rate
    map_spec = setting.map_spec
    if not map_spec:
        map_path = tmp / "map.npy"
        np.save(map_path, setting.cmap.values)
        map_spec = str(map_path)
    fleet = f"loadbench/p{os.getpid()}"
    keys = Keys(fleet)
    zport, aport = free_port(), free_port()
    scheme = "tls" if args.secure else "tcp"
    endpoint, url = f"{scheme}/127.0.0.1:{zport}", f"http://127.0.0.1:{aport}"
    secured = _security_dir(tmp, keys, args.robots) if args.secure else None
    security = ["--security", str(secured)] if secured else []

    def session(identity: str) -> BusSettings:
        if secured is None:
            return BusSettings(connect=(endpoint,), fleet=fleet)
        options = BusOptions(connect=[endpoint], fleet=fleet, security=str(secured))
        return options.bus(identity=identity)

    kinds = ",".join(setting.kinds)
    env = {
        "VOA_MAX_CANDIDATES": str(args.candidates),
        "VOA_DEBOUNCE_S": str(args.debounce),
        "VOA_WORKERS": str(args.workers),
        "VOA_HELPER_HOME": "{},{}".format(*setting.helper_home),
        "VOA_HELPER_SPEED": "10",
        "VOA_THRESHOLD": "0",
        "VOA_NORMALISATION": "path_length",
        "VOA_KINDS": kinds,
    }
    if getattr(args, "fix_cov", None):
        env["VOA_FIX_COV"] = args.fix_cov
    pool = f"VOA_WORKERS={args.workers}"
    if cluster is not None:
        env["VOA_DASK_SCHEDULER"] = cluster.address
        pool = f"VOA_DASK_SCHEDULER=LocalCluster of {args.dask_workers} workers"
    m = setting.plans[0][0].m
    described = (
        f"{n} robots at {rate:g} Hz for {args.duration:g} s; {setting.description}, "
        f"{_noise_text(setting.noise)}, VOA_KINDS={kinds}, VOA_MAX_CANDIDATES={args.candidates}"
        f", VOA_DEBOUNCE_S={args.debounce:g}, {pool}; REST {args.rest_rps:g} rps"
        + (
            f"; {len(setting.landmarks.points)} landmarks ({setting.landmarks_path})"
            if setting.landmarks is not None
            else ""
        )
        + (
            f"; {args.sse_clients} /events clients (nice {READERS_NICE}), VOA_EVENTS_WAKE_S="
            + os.environ.get(
                "VOA_EVENTS_WAKE_S", str(CoordinatorSettings.model_fields["events_wake_s"].default)
            )
            if args.sse_clients
            else ""
        )
        + ("; bus over mTLS with access control" if secured else "")
    )
    beliefs_each = max(1, round(rate * args.duration))
    firsts = start_steps(n, m)
    log(f"building {n * beliefs_each} beliefs")
    schedules = [
        robot_schedule(
            f"r{i}",
            setting.plans[i],
            setting.noise,
            firsts[i],
            beliefs_each,
            rate,
            setting.landmarks,
        )
        for i in range(n)
    ]
    speed = setting.plans[0][0].step_length * rate
    plans: dict[str, bytes] = {
        f"r{i}": plan_message(f"r{i}", f"lb-r{i}-0", setting.plans[i][0], setting.noise, speed)
        for i in range(n)
    }
    doc: dict[str, Any] = {
        "setting": described,
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, "
        f"Python {platform.python_version()}",
        "load_average_before": list(os.getloadavg()),
        "robots": n,
        "rate": rate,
        "duration_s": args.duration,
        "map": args.map or f"random {args.map_size}x{args.map_size}",
        "map_cells": list(setting.cmap.shape),
        "resolution_m": setting.cmap.resolution,
        "path_length_m": setting.plans[0][0].length,
        "step_length_m": setting.plans[0][0].step_length,
        "path_steps": m,
        "kinds": setting.kinds,
        "landmarks": setting.landmarks_path,
        "noise_q": setting.noise.q.tolist(),
        "noise_frame": setting.noise.frame,
        "max_candidates": args.candidates,
        "debounce_s": args.debounce,
        "workers": args.workers,
        "dask_workers": args.dask_workers,
        "sse_clients": args.sse_clients,
    }
    token = viewer_token(tmp / "voa.db")
    headers = {"Authorization": f"Bearer {token}"}
    with Launcher(echo=sys.stderr if args.verbose else None, env=env) as fleet_procs:
        log(f"router on {endpoint}, coordinator on {url}")
        router = fleet_procs.start("router", "router", "--listen", endpoint, *security)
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
            map_spec,
            *(("--landmarks", setting.landmarks_path) if setting.landmarks_path else ()),
            *security,
        )

        def healthy() -> bool:
            try:
                return bool(httpx.get(f"{url}/health", timeout=1).json().get("ok"))
            except (httpx.HTTPError, ValueError):
                return False

        if not wait_until(healthy, 60):
            log("the coordinator did not become healthy")
            print("\n".join(coord.lines[-20:]), file=sys.stderr)
            return 1

        with open_session(session(robots_identity(BENCH_PROCESS))) as bus:
            log("bus baseline: bare put → subscriber via the router")
            # Secured, the bench's robot process may put only its robots' keys: it pings on
            # a robot of its own that the coordinator knows nothing of.
            ping = keys.truth(PING_ROBOT) if secured else f"{fleet}/bench/ping"
            bus_lat, bus_lost = _bus_baseline(bus, session(OBSERVER), ping)

            def on_plan_query(query: Any) -> None:
                rid = keys.robot_of(str(query.key_expr))
                if rid in plans:
                    query.reply(keys.plan(rid), plans[rid], encoding=encoding_of("voa.plan/1"))

            bus.queryable(keys.all_plans(), on_plan_query)
            log(f"declaring {n} robots")
            pubs, plan_pubs = [], []
            for i in range(n):
                rid = f"r{i}"
                bus.token(keys.alive_robot(rid))
                plan_pubs.append(bus.publisher(keys.plan(rid), encoding_of("voa.plan/1")))
                plan_pubs[i].put(plans[rid])
                pubs.append(bus.publisher(keys.belief(rid), encoding_of("voa.belief/1")))

            def fleet_known() -> bool:
                try:
                    mm = _metrics(url, headers)
                except httpx.HTTPError:
                    return False
                return bool(
                    mm.get("voa_robots_online", 0) >= n
                    and httpx.get(f"{url}/robots", headers=headers, timeout=10).json()["total"] >= n
                )

            if not wait_until(fleet_known, 60, interval=0.5):
                log("the coordinator did not see every robot online with its plan")
                return 1

            probes = {f"r{i}" for i in range(0, n, max(1, n // max(1, args.probes)))}
            probes = set(sorted(probes, key=lambda r: int(r[1:]))[: args.probes])
            total = n * beliefs_each
            interval = 1.0 / (n * rate)
            stats = {"sent": 0, "plans": n, "max_lag": 0.0}
            if args.sse_clients:
                log(f"attaching {args.sse_clients} /events clients")
            sse_cm = SseClients(url, token, args.sse_clients) if args.sse_clients else None
            with RestLoad(url, token) as rest, sse_cm or contextlib.nullcontext() as sse:
                # (time from the start in s, robot, seq); a new plan goes half a period
                # before its first belief: the coordinator's subscribers run on several
                # threads, so a belief sent right after its plan can overtake it.
                events: list[tuple[float, int, int]] = []
                for k in range(total):
                    i, seq = k % n, k // n
                    events.append((k * interval, i, seq))
                    if schedules[i][seq][0] is not None:
                        events.append((max(0.0, k * interval - 0.5 / rate), i, -1 - seq))
                events.sort()

                def publish() -> None:
                    t0 = time.perf_counter()
                    if sse is not None:
                        sse.schedule(t0, n, interval)
                    for at, i, seq in events:
                        delay = t0 + at - time.perf_counter()
                        if delay > 0:
                            time.sleep(delay)
                        else:
                            stats["max_lag"] = max(stats["max_lag"], -delay)
                        rid = f"r{i}"
                        if seq < 0:
                            new_plan = schedules[i][-1 - seq][0]
                            assert new_plan is not None
                            plans[rid] = new_plan
                            plan_pubs[i].put(new_plan)
                            stats["plans"] += 1
                            continue
                        payload = schedules[i][seq][1]
                        t_sent = time.perf_counter()
                        pubs[i].put(payload)
                        stats["sent"] += 1
                        if rid in probes:
                            rest.probe(rid, seq, t_sent)

                # The local pool's workers are the coordinator's children; a cluster's, ours.
                workers = _children(coord.proc.pid) if cluster is None else cluster.pids

                def cpu() -> dict[str, float]:
                    return {
                        "coordinator": _cpu_s(coord.proc.pid),
                        "voa_workers": sum(_cpu_s(w) for w in workers),
                        "router": _cpu_s(router.proc.pid),
                        "load_bench": _cpu_s(os.getpid()),
                        "rest_client": _cpu_s(rest.pid),
                    } | ({"sse_clients": _cpu_s(sse.pid)} if sse is not None else {})

                mm0 = _metrics(url, headers)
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
                doc["load_average_after"] = list(os.getloadavg())
                probe_lat, probe_missed, probe_skipped = rest.probes(PROBE_TIMEOUT_S + 1)
                sent = stats["sent"]

                def settled() -> bool:
                    """Every belief counted, and each accepted one scored or superseded."""
                    try:
                        mm = _metrics(url, headers)
                    except httpx.HTTPError:
                        return False
                    return _accounting(mm)["unaccounted"] <= 0 and (
                        mm.get('voa_messages_total{kind="belief"}', 0) >= sent
                    )

                log("draining")
                t_drain = time.perf_counter()
                wait_until(settled, DRAIN_S, interval=0.25)
                doc["drain_s"] = time.perf_counter() - t_drain
                time.sleep(1.0)  # the last decision cycle (at most IDLE_DECIDE_S) runs
                mm = _metrics(url, headers, timeout=30)
                sse_res = sse.results() if sse is not None else None
        if coord.proc.poll() is not None:
            log("the coordinator died during the run")
            return 1

    acc = _accounting(mm)
    bus_p50, bus_p99 = _pct(bus_lat, 0.5), _pct(bus_lat, 0.99)

    def q(name: str, quantile: str) -> float:
        return 1000 * mm.get(f'{name}{{quantile="{quantile}"}}', float("nan"))

    def delta(name: str) -> float:
        return mm.get(name, 0.0) - mm0.get(name, 0.0)

    voa_n = mm.get("voa_computation_seconds_count", 0)
    computations = {
        k.split('reason="')[1].rstrip('"}'): int(v)
        for k, v in mm.items()
        if k.startswith("voa_table_computations_total{")
    }
    scored = acc["decision_table_n"] + acc["decision_recompute_n"]
    doc.update(acc)
    doc.update(
        sent=sent,
        lost=sent - acc["accounted"],
        plans_started=stats["plans"],
        publisher_max_lag_ms=1000 * stats["max_lag"],
        decision_table_p50_ms=q("voa_belief_to_decision_table_seconds", "0.5"),
        decision_table_p99_ms=q("voa_belief_to_decision_table_seconds", "0.99"),
        decision_recompute_p50_ms=q("voa_belief_to_decision_recompute_seconds", "0.5"),
        decision_recompute_p99_ms=q("voa_belief_to_decision_recompute_seconds", "0.99"),
        decision_table_share=acc["decision_table_n"] / scored if scored else float("nan"),
        decision_recompute_share=acc["decision_recompute_n"] / scored if scored else float("nan"),
        table_hits=int(mm.get("voa_table_hits_total", 0)),
        table_computations=computations,
        table_fills=int(mm.get("voa_table_fills_total", 0)),
        table_hit_rate=mm.get("voa_table_hits_total", 0) / max(1, acc["accepted"]),
        table_hits_during_load=int(delta("voa_table_hits_total")),
        latency_p50_ms=q("voa_belief_to_voa_seconds", "0.5"),
        latency_p90_ms=q("voa_belief_to_voa_seconds", "0.9"),
        latency_p99_ms=q("voa_belief_to_voa_seconds", "0.99"),
        latency_p999_ms=q("voa_belief_to_voa_seconds", "0.999"),
        e2e_probe_n=len(probe_lat),
        e2e_probe_missed=probe_missed,
        e2e_probe_skipped=probe_skipped,
        e2e_probe_p50_ms=_pct(probe_lat, 0.5),
        e2e_probe_p99_ms=_pct(probe_lat, 0.99),
        voa_computations=int(voa_n),
        voa_compute_mean_ms=1000 * mm.get("voa_computation_seconds_sum", 0) / max(1, voa_n),
        voa_compute_errors=int(mm.get("voa_compute_errors_total", 0)),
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
        "decision_table_p99_vs_bus_p99": doc["decision_table_p99_ms"] / bus_p99,
        "decision_recompute_p99_vs_bus_p99": doc["decision_recompute_p99_ms"] / bus_p99,
        "latency_p99_vs_bus_p99": doc["latency_p99_ms"] / bus_p99,
        "e2e_probe_p99_vs_bus_p99": doc["e2e_probe_p99_ms"] / bus_p99,
        "rest_robots_p99_vs_health_p99": doc["rest_robots_p99_ms"] / health99,
        "rest_decisions_p99_vs_health_p99": doc["rest_decisions_p99_ms"] / health99,
    }
    if sse_res is not None:
        doc.update(_sse_figures(sse_res, mm))
    doc["targets"] = targets(doc)
    if args.json:
        print(json.dumps(doc, allow_nan=True))
    else:
        _table(doc)
    return 0


def _sse_figures(res: dict[str, Any], mm: dict[str, float]) -> dict[str, Any]:
    """The /events clients' figures (``coordinator/bench/sse_client.py``) and the stream's
    own counters from /metrics."""
    clients, lags = res["clients"], res["lags"]
    published = {
        k.split('event="')[1].rstrip('"}'): int(v)
        for k, v in mm.items()
        if k.startswith("voa_events_published_total{")
    }
    return {
        "sse_events_per_client": [c["events"] for c in clients],
        "sse_bytes_per_client": [c["bytes"] for c in clients],
        "sse_by_event": [c["by_event"] for c in clients],
        "sse_drops": sum(c["drops"] for c in clients),
        "sse_gaps": sum(c["gaps"] for c in clients),
        "sse_resyncs": sum(c["resyncs"] for c in clients),
        "sse_errors": sum(c["errors"] for c in clients),
        "sse_clients_dropped": int(mm.get("voa_event_clients_dropped_total", 0)),
        "sse_events_published": published,
        "sse_lag_n": len(lags),
        "sse_lag_p50_ms": _pct(lags, 0.5),
        "sse_lag_p99_ms": _pct(lags, 0.99),
        "sse_lag_max_ms": 1000 * max(lags) if lags else float("nan"),
    }


def _accounting(mm: dict[str, float]) -> dict[str, Any]:
    """Where the beliefs went, from one /metrics reading: counted (accepted or rejected),
    rejected by reason, scored into a decision cycle by path, superseded, and the rest."""
    counted = int(mm.get('voa_messages_total{kind="belief"}', 0))
    rejected = {
        k.split('reason="')[1].rstrip('"}'): int(v)
        for k, v in mm.items()
        if k.startswith('voa_messages_rejected_total{kind="belief"')
    }
    accepted = counted - sum(rejected.values())
    superseded = int(mm.get("voa_beliefs_superseded_total", 0))
    timed = int(mm.get("voa_belief_to_voa_seconds_count", 0))
    table_n = int(mm.get("voa_belief_to_decision_table_seconds_count", 0))
    recompute_n = int(mm.get("voa_belief_to_decision_recompute_seconds_count", 0))
    return {
        "accounted": counted,
        "rejected": rejected,
        "accepted": accepted,
        "timed": timed,
        "superseded": superseded,
        "untimed": accepted - timed - superseded,
        "decision_table_n": table_n,
        "decision_recompute_n": recompute_n,
        "unaccounted": accepted - table_n - recompute_n - superseded,
    }


def targets(d: dict[str, Any]) -> dict[str, bool]:
    """The issue's targets for one run's figures (a NaN percentile — no belief took that
    path — meets its target only when no belief was left unaccounted)."""
    complete = (
        d["lost"] == 0
        and not d["rejected"]
        and d["untimed"] <= 0
        and d["unaccounted"] <= 0
        and d["sent"] > 0
    )

    def within(value: float, bound: float) -> bool:
        return value <= bound if math.isfinite(value) else complete

    return {
        "no_lost_beliefs": complete,
        "table_p99_le_250ms": within(d["decision_table_p99_ms"], 250),
        "recompute_p99_le_1s": within(d["decision_recompute_p99_ms"], 1000),
        "rest_robots_p99_le_20ms": d["rest_robots_p99_ms"] <= 20,
        "rest_decisions_p99_le_20ms": d["rest_decisions_p99_ms"] <= 20,
    }


def _table(d: dict[str, Any]) -> None:
    r = d["ratios"]
    tshare, rshare = d["decision_table_share"], d["decision_recompute_share"]
    rows = [
        (
            f"belief → decision p50, table ({100 * tshare:.1f}%)",
            d["decision_table_p50_ms"],
            d["baseline_bus_p50_ms"],
            None,
        ),
        (
            f"belief → decision p99, table ({100 * tshare:.1f}%)",
            d["decision_table_p99_ms"],
            d["baseline_bus_p99_ms"],
            r["decision_table_p99_vs_bus_p99"],
        ),
        (
            f"belief → decision p50, recompute ({100 * rshare:.1f}%)",
            d["decision_recompute_p50_ms"],
            d["baseline_bus_p50_ms"],
            None,
        ),
        (
            f"belief → decision p99, recompute ({100 * rshare:.1f}%)",
            d["decision_recompute_p99_ms"],
            d["baseline_bus_p99_ms"],
            r["decision_recompute_p99_vs_bus_p99"],
        ),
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
    before = ", ".join(f"{v:.2f}" for v in d["load_average_before"])
    after = ", ".join(f"{v:.2f}" for v in d["load_average_after"])
    print(f"{d['setting']}\n{d['machine']}; load average before {before}, after {after}")
    print(f"{'figure':<46}{'ms':>11}{'baseline ms':>14}{'ratio':>10}")
    for name, v, b, ratio in rows:
        rt = f"{ratio:>9.1f}×" if ratio is not None else f"{'':>10}"
        print(f"{name:<46}{v:>11.2f}{b:>14.2f}{rt}")
    print(
        "(baselines: bare Zenoh put → subscriber via the router, idle; GET /health at the same "
        "rate under the same load)"
    )
    print(
        f"beliefs: sent {d['sent']}, counted {d['accounted']}, lost {d['lost']}, rejected "
        f"{sum(d['rejected'].values())} {d['rejected'] or ''}, to a decision "
        f"{d['decision_table_n']} from a table + {d['decision_recompute_n']} recomputed, "
        f"superseded {d['superseded']}, unaccounted {d['unaccounted']} (without a VOA "
        f"{d['untimed']}); plans started {d['plans_started']}; drained in {d['drain_s']:.1f} s"
    )
    comps = ", ".join(f"{k} {v}" for k, v in sorted(d["table_computations"].items())) or "none"
    print(
        f"tables: hit rate {100 * d['table_hit_rate']:.1f}% ({d['table_hits']} hits of "
        f"{d['accepted']} beliefs), computed {sum(d['table_computations'].values())} ({comps}), "
        f"fill pieces {d['table_fills']}; engine calls {d['voa_computations']}, mean "
        f"{d['voa_compute_mean_ms']:.1f} ms, errors {d['voa_compute_errors']}; decisions "
        f"{d['decisions']}"
    )
    print(
        "CPU cores used: "
        + ", ".join(f"{k} {v:.2f}" for k, v in d["cpu_cores"].items())
        + f"; publisher max lag {d['publisher_max_lag_ms']:.1f} ms"
    )
    p50, p99 = d["e2e_probe_p50_ms"], d["e2e_probe_p99_ms"]
    print(
        f"probes: {d['e2e_probe_n']} (missed {d['e2e_probe_missed']}, skipped "
        f"{d['e2e_probe_skipped']} while their robot's last was out), "
        f"p50 {p50:.1f} ms, p99 {p99:.1f} ms"
    )
    if d["sse_clients"]:
        per = d["sse_events_per_client"]
        print(
            f"/events: {d['sse_clients']} clients, events each min {min(per)} max {max(per)} "
            f"(published {sum(d['sse_events_published'].values())}: "
            + ", ".join(f"{k} {v}" for k, v in sorted(d["sse_events_published"].items()))
            + f"); drops {d['sse_drops']} (server {d['sse_clients_dropped']}), gaps "
            f"{d['sse_gaps']}, resyncs {d['sse_resyncs']}, errors {d['sse_errors']}; belief → "
            f"stream lag p50 {d['sse_lag_p50_ms']:.1f} ms, p99 {d['sse_lag_p99_ms']:.1f} ms, "
            f"max {d['sse_lag_max_ms']:.1f} ms ({d['sse_lag_n']} belief events of r0–r9)"
        )
    print(
        "targets: "
        + ", ".join(f"{k} {'met' if ok else 'NOT met'}" for k, ok in d["targets"].items())
    )
