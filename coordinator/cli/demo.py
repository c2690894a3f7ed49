"""``voa demo``: the whole fleet on this machine with embedded defaults — a Zenoh router, a
robot process with a few robots, SITL-style drones, and the coordinator with its REST
API — all on loopback, with the bundled paper map.  Prints the API URL, the web console's and
an operator token (made in the demo's database before the coordinator starts; the demo reads
the API with it too), runs until Ctrl-C or ``--duration`` seconds, then stops every process and
prints what the coordinator decided.
The coordinator flies the drones (one ``--mavlink`` each), so decisions go on to ``completed``.

``--drones K`` (default 2, 1..254) starts K drone-sims, each on its own loopback port with
MAVLink system id 1..K and its own home: drone 1 at map point (0, 0), where the coordinator's
default ``--map-origin`` lies, the others spread over the map (near its far corner, its other
two corners, its centre, then a Halton sequence over it; :func:`home_points`).  The end
summary counts each drone's decisions when the coordinator says which drone flew them.

``--map FILE|example:NAME|floorplan:SEED[:WxH]|paper:SEED`` runs the fleet on that map instead: the
coordinator and the robots load the same spec, each robot drives a random waypoint path of
``--path-length`` metres inside the map's free space (``robots.sim.scenario.free_space_scenario``,
written to a scenario file the robot process reads) at ``--step-length`` metres per step with
the paper's noise per metre, and both kinds of assistance are on unless ``--kinds`` says
otherwise.

``--landmarks FILE`` gives the robots and the coordinator the same landmarks file (YAML or JSON,
docs/model.md §11, positions in the map file's frame): robots take a fix near a landmark and the
coordinator's VOA predicts them; ``--fix-cov RXX,RXY,RYY`` is the drone's fix covariance for
approx_localization (§12, m², map file's frame; put that kind in ``--kinds``).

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
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from drone.frames import Geodetic
    from robots.model.costmap import CostMap
    from robots.sim.scenario import Scenario

#: The paper's map for seed 0, shipped inside the package: found from any directory and from an
#: installed wheel.
MAP = "example:paper_map_seed0"
#: One MAVLink system id per drone, 1..K, and system ids end at 254.
MAX_DRONES = 254
#: How far inside the map's edges the spread homes lie, as a fraction of its width and height
#: (strictly inside: a point on the far edge is off the grid).
HOME_INSET = 0.05
#: Where drones 2, 3, 4, 5 wait, as fractions of the map's (inset) extent: near the corner
#: opposite map point (0, 0), the other two corners, the centre.
SPREAD = ((1.0, 1.0), (1.0, 0.0), (0.0, 1.0), (0.5, 0.5))


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--api-port", type=int, default=8080, help="REST port (default 8080)")
    p.add_argument("--robots", type=int, default=3, help="number of robots (default 3)")
    p.add_argument(
        "--drones",
        type=int,
        default=2,
        help=f"number of drones, 1..{MAX_DRONES}, each with its own home on the map (default 2)",
    )
    p.add_argument("--duration", type=float, help="stop after this many seconds (default: Ctrl-C)")
    p.add_argument("--seed", type=int, default=0, help="seed of the robots' missions")
    p.add_argument("--time-scale", type=float, default=10.0, help="simulated s per wall s")
    p.add_argument("--db", help="decision store (default: a temporary file)")
    p.add_argument(
        "--map",
        help="run on this map: a file, example:NAME, floorplan:SEED[:WxH] or paper:SEED, robots "
        "on random paths inside its free space (default: example:paper_map_seed0, the bundled "
        "paper map, with the paper's paths)",
    )
    p.add_argument(
        "--path-length", type=float, default=20.0, help="with --map: metres per robot path (20)"
    )
    p.add_argument(
        "--step-length",
        type=float,
        help="with --map: metres per step (default: 0.25, or the map's resolution if coarser)",
    )
    p.add_argument(
        "--kinds",
        help="assistance kinds (default relocation,localization with --map; relocation on the "
        "bundled map, where localization VOA costs longer than the missions at time scale 10)",
    )
    p.add_argument(
        "--landmarks",
        metavar="FILE",
        help="landmarks file (YAML or JSON: landmarks [{x, y}] in the map file's frame and "
        "sensing {range, cov}) given to the robots (voa robot --landmarks: they take fixes near "
        "the landmarks) and to the coordinator (voa coordinator --landmarks: its VOA predicts "
        "them); docs/model.md §11",
    )
    p.add_argument(
        "--fix-cov",
        metavar="RXX,RXY,RYY",
        help="the drone's fix covariance R_h (m², map file's frame) for approx_localization, "
        "given to the coordinator (voa coordinator --fix-cov; default 0: an exact fix); that "
        "kind must be in --kinds, e.g. --kinds relocation,approx_localization (§12)",
    )
    p.add_argument(
        "--compare",
        action="store_true",
        help="also run the missions unassisted and print the realised cost reduction",
    )


def run(args: argparse.Namespace) -> int:
    if not 1 <= args.drones <= MAX_DRONES:
        print(
            f"voa: error: --drones must be between 1 and {MAX_DRONES} (one MAVLink system id "
            f"each), got {args.drones}",
            file=sys.stderr,
        )
        return 2
    if (
        args.robots < 1
        or args.time_scale <= 0
        or (args.duration is not None and args.duration <= 0)
    ):
        print("voa: error: --robots, --time-scale and --duration must be positive", file=sys.stderr)
        return 2
    kinds = demo_kinds(args)
    try:
        check_landmark_options(args, kinds)
    except ValueError as exc:  # LandmarkError
        print(f"voa: error: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    with tempfile.TemporaryDirectory(prefix="voa-demo-") as tmp:
        try:
            fleet_map = _fleet_map(args, Path(tmp))
        except ValueError as exc:  # MapError, ScenarioError, ModelError
            print(f"voa: error: {exc}", file=sys.stderr)
            return 2
        return _run_fleet(args, Path(tmp), fleet_map, kinds, stop)


def demo_kinds(args: argparse.Namespace) -> str:
    """``--kinds``, else both kinds on a ``--map`` and relocation alone on the bundled map
    (whose missions at time scale 10 end before a localization VOA would)."""
    return str(args.kinds or ("relocation,localization" if args.map else "relocation"))


def check_landmark_options(args: argparse.Namespace, kinds: str) -> None:
    """Refuse a bad ``--landmarks`` file or ``--fix-cov`` here, before any process starts
    (LandmarkError naming it), and make the file's path absolute for the children."""
    from robots.model.sensing import as_cov, load_landmarks

    if args.landmarks:
        args.landmarks = str(Path(args.landmarks).resolve())
        load_landmarks(args.landmarks)
    if args.fix_cov is not None:
        try:
            values = [float(v) for v in args.fix_cov.split(",")]
        except ValueError:
            values = []
        if len(values) != 3:
            raise ValueError(f"--fix-cov takes RXX,RXY,RYY (three numbers), got {args.fix_cov!r}")
        as_cov(values, "--fix-cov")
        if "approx_localization" not in kinds.split(","):
            print(
                "voa: warning: --fix-cov is for approx_localization, which is not in --kinds "
                f"({kinds})",
                file=sys.stderr,
            )


