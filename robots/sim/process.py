"""``voa robot``: one process simulating one or many ground robots on the fleet bus.

Per robot ``<id>`` (keys under the fleet prefix, see docs/protocol.md):

- ``robots/<id>/plan``: published at start; a queryable on the same key answers late joiners
  with the current plan;
- ``robots/<id>/belief`` and ``robots/<id>/truth``: at every step and at least
  ``--belief-rate`` times per wall-clock second;
- ``robots/<id>/assist``: subscribed; a valid assist waits for the robot to reach its step
  (an ``approx_localization``'s ``fix_cov`` and ``fix`` go with it to the simulator).
  Every assist is logged, accepted or refused with its reason and the count of that reason so
  far (the totals again at exit): besides the simulator's reasons, an assist for another run
  of the robot (``wrong_run``: its ``run_id`` is not this process's) is refused, so one
  replayed from before a restart does nothing;
- ``alive/robots/<id>``: a liveliness token for as long as the process runs. The session's
  link lease is 2000 ms, so a frozen process is seen gone in ~1.5 s.

A robot whose mission is finished stops moving but keeps its token, its plan queryable and
its belief/truth heartbeat: its belief then has ``step == m`` of its plan and its truth
``finished: true`` with the final executed cost.

With ``--landmarks FILE`` (YAML or JSON, :func:`robots.model.sensing.load_landmarks`:
positions in the map file's frame and the fleet's sensing) the robots take landmark fixes
(docs/model.md §11): each plan then carries the robot's sensing (``PlanMsg.sensing``) and each
belief that includes a fix says ``fixed``. Give the coordinator the same file.

Every option also comes from the environment when not given (:class:`RobotSettings`;
``voa robot --help`` lists each with its ``VOA_*`` variable and default).

Simulated time runs ``--time-scale`` times faster than the wall clock; every stamp and the
plan's speed are in simulated seconds. SIGTERM or SIGINT: undeclare everything, close, exit 0.

Each start of the process is a new *run* (a random ``run_id`` in every belief): a receiver
tells a restarted robot's beliefs from a replay of its earlier run's, whose plan id and
sequence numbers repeat.
"""

from __future__ import annotations

import argparse
import logging
import queue
import secrets
import signal
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass
from typing import Annotated, Any

from pydantic import Field, model_validator

from robots.wire.bus import BusOptions
from robots.wire.config import Metavar, add_options, load

log = logging.getLogger("voa.robot")


class RobotSettings(BusOptions):
    """``voa robot``'s configuration: options over ``VOA_*`` variables over defaults."""

    robots: Annotated[int | None, Field(ge=1), Metavar("N")] = Field(
        None, description="simulate N generated robots r1…rN"
    )
    scenario: Annotated[str | None, Metavar("FILE")] = Field(
        None, description="JSON or YAML file describing the robots"
    )
    map: Annotated[str | None, Metavar("SPEC")] = Field(
        None,
        description="cost map: .npy, .csv, ROS .yaml, example:NAME, floorplan:SEED or "
        "paper:SEED; without one the scenario's, else paper:0",
    )
    landmarks: Annotated[str | None, Metavar("FILE")] = Field(
        None,
        description="landmarks file (YAML or JSON): positions in the map file's frame and the "
        "fleet's sensing; the robots take position fixes near them (model §11)",
    )
    seed: int = Field(0, description="random seed")
    time_scale: Annotated[float, Field(gt=0, allow_inf_nan=False), Metavar("F")] = Field(
        1.0, description="simulated seconds per wall second"
    )
    belief_rate: Annotated[float, Field(gt=0, allow_inf_nan=False), Metavar("HZ")] = Field(
        5.0, description="publish each belief at least this often, Hz of wall time"
    )
    identity: Annotated[str | None, Metavar("NAME")] = Field(
        None,
        description="with --security: the robot process NAME of voa security init "
        "(its certificate robots-NAME; the router lets it speak only for its robots)",
    )

    @model_validator(mode="after")
    def _one_fleet(self) -> RobotSettings:
        if self.robots is not None and self.scenario is not None:
            raise ValueError("give either robots (--robots/VOA_ROBOTS) or a scenario, not both")
        return self


#: The two ways of saying which robots to simulate: one chosen on the command line shadows
#: both variables, so ``--scenario`` works in an environment that sets ``VOA_ROBOTS``.
CHOICE = ("robots", "scenario")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_options(parser.add_mutually_exclusive_group(), RobotSettings, only=CHOICE)
    add_options(parser, RobotSettings, skip=CHOICE)


def settings_from(args: argparse.Namespace) -> RobotSettings:
    """The settings ``args`` and the environment give; raises ConfigError."""
    chosen = any(getattr(args, name) is not None for name in CHOICE)
    return load(RobotSettings, args, ignore_env=CHOICE if chosen else ())


