"""``voa chaos``: the whole fleet (router, robots, drone, coordinator) on loopback while
processes are killed and frozen at random, its invariants checked all along.

Faults come from ``--seed`` (:mod:`coordinator.chaos.faults`): SIGKILL and a restart on the
same ports and store, or SIGSTOP and SIGCONT, of the coordinator, the robot process, the drone
or the router.  Every half second the run reads the coordinator's store (read-only SQLite),
probes its REST API and compares both with the decision messages its own Zenoh session saw on
the bus (:mod:`coordinator.chaos.invariants`).  It prints each fault and each violation as it
happens, a summary of the checks every ``--report-every`` seconds, and exits 1 if any
invariant was violated (0 otherwise, 2 for bad options).

Robots drive random paths inside the map's free space, new ones whenever the robot process
starts: when every robot has finished its mission, and after the robot process was killed.
"""

from __future__ import annotations

import argparse
import json
import signal
import sqlite3
import sys
import tempfile
import threading
import time
from collections import defaultdict
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from coordinator.chaos.faults import TARGETS, Fault, Target, fault_plan
from coordinator.chaos.invariants import (
    BusLog,
    Progress,
    Stale,
    StoredDecision,
    duplicated_decisions,
    lost_decisions,
    plan_events,
    presence_events,
    two_jobs,
)
from coordinator.chaos.soak import missions_finished

MAP = "example:paper_map_seed0"
#: Each robot's mission: a random path of this many metres in steps of this length.
MISSION_M, MISSION_STEP_M = 60.0, 1.0
#: A plan seen on the bus counts as one the coordinator had to record when it stayed up this
#: long after seeing it.
PLAN_GRACE_S = 3.0
#: REST must answer within this whenever the coordinator is up.
REST_TIMEOUT_S = 2.0


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--duration", type=float, default=120.0, help="seconds to run (120)")
    p.add_argument("--seed", type=int, default=0, help="seed of the faults and missions (0)")
    p.add_argument("--robots", type=int, default=4, help="simulated robots (4)")
    p.add_argument(
        "--fault-every", type=float, default=12.0, help="mean seconds between faults (12)"
    )
    p.add_argument("--warmup", type=float, default=15.0, help="seconds before the first fault")
    p.add_argument("--time-scale", type=float, default=5.0, help="simulated s per wall s (5)")
    p.add_argument("--report-every", type=float, default=10.0, help="seconds between summaries")
    p.add_argument("--out", help="keep logs and the store here (default: a temporary dir)")