def coordinator_args(
    args: argparse.Namespace,
    fleet_map: _FleetMap,
    kinds: str,
    endpoint: str,
    mavlinks: Sequence[str],
    db: str,
) -> list[str]:
    """The ``voa coordinator`` arguments of the demo's coordinator: one ``--mavlink`` per
    drone, in the drones' order (the coordinator names them d1, d2, … in that order)."""
    out = ["--connect", endpoint, "--api-port", str(args.api_port), "--db", db]
    out += ["--map", fleet_map.spec]
    for url in mavlinks:
        out += ["--mavlink", url]
    out += ["--kinds", kinds]
    if args.landmarks:
        out += ["--landmarks", args.landmarks]
    if args.fix_cov is not None:
        out += ["--fix-cov", args.fix_cov]
    return out


def robot_args(args: argparse.Namespace, fleet_map: _FleetMap, endpoint: str) -> list[str]:
    """The ``voa robot`` arguments of the demo's robot process."""
    out = [
        "--connect",
        endpoint,
        *fleet_map.robot_args,
        "--seed",
        str(args.seed),
        "--time-scale",
        str(args.time_scale),
    ]
    if args.landmarks:
        out += ["--landmarks", args.landmarks]
    return out


@dataclass(frozen=True)
class DemoDrone:
    """One ``voa drone-sim`` of the demo: its launcher name, MAVLink system id, loopback port
    and home."""

    name: str
    sysid: int
    port: int
    home: Geodetic

    @property
    def link(self) -> str:
        """The coordinator's ``--mavlink`` to this drone."""
        return f"tcp:127.0.0.1:{self.port}"

    def sim_args(self, time_scale: float) -> list[str]:
        """The ``voa drone-sim`` arguments of this drone (the home at full precision)."""
        home = self.home
        return [
            *("--mavlink", f"tcpin:127.0.0.1:{self.port}"),
            *("--sysid", str(self.sysid)),
            *("--home", f"{home.lat_deg!r},{home.lon_deg!r},{home.alt_m!r}"),
            *("--time-scale", str(time_scale)),
        ]