@dataclass
class _Link:
    """One robot's Zenoh entities and publication state."""

    robot: Any  # SimRobot
    plan_bytes: bytes
    plan_key: str
    belief_pub: Any
    truth_pub: Any
    seq: int = 0
    stamp: float = 0.0
    last_wall: float = -1e9


class RobotFleet:
    """The imperative shell around a list of :class:`~robots.sim.simulator.SimRobot`."""

    def __init__(
        self,
        bus: Any,
        robots: list[Any],
        time_scale: float,
        belief_rate: float,
        wake: threading.Event,
        run_id: str | None = None,
    ) -> None:
        from robots.sim.scenario import plan_message
        from robots.wire.protocol import BeliefMsg, TruthMsg, encode, encoding_of

        #: This run of the process, in every belief (new at each start).
        self.run_id = run_id or f"run-{secrets.token_hex(6)}"
        #: Assists by outcome: ``accepted``, ``pending`` or the refusal's reason.
        self.assists: Counter[str] = Counter()
        self._bus = bus
        self._time_scale = time_scale
        self._period = 1.0 / belief_rate
        self._assists: queue.SimpleQueue[tuple[str, bytes]] = queue.SimpleQueue()
        self.wake = wake  # set by assist callbacks and signals: the loop looks at once
        self.links: dict[str, _Link] = {}
        keys = bus.keys
        for robot in robots:
            rid = robot.robot_id
            plan = plan_message(robot)
            link = _Link(
                robot,
                encode(plan),
                keys.plan(rid),
                bus.publisher(keys.belief(rid), encoding_of("voa.belief/1")),
                bus.publisher(keys.truth(rid), encoding_of("voa.truth/1")),
            )
            self.links[rid] = link
            bus.queryable(link.plan_key, self._plan_replier(link))
            bus.subscribe(keys.assist(rid), self._assist_receiver(rid))
            bus.session.put(link.plan_key, link.plan_bytes, encoding=encoding_of(plan))
            bus.token(keys.alive_robot(rid))
            log.info("robot %s up: plan %s, m=%d steps", rid, robot.plan_id, robot.plan.m)
        self._belief_msg, self._truth_msg = BeliefMsg, TruthMsg
        self._encode = encode

    def _plan_replier(self, link: _Link) -> Any:
        from robots.wire.protocol import encoding_of

        def reply(query: Any) -> None:
            query.reply(link.plan_key, link.plan_bytes, encoding=encoding_of("voa.plan/1"))

        return reply

    def _assist_receiver(self, robot_id: str) -> Any:
        def receive(sample: Any) -> None:
            # Zenoh's thread: only hand the bytes over; the main loop owns the simulators.
            self._assists.put((robot_id, sample.payload.to_bytes()))
            self.wake.set()

        return receive

    def run(self, stop: threading.Event) -> None:
        t0 = time.monotonic()
        while not stop.is_set():
            wall = time.monotonic()
            now = (wall - t0) * self._time_scale
            self._handle_assists(now, wall)
            for link in self.links.values():
                robot = link.robot
                moved = False
                while not robot.finished and robot.next_time <= now:
                    for event in robot.advance():
                        log.info("robot %s: %s", robot.robot_id, event)
                    self._publish(link, robot.time, wall)
                    moved = True
                if not moved and wall - link.last_wall >= self._period:
                    self._publish(link, now, wall)
            self.wake.wait(self._sleep(t0))
            self.wake.clear()

    def _sleep(self, t0: float) -> float:
        """Wall seconds until the next step or heartbeat is due."""
        wall = time.monotonic()
        due = min(link.last_wall + self._period for link in self.links.values())
        for link in self.links.values():
            if not link.robot.finished:
                due = min(due, t0 + link.robot.next_time / self._time_scale)
        return min(max(due - wall, 0.0), self._period)

    def _handle_assists(self, now: float, wall: float) -> None:
        from robots.sim.simulator import AssistOutcome
        from robots.wire.protocol import AssistMsg, ProtocolError, decode

        while True:
            try:
                robot_id, payload = self._assists.get_nowait()
            except queue.Empty:
                return
            link = self.links[robot_id]
            try:
                msg = decode(payload, AssistMsg)
            except ProtocolError as exc:
                self.assists[exc.reason] += 1
                log.warning(
                    "robot %s: assist rejected: %s (%s; %d so far)",
                    robot_id,
                    exc.reason,
                    exc.detail,
                    self.assists[exc.reason],
                )
                continue
            if msg.run_id is not None and msg.run_id != self.run_id:
                outcome = AssistOutcome(
                    False, "wrong_run", f"for {msg.run_id}, this is {self.run_id}"
                )
            else:
                outcome = link.robot.request_assist(
                    msg.kind,
                    msg.step,
                    msg.robot_id,
                    msg.plan_id,
                    msg.decision_id,
                    fix_cov=msg.fix_cov,
                    fix=msg.fix,
                )
            reason = outcome.reason  # accepted, pending (sent again) or why it was refused
            self.assists[reason] += 1
            verdict = "accepted" if outcome.accepted else f"refused: {outcome.reason}"
            log.log(
                logging.INFO if outcome.accepted else logging.WARNING,
                "robot %s: assist %s %s at step %d %s (%s; %d %s so far)",
                robot_id,
                msg.decision_id,
                msg.kind,
                msg.step,
                verdict,
                outcome.detail,
                self.assists[reason],
                reason,
            )
            if outcome.accepted and link.robot.pending is None:
                self._publish(link, now, wall)  # localized on the spot: show the new belief now

    def _publish(self, link: _Link, stamp: float, wall: float) -> None:
        robot = link.robot
        belief, truth = robot.belief(), robot.truth()
        c = belief.cov.astype(float)
        link.stamp = max(link.stamp, stamp)
        common = {"robot_id": robot.robot_id, "plan_id": robot.plan_id, "seq": link.seq}
        b = self._belief_msg(
            **common,
            stamp=link.stamp,
            step=belief.step,
            mean=(float(belief.mean[0]), float(belief.mean[1])),
            cov=((c[0, 0], c[0, 1]), (c[1, 0], c[1, 1])),
            correcting=belief.correcting,
            fixed=belief.fixed,
            run_id=self.run_id,
        )
        t = self._truth_msg(
            **common,
            stamp=link.stamp,
            step=truth.step,
            position=(float(truth.position[0]), float(truth.position[1])),
            executed_cost=truth.executed_cost,
            finished=truth.finished,
        )
        link.belief_pub.put(self._encode(b))
        link.truth_pub.put(self._encode(t))
        link.seq += 1
        link.last_wall = wall