def run(args: argparse.Namespace) -> int:
    if min(args.duration, args.fault_every, args.time_scale, args.report_every) <= 0 or (
        args.robots < 1 or args.warmup < 0
    ):
        print("voa: error: durations, --robots and --time-scale must be positive", file=sys.stderr)
        return 2
    try:
        faults = fault_plan(args.seed, args.duration, args.fault_every, args.warmup)
    except ValueError as exc:
        print(f"voa: error: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    with _workdir(args.out) as work:
        chaos = Chaos(args, work)
        return chaos.run(faults, stop)


@contextmanager
def _workdir(out: str | None) -> Iterator[Path]:
    if out:
        path = Path(out)
        path.mkdir(parents=True, exist_ok=True)
        yield path
        return
    with tempfile.TemporaryDirectory(prefix="voa-chaos-") as tmp:
        yield Path(tmp)


@dataclass
class ProcState:
    #: ``up``, ``killed`` or ``stopped``.
    state: str = "up"
    #: When it last started (monotonic); its first healthy answer since (coordinator only).
    started: float = 0.0
    healthy_since: float | None = None


@dataclass
class Observed:
    """What one round of probes saw."""

    stored: dict[str, StoredDecision] = field(default_factory=dict)
    plans: dict[str, list[str]] = field(default_factory=dict)
    presence: dict[str, list[str]] = field(default_factory=dict)
    drone_job: str | None = None
    drone_link: bool = False
    helpable: bool = False
    paused: bool = False
    bus: BusLog = field(default_factory=BusLog)
    plans_seen: list[tuple[float, str, str]] = field(default_factory=list)


class Chaos:
    def __init__(self, args: argparse.Namespace, work: Path) -> None:
        from coordinator.cli.launcher import free_port

        self.args = args
        self.work = work
        self.db = work / "voa.db"
        self.router_port, self.mav_port, self.api_port = free_port(), free_port(), free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.router_port}"
        self.api = f"http://127.0.0.1:{self.api_port}"
        self.fleet = f"chaos/{args.seed}"
        self.procs: dict[Target, ProcState] = {t: ProcState() for t in TARGETS}
        self.mission = args.seed
        self.bus = BusLog()
        self.bus_lock = threading.Lock()
        #: (monotonic time, robot, plan id) of every plan message the run's session saw.
        self.plans_seen: list[tuple[float, str, str]] = []
        #: Intervals (start, end or None) in which the coordinator was up: from its first
        #: healthy answer after a start or a SIGCONT to its next fault.
        self.coordinator_up: list[list[float | None]] = []
        self.violations: list[str] = []
        self._reported: set[str] = set()
        self.t0 = time.monotonic()
        self.stale = Stale()
        self.progress = Progress()
        self.rest_probes = 0
        self.checks = 0

    # --- output ------------------------------------------------------------------------------

    def say(self, text: str) -> None:
        print(f"[{time.monotonic() - self.t0:7.1f} s] {text}", flush=True)

    def violated(self, text: str) -> None:
        if text in self._reported:
            return
        self._reported.add(text)
        self.violations.append(text)
        self.say(f"VIOLATION: {text}")

    # --- processes ---------------------------------------------------------------------------

    def _args(self, target: Target) -> list[str]:
        a = self.args
        if target == "router":
            return ["router", "--listen", self.endpoint]
        if target == "drone":
            return [
                *("drone-sim", "--mavlink", f"tcpin:127.0.0.1:{self.mav_port}"),
                *("--time-scale", str(a.time_scale)),
            ]
        if target == "coordinator":
            return [
                *("coordinator", "--connect", self.endpoint, "--fleet", self.fleet),
                *("--api-port", str(self.api_port), "--db", str(self.db), "--map", MAP),
                *("--mavlink", f"tcp:127.0.0.1:{self.mav_port}", "--kinds", "relocation"),
            ]
        return [
            *("robot", "--connect", self.endpoint, "--fleet", self.fleet),
            *("--scenario", str(self._missions_file()), "--seed", str(self.mission)),
            *("--time-scale", str(a.time_scale)),
        ]

    def _missions_file(self) -> Path:
        """This round's missions: random paths inside the map's free space, new ones every
        round (a restarted robot process never replays a plan, so the same plan and belief
        sequence number always name the same belief)."""
        from robots.model.mapfiles import load_map
        from robots.sim.scenario import free_space_scenario

        path = self.work / f"missions-{self.mission}.json"
        if not path.exists():
            scenario = free_space_scenario(
                load_map(MAP),
                self.args.robots,
                self.mission,
                length_m=MISSION_M,
                step_length=MISSION_STEP_M,
                map_spec=MAP,
            )
            path.write_text(scenario.model_dump_json(), encoding="utf-8")
        return path

    def start(self, target: Target) -> None:
        self._save_log(target)
        self.launcher.start(target, *self._args(target))
        self.procs[target] = ProcState("up", time.monotonic())

    def _coordinator_down(self) -> None:
        if self.coordinator_up and self.coordinator_up[-1][1] is None:
            self.coordinator_up[-1][1] = time.monotonic()

    def inject(self, fault: Fault) -> None:
        self.say(f"fault: {fault.describe()}")
        child = self.launcher.children[fault.target]
        if fault.action == "kill":
            child.proc.send_signal(signal.SIGKILL)
            child.proc.wait(10)
            self.procs[fault.target].state = "killed"
        else:
            child.proc.send_signal(signal.SIGSTOP)
            self.procs[fault.target].state = "stopped"
        if fault.target == "coordinator":
            self._coordinator_down()

    def recover(self, fault: Fault) -> None:
        if fault.action == "kill":
            if fault.target == "robots":
                self.mission += 1  # new missions: see _missions_file
            self.start(fault.target)
            self.say(f"restarted {fault.target}")
        else:
            self.launcher.children[fault.target].proc.send_signal(signal.SIGCONT)
            self.procs[fault.target].state = "up"
            if fault.target == "coordinator":  # up again from its next healthy answer
                self.procs["coordinator"].healthy_since = None
            self.say(f"resumed {fault.target}")

    # --- the run -----------------------------------------------------------------------------

    def run(self, faults: list[Fault], stop: threading.Event) -> int:
        import httpx

        from coordinator.cli.launcher import Launcher, wait_for_port
        from coordinator.service.store import Store
        from coordinator.service.tokens import TokenRepository

        with Store(self.db) as store:
            token = TokenRepository(store).create("viewer", "voa chaos")[1]
        self.rest = httpx.Client(
            headers={"Authorization": f"Bearer {token}"}, timeout=REST_TIMEOUT_S
        )
        self.say(
            f"chaos run: seed {self.args.seed}, {self.args.duration:g} s, {len(faults)} faults, "
            f"{self.args.robots} robots; work dir {self.work}"
        )
        with self.rest, Launcher(echo=None) as self.launcher:
            self.start("router")
            if not wait_for_port(self.router_port, 15):
                self.say("the router did not start")
                return 1
            self.start("drone")
            self.start("coordinator")
            self.start("robots")
            with self._observer():
                self._loop(faults, stop)
            for target, st in self.procs.items():  # nothing stays frozen at the end
                if st.state == "stopped":
                    self.launcher.children[target].proc.send_signal(signal.SIGCONT)
            self.launcher.stop_all()
            for target in TARGETS:
                self._save_log(target)
        verdict = (
            f"{len(self.violations)} VIOLATION(S)" if self.violations else "every invariant held"
        )
        self.say(
            f"done: {len(faults)} faults, {self.checks} rounds of checks, {self.rest_probes} REST "
            f"probes, {len(self.bus.statuses)} decisions seen on the bus; {verdict}"
        )
        return 1 if self.violations else 0

    def _loop(self, faults: list[Fault], stop: threading.Event) -> None:
        pending = list(faults)
        active: tuple[Fault, float] | None = None
        next_report = self.args.report_every
        end = self.t0 + self.args.duration
        while not stop.is_set() and time.monotonic() < end:
            now = time.monotonic() - self.t0
            if active is not None and now >= active[1]:
                self.recover(active[0])
                active = None
            if active is None and pending and now >= pending[0].at:
                fault = pending.pop(0)
                self.inject(fault)
                active = (fault, now + fault.down_s)
            self._restart_dead(active[0].target if active else None)
            observed = self._observe()
            if observed is not None:
                self._check(observed)
            if now >= next_report:
                next_report += self.args.report_every
                self.say(self._summary())
            stop.wait(0.5)
        if active is not None:
            self.recover(active[0])
        if not stop.is_set():  # a last look once everything is back
            time.sleep(3.0)
            observed = self._observe()
            if observed is not None:
                self._check(observed, final=True)

    def _restart_dead(self, faulted: Target | None) -> None:
        """A process that died on its own (not a fault of ours) is a finding, then restarted."""
        for target, st in self.procs.items():
            if target == faulted or st.state != "up":
                continue
            code = self.launcher.children[target].proc.poll()
            if code is not None:
                self.violated(f"{target} exited on its own (status {code})")
                if target == "coordinator":
                    self._coordinator_down()
                if target == "robots":
                    self.mission += 1
                self.start(target)

    # --- observing ---------------------------------------------------------------------------

    @contextmanager
    def _observer(self) -> Iterator[None]:
        from robots.wire.bus import BusSettings, open_session

        def on_decision(sample: Any) -> None:
            try:
                doc = json.loads(sample.payload.to_bytes())
                with self.bus_lock:
                    self.bus.saw(str(doc["id"]), str(doc["status"]))
            except (ValueError, KeyError, TypeError):
                pass

        def on_plan(sample: Any) -> None:
            try:
                doc = json.loads(sample.payload.to_bytes())
                with self.bus_lock:
                    self.plans_seen.append(
                        (time.monotonic(), str(doc["robot_id"]), str(doc["plan_id"]))
                    )
            except (ValueError, KeyError, TypeError):
                pass

        settings = BusSettings(connect=(self.endpoint,), fleet=self.fleet)
        with open_session(settings) as bus:
            bus.subscribe(bus.keys.decisions, on_decision)
            bus.subscribe(bus.keys.all_plans(), on_plan)
            yield

    def _coordinator_running(self) -> bool:
        return self.procs["coordinator"].state == "up"

    def _observe(self) -> Observed | None:
        out = Observed()
        # The bus first, then the store: a status is published after it is written, so what
        # the bus had by now the store has too, while the other order races with each write.
        with self.bus_lock:
            out.bus = BusLog({k: list(v) for k, v in self.bus.statuses.items()})
            out.plans_seen = list(self.plans_seen)
        try:
            self._read_store(out)
        except sqlite3.Error as exc:  # e.g. the schema not created yet
            self.say(f"store not readable yet: {exc}")
            return None
        if self._coordinator_running():
            self._probe(out)
        return out

    def _read_store(self, out: Observed) -> None:
        if not self.db.exists():
            return
        db = sqlite3.connect(f"file:{self.db}?mode=ro", uri=True, timeout=5)
        try:
            rows = db.execute(
                "SELECT d.id, d.robot_id, json_extract(d.header, '$.plan_id'), d.kind, d.step, "
                "json_extract(r.record, '$.robots.' || d.robot_id || '.belief.seq'), d.status, "
                "d.history FROM decisions d JOIN decision_records r USING (id)"
            ).fetchall()
            events = db.execute(
                "SELECT robot_id, event, detail FROM robot_events ORDER BY at, id"
            ).fetchall()
        finally:
            db.close()
        for did, rid, plan, kind, step, seq, status, history in rows:
            statuses = tuple(h["status"] for h in json.loads(history))
            out.stored[did] = StoredDecision(did, rid, plan, kind, step, seq, status, statuses)
        for rid, event, detail in events:
            if event == "plan":
                out.plans.setdefault(rid, []).append(json.loads(detail).get("plan_id", ""))
            else:
                out.presence.setdefault(rid, []).append(event)

    def _probe(self, out: Observed) -> None:
        """REST answers within 2 s whenever the coordinator is up (from its first healthy
        answer after a start); and what the drone and robots look like."""
        import httpx

        st = self.procs["coordinator"]
        self.rest_probes += 1
        try:
            health = self.rest.get(f"{self.api}/health")
            if health.status_code == 200 and st.healthy_since is None:
                st.healthy_since = time.monotonic()
                self.coordinator_up.append([st.healthy_since, None])
                self.say("coordinator healthy")
            if st.healthy_since is None:
                return
            drone = self.rest.get(f"{self.api}/drone").json()
            out.drone_link = bool(drone.get("link"))
            job = drone.get("job")
            out.drone_job = job["decision_id"] if job else None
            out.paused = bool(self.rest.get(f"{self.api}/dispatch").json().get("paused"))
            robots = self.rest.get(f"{self.api}/robots").json()["items"]
            self._missions(robots)
            for r in robots:
                if not r["online"] or r["active_decision"] is not None:
                    continue
                voa = self.rest.get(f"{self.api}/robots/{r['robot_id']}/voa").json()
                step = (voa.get("belief") or {}).get("step")
                if step is None or (voa.get("belief") or {}).get("correcting"):
                    continue
                for kind in voa["kinds"].values():
                    if any(c["step"] > step and (c["score"] or 0) > 0 for c in kind["candidates"]):
                        out.helpable = True
        except (httpx.HTTPError, ValueError, KeyError) as exc:
            if st.healthy_since is not None:
                self.violated(
                    f"REST did not answer within {REST_TIMEOUT_S:g} s while the coordinator "
                    f"was up ({type(exc).__name__}: {exc})"
                )
                st.healthy_since = None  # one report per outage
                self._coordinator_down()

    def _missions(self, robots: list[dict[str, Any]]) -> None:
        """Every robot at the end of its mission: the next missions (robots restarted with the
        next seed: new plans)."""
        if self.procs["robots"].state != "up":
            return
        if missions_finished(robots, self.args.robots):
            self.mission += 1
            self.say(f"every mission finished: new missions (seed {self.mission})")
            self.launcher.stop("robots")
            self.start("robots")

    # --- checking ----------------------------------------------------------------------------

    def _check(self, seen: Observed, final: bool = False) -> None:
        self.checks += 1
        now = time.monotonic()
        bus, plans = seen.bus, seen.plans_seen
        found = lost_decisions(bus, seen.stored) + duplicated_decisions(seen.stored.values())
        found += two_jobs(seen.stored.values())
        up = self._coordinator_running() and self.procs["coordinator"].healthy_since is not None
        linked = (
            up and seen.drone_link and all(self.procs[t].state == "up" for t in ("drone", "router"))
        )
        found += self.stale.check(now, seen.stored.values(), seen.drone_job, linked)
        found += self.progress.check(
            now, seen.helpable and not seen.paused, len(seen.stored), linked
        )
        found += plan_events(self._plans_due(plans, now), seen.plans)
        found += presence_events(seen.presence)
        for text in found:
            self.violated(text)
        if final:
            self.say(
                f"final check: {len(seen.stored)} decisions stored, {len(bus.statuses)} seen on "
                f"the bus, {sum(map(len, seen.plans.values()))} plan events"
            )

    def _plans_due(self, plans: list[tuple[float, str, str]], now: float) -> dict[str, set[str]]:
        """Plans the coordinator saw for sure: up when the plan came and for PLAN_GRACE_S
        after."""
        due: dict[str, set[str]] = defaultdict(set)
        for at, rid, plan in plans:
            if at + PLAN_GRACE_S > now:
                continue
            for start, end in self.coordinator_up:
                assert start is not None
                if start + PLAN_GRACE_S <= at and (end is None or at + PLAN_GRACE_S <= end):
                    due[rid].add(plan)
                    break
        return due

    def _summary(self) -> str:
        states = ", ".join(f"{t} {s.state}" for t, s in self.procs.items())
        with self.bus_lock:
            decided = len(self.bus.statuses)
        return (
            f"checks: {self.checks} rounds, {self.rest_probes} REST probes, {decided} decisions "
            f"on the bus, {len(self.violations)} violation(s); {states}"
        )

    def _save_log(self, target: str) -> None:
        """Append what the process's last run wrote to ``<target>.log`` in the work dir."""
        child = self.launcher.children.get(target)
        if child is None:
            return
        child.echo.join(1.0)
        with (self.work / f"{target}.log").open("a", encoding="utf-8") as f:
            f.write("\n".join(child.lines) + "\n--- (process ended)\n")