def demo_drones(cmap: CostMap, ports: Sequence[int]) -> list[DemoDrone]:
    """One drone per port, system ids 1, 2, … in that order, homes from :func:`home_points`
    converted with the coordinator's default map origin.  Named ``drone`` when alone, else
    ``drone1``, ``drone2``, …"""
    origin = map_origin()
    points = home_points(cmap, len(ports))
    return [
        DemoDrone(
            "drone" if len(ports) == 1 else f"drone{k}",
            k,
            port,
            map_to_geodetic(origin, x, y),
        )
        for k, (port, (x, y)) in enumerate(zip(ports, points, strict=True), start=1)
    ]


def home_points(cmap: CostMap, count: int) -> list[tuple[float, float]]:
    """Where ``count`` drones wait, map metres (the cost map's own frame).

    Drone 1 at map point (0, 0), where drone-sim's default home and the coordinator's default
    ``--map-origin`` put the one drone the demo had.  Drone k ≥ 2 at the point of fractions
    ``(u, v)`` of the map's extent inset by :data:`HOME_INSET` on every side,
    ``x = x₀ + w·(i + (1 − 2i)·u)``, ``y = y₀ + h·(i + (1 − 2i)·v)`` with ``i = HOME_INSET``:
    :data:`SPREAD` for drones 2–5, then the Halton points in bases 2 and 3 (index 1, 2, …),
    which never repeat nor meet a corner or the centre.  Distinct, and strictly inside the grid
    but for drone 1 when (0, 0) is not on the map.
    """
    x_edges, y_edges = cmap.x_edges(), cmap.y_edges()
    x0, w = float(x_edges[0]), float(x_edges[-1] - x_edges[0])
    y0, h = float(y_edges[0]), float(y_edges[-1] - y_edges[0])
    i = HOME_INSET
    points = [(0.0, 0.0)]
    for k in range(count - 1):
        if k < len(SPREAD):
            u, v = SPREAD[k]
        else:
            index = k - len(SPREAD) + 1
            u, v = _radical_inverse(index, 2), _radical_inverse(index, 3)
        points.append((x0 + w * (i + (1 - 2 * i) * u), y0 + h * (i + (1 - 2 * i) * v)))
    return points[:count]