def _robots_from(settings: RobotSettings) -> list[Any]:
    from robots.sim.scenario import (
        DEFAULT_MAP,
        build_robots,
        generated_scenario,
        load_cost_map,
        load_scenario,
    )

    if settings.scenario:
        scenario, base = load_scenario(settings.scenario)
    else:
        scenario, base = generated_scenario(settings.robots or 1, settings.seed), None
    if settings.map:
        cmap = load_cost_map(settings.map)
    else:
        cmap = load_cost_map(scenario.map or DEFAULT_MAP, base if scenario.map else None)
    landmarks = None
    if settings.landmarks:
        from robots.model.sensing import load_landmarks

        landmarks = load_landmarks(settings.landmarks, cmap)  # LandmarkError names the file
        log.info(
            "landmarks %s: %d, sensing %s",
            settings.landmarks,
            len(landmarks.points),
            "per robot" if landmarks.sensing is None else f"range {landmarks.sensing.range:g}",
        )
    else:
        own = [spec.id for spec in scenario.robots if spec.sensing is not None]
        if own:
            log.warning(
                "robots %s have sensing but no --landmarks were given: they take no fixes",
                ",".join(own),
            )
    return build_robots(scenario, cmap, settings.seed, landmarks)


def run(args: argparse.Namespace) -> int:
    from robots.model.motion import ModelError
    from robots.sim.scenario import ScenarioError
    from robots.wire.bus import ROBOT_LEASE_MS, open_session
    from robots.wire.security import robots_identity

    logging.basicConfig(
        level=logging.INFO, stream=sys.stderr, format="%(asctime)s %(name)s %(message)s"
    )
    try:
        config = settings_from(args)
        robots = _robots_from(config)
        if config.security and not config.identity:
            raise ValueError("--security needs --identity NAME (the robot process it certifies)")
        identity = robots_identity(config.identity) if config.identity else None
        settings = config.bus(identity=identity, lease_ms=ROBOT_LEASE_MS)
    except (ScenarioError, ModelError, ValueError) as exc:
        print(f"voa: error: {exc}", file=sys.stderr)
        return 2
    import zenoh

    stop, wake = threading.Event(), threading.Event()

    def on_signal(signum: int, _frame: Any) -> None:
        log.info("signal %s: stopping", signal.Signals(signum).name)
        stop.set()
        wake.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    log.info(
        "connecting to %s (fleet %s%s)",
        ",".join(settings.connect_endpoints()),
        settings.fleet,
        f", mTLS as {settings.identity}" if settings.identity else "",
    )
    try:
        with open_session(settings) as bus:
            fleet = RobotFleet(bus, robots, config.time_scale, config.belief_rate, wake)
            log.info("run %s", fleet.run_id)
            try:
                fleet.run(stop)
            finally:
                counts = ", ".join(f"{k} {v}" for k, v in sorted(fleet.assists.items()))
                log.info("assists: %s", counts or "none")
    except zenoh.ZError as exc:  # e.g. no router within connect/timeout_ms
        log.error("bus failure: %s", exc)
        return 1
    log.info("stopped")
    return 0