def _radical_inverse(index: int, base: int) -> float:
    """The van der Corput value of ``index`` in ``base``: its digits mirrored after the point,
    in (0, 1) for ``index`` ≥ 1."""
    value, scale = 0.0, 1.0
    while index:
        index, digit = divmod(index, base)
        scale /= base
        value += digit * scale
    return value


def map_origin() -> Geodetic:
    """The coordinator's default ``--map-origin``: where map point (0, 0) lies on the earth
    (the demo's coordinator runs with it)."""
    from coordinator.settings import CoordinatorSettings
    from drone.frames import Geodetic

    return Geodetic(*CoordinatorSettings.model_fields["map_origin"].default)


def map_to_geodetic(origin: Geodetic, x: float, y: float) -> Geodetic:
    """Map point ``(x, y)`` on the map's ground as a geodetic position, in the coordinator's
    frame (:class:`drone.client.mapframe.MapFrame` around ``origin``): its LOCAL_NED point for
    a vehicle whose EKF origin is the map origin, then the flat-earth conversion around that
    origin — ``MapFrame.to_global`` without its 1e-7° rounding, a home being a decimal."""
    from drone.client.mapframe import MapFrame
    from drone.frames import ned_to_geodetic

    return ned_to_geodetic(MapFrame(origin).to_local_ned(x, y, 0.0), origin)


def _free_ports(count: int, taken: int) -> list[int]:
    """``count`` distinct free loopback ports, none of them ``taken``."""
    from coordinator.cli.launcher import free_port

    ports: list[int] = []
    while len(ports) < count:
        port = free_port()
        if port != taken and port not in ports:
            ports.append(port)
    return ports


@dataclass(frozen=True)
class _FleetMap:
    """What the coordinator and the robots run on: one map spec for both (and its cost map,
    where the drones' homes are spread), the robots' scenario, and the ``voa robot``
    arguments that give it to them."""

    spec: str
    cmap: CostMap
    scenario: Scenario
    robot_args: list[str]


def _fleet_map(args: argparse.Namespace, tmp: Path) -> _FleetMap:
    """The bundled paper map and the paper's paths, or ``--map`` and a scenario file of
    paths inside its free space."""
    from robots.model.mapfiles import is_named, load_map
    from robots.sim.scenario import free_space_scenario, generated_scenario

    if not args.map:
        scenario = generated_scenario(args.robots, args.seed)
        return _FleetMap(MAP, load_map(MAP), scenario, ["--robots", str(args.robots), "--map", MAP])

    spec = args.map if is_named(args.map) else str(Path(args.map).resolve())
    cmap = load_map(spec)
    step = args.step_length or max(0.25, cmap.resolution)
    if not (step > 0 and args.path_length > step):
        raise ValueError("--step-length must be positive and shorter than --path-length")
    scenario = free_space_scenario(
        cmap, args.robots, args.seed, length_m=args.path_length, step_length=step, map_spec=spec
    )
    path = tmp / "scenario.json"
    path.write_text(scenario.model_dump_json(indent=1), encoding="utf-8")
    return _FleetMap(spec, cmap, scenario, ["--scenario", str(path)])


def _run_fleet(
    args: argparse.Namespace, tmp: Path, fleet_map: _FleetMap, kinds: str, stop: threading.Event
) -> int:
    import httpx

    from coordinator.cli.launcher import Launcher, wait_for_port, wait_until

    router_port, *drone_ports = _free_ports(1 + args.drones, taken=args.api_port)
    drones = demo_drones(fleet_map.cmap, drone_ports)
    endpoint = f"tcp/127.0.0.1:{router_port}"
    api = f"http://127.0.0.1:{args.api_port}"
    db = args.db or str(tmp / "voa.db")
    token = operator_token(db)
    rest = httpx.Client(headers={"Authorization": f"Bearer {token}"})
    with rest, Launcher() as fleet:
        fleet.start("router", "router", "--listen", endpoint)
        if not wait_for_port(router_port, 10):
            print("voa: error: the router did not start", file=sys.stderr)
            return 1
        for drone in drones:
            fleet.start(drone.name, "drone-sim", *drone.sim_args(args.time_scale))
        mavlinks = [drone.link for drone in drones]
        fleet.start(
            "coordinator",
            "coordinator",
            *coordinator_args(args, fleet_map, kinds, endpoint, mavlinks, db),
        )
        if not wait_until(lambda: _healthy(rest, api), 30):
            print("voa: error: the coordinator's API did not come up", file=sys.stderr)
            return 1
        if not wait_until(lambda: _drone_linked(rest, api), 15):
            print("voa: warning: no drone link yet; decisions wait for it", file=sys.stderr)
        fleet.start("robots", "robot", *robot_args(args, fleet_map, endpoint))
        print(
            f"VOA demo running on {fleet_map.spec} ({kinds}) with {len(drones)} "
            f"drone{'s' if len(drones) > 1 else ''}: API {api} (docs {api}/docs); "
            f"Ctrl-C to stop\nconsole: {api}/\noperator token: {token}",
            flush=True,
        )
        started = time.monotonic()
        while not stop.is_set():
            if args.duration is not None and time.monotonic() - started >= args.duration:
                break
            if args.compare and _all_finished(rest, api, args.robots):
                break
            if not all(fleet.alive(name) for name in fleet.children):
                dead = [n for n in fleet.children if not fleet.alive(n)]
                print(f"voa: error: {', '.join(dead)} stopped unexpectedly", file=sys.stderr)
                break
            stop.wait(0.2)
        summary = _summary(rest, api)
        if args.compare:
            summary += "\n" + _comparison(rest, api, fleet_map, args.seed)
        codes = fleet.stop_all()
    print(summary)
    unclean = {n: c for n, c in codes.items() if c not in (0, -signal.SIGTERM)}
    if unclean:
        print(f"processes that did not stop cleanly: {unclean}", file=sys.stderr)
    return 0


def operator_token(db: str) -> str:
    """A new operator token in the demo's database, made before the coordinator starts on it
    (as ``voa token create --role operator`` would): the demo reads the API with it, and
    prints it for the console and for curl."""
    from coordinator.service.store import Store
    from coordinator.service.tokens import TokenRepository

    with Store(db) as store:
        return TokenRepository(store).create("operator", "voa demo")[1]


def _healthy(rest: Any, api: str) -> bool:
    import httpx

    try:
        return bool(rest.get(f"{api}/health", timeout=1.0).status_code == 200)
    except httpx.HTTPError:
        return False


def _drones(rest: Any, api: str) -> list[dict[str, Any]]:
    """The coordinator's drones: the items of ``GET /drones`` where it has that page, else
    ``GET /drone`` (its first drone) alone.  Raises httpx.HTTPError, ValueError (not JSON),
    KeyError or TypeError (not a page)."""
    reply = rest.get(f"{api}/drones", timeout=1.0)
    if reply.status_code == 404:
        return [rest.get(f"{api}/drone", timeout=1.0).raise_for_status().json()]
    page = reply.raise_for_status().json()
    return [dict(item) for item in (page["items"] if isinstance(page, dict) else page)]


def _drone_linked(rest: Any, api: str) -> bool:
    """At least one drone is linked."""
    import httpx

    try:
        return any(drone.get("link") for drone in _drones(rest, api))
    except (httpx.HTTPError, ValueError, KeyError, TypeError):
        return False


def _all_finished(rest: Any, api: str, count: int) -> bool:
    """Every robot's belief is at the last step of its plan, no drone has a job open and every
    completed decision has its final executed cost."""
    import httpx

    try:
        robots = rest.get(f"{api}/robots", timeout=1.0).json()["items"]
        busy = any(drone.get("job") is not None for drone in _drones(rest, api))
        done = rest.get(
            f"{api}/decisions", params={"status": "completed", "limit": 1000}, timeout=1.0
        ).json()["items"]
    except (httpx.HTTPError, ValueError, KeyError, TypeError):
        return False
    if busy or len(robots) < count:
        return False
    if not all((d.get("outcome") or {}).get("finished") for d in done):
        return False
    return all(r.get("progress") is not None and r["progress"] >= 1.0 for r in robots)


def unassisted_costs(scenario: Scenario, map_spec: str, seed: int) -> dict[str, float]:
    """Each robot's executed cost on its mission without any assistance: the robot process's
    own simulator, scenario and seed, run to the end here (deterministic)."""
    from robots.sim.scenario import build_robots, load_cost_map

    robots = build_robots(scenario, load_cost_map(map_spec), seed)
    costs = {}
    for robot in robots:
        while not robot.finished:
            robot.advance()
        costs[robot.robot_id] = robot.truth().executed_cost
    return costs


def _comparison(rest: Any, api: str, fleet_map: _FleetMap, seed: int) -> str:
    """Realised cost reduction (unassisted − assisted) of the robots the drone assisted, beside
    the predicted VOA sum of their completed decisions."""
    import httpx

    try:
        page = rest.get(
            f"{api}/decisions", params={"status": "completed", "limit": 1000}, timeout=2.0
        ).json()
    except (httpx.HTTPError, ValueError) as exc:
        return f"compare: could not read the decisions: {exc}"
    without = unassisted_costs(fleet_map.scenario, fleet_map.spec, seed)
    count = len(fleet_map.scenario.robots)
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


def _summary(rest: Any, api: str) -> str:
    import httpx

    try:
        robots = rest.get(f"{api}/robots", timeout=2.0).json()
        decisions = rest.get(f"{api}/decisions", params={"limit": 1000}, timeout=2.0).json()
    except (httpx.HTTPError, ValueError) as exc:
        return f"could not read the coordinator's results: {exc}"
    by_status: dict[str, int] = {}
    for d in decisions["items"]:
        by_status[d["status"]] = by_status.get(d["status"], 0) + 1
    online = sum(1 for r in robots["items"] if r.get("online"))
    lines = [
        f"robots: {robots['total']} (online {online}), decisions: {decisions['total']} "
        f"({', '.join(f'{k} {v}' for k, v in sorted(by_status.items())) or 'none'})"
    ]
    per_drone = decisions_per_drone(decisions["items"])
    if per_drone:
        lines.append(per_drone)
    for d in decisions["items"][:10]:
        lines.append(
            f"  {d['id']}: {d['robot_id']} {d['kind']} at step {d['step']} → {d['status']}"
        )
    ack = _first_ack(rest, api)
    if ack:
        lines.append(ack)
    return "\n".join(lines)


def decisions_per_drone(decisions: list[dict[str, Any]]) -> str:
    """``per drone: d1 5 decisions (4 completed), d2 …`` from the decision summaries'
    ``drone_id``; empty when none has one (no drone, or a coordinator that does not say)."""
    counts: dict[str, tuple[int, int]] = {}
    for d in decisions:
        drone = d.get("drone_id")
        if isinstance(drone, str):
            total, completed = counts.get(drone, (0, 0))
            counts[drone] = (total + 1, completed + (d.get("status") == "completed"))
    if not counts:
        return ""
    by_id = sorted(counts.items(), key=lambda item: (len(item[0]), item[0]))  # d2 before d10
    return "per drone: " + ", ".join(
        f"{drone} {total} decision{'s' if total != 1 else ''} ({completed} completed)"
        for drone, (total, completed) in by_id
    )


def _first_ack(rest: Any, api: str) -> str:
    """The coordinator's decision → first COMMAND_ACK summary, from ``/metrics``."""
    import httpx

    try:
        text = rest.get(f"{api}/metrics", timeout=2.0).text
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
