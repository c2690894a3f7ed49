"""The drone side of a decision: :class:`DroneDispatcher` flies the helper to the robot.

One job at a time, on the dispatcher's own thread, through a :class:`~drone.pilot.Pilot`
(pymavlink, map metres).  A decision goes

    proposed → dispatched → en_route → assisting → completed | failed | cancelled

- ``dispatched``: the drone took the job (link up, vehicle answering);
- ``en_route``: GUIDED, armed, taking off / flying to the intercept point ``p_l``;
- ``assisting``: the drone is over ``p_l`` and the robot has been sent its
  ``robots/<id>/assist`` (kept pending by the robot until it reaches step ``l``);
- ``completed``: the robot's belief shows the reset — relocation: covariance ``Σ_{l→k}``
  (zero at step ``l``); localization: a corrective path driven, then the plan resumed.

It follows the portable habits of ``spec/mavlink-vehicle.md`` through the Pilot: no reliance
on ACKs ArduCopter does not send, bounded resends, position targets confirmed from
telemetry.  Whatever ends a job early — the link (no HEARTBEAT), a refused command, a low
battery, the robot going offline or passing the step, a cancellation — ends the decision
``failed`` or ``cancelled`` with a reason, and the dispatcher goes on: the next job, or RTL
when none comes; a lost link is reopened in the background, so a restarted vehicle serves
later decisions.

The robot side is reached through :class:`FleetLink` (the service implements it): the robot's
latest belief and liveliness, and a way to publish the assist.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

from coordinator.service import Summary
from coordinator.store import Decision, DecisionStatus
from drone.feasibility import Helper
from drone.mapframe import MapFrame
from drone.pilot import ArmRefused, LinkLost, Pilot, PilotConfig, PilotError, PilotTimeout
from robots.protocol import AssistMsg, BeliefMsg, PlanMsg

log = logging.getLogger("voa.dispatcher")

StatusReport = Callable[[str, DecisionStatus, str], None]
#: Vertical speed assumed when estimating a takeoff (ArduCopter's WPNAV_SPEED_UP, m/s).
CLIMB_MPS = 2.5
#: Below this map altitude the drone counts as on the ground.
GROUND_M = 0.5
#: A belief covariance trace this close to its expected value after a reset counts as reset.
RESET_TOL = 1e-6


class FleetLink(Protocol):
    """What the dispatcher needs from the fleet (the service's view of the bus)."""

    def belief_of(self, robot_id: str) -> BeliefMsg | None: ...

    def plan_of(self, robot_id: str) -> PlanMsg | None: ...

    def is_online(self, robot_id: str) -> bool: ...

    def send_assist(self, msg: AssistMsg) -> None: ...


@dataclass(frozen=True)
class DroneConfig:
    """The helper as the dispatcher flies it.  Distances are map metres; ``cruise_mps``,
    ``battery_s``, ``reserve_s`` and ``overhead_s`` are simulated (vehicle) seconds."""

    url: str
    frame: MapFrame
    home: tuple[float, float] = (0.0, 0.0)
    cruise_mps: float = 5.0
    takeoff_alt: float = 10.0
    battery_s: float = 1200.0
    reserve_s: float = 60.0
    overhead_s: float = 10.0
    arrive_tol_m: float = 1.5
    connect_timeout_s: float = 2.0
    reconnect_s: float = 1.0
    linger_s: float = 0.5  # idle this long after a job before returning home
    poll_s: float = 0.02
    job_timeout_s: float = 600.0  # wall seconds: a job never runs longer


class JobEnded(Exception):
    """A job ends before ``completed``: with this status and reason."""

    def __init__(self, status: DecisionStatus, reason: str) -> None:
        super().__init__(reason)
        self.status = status
        self.reason = reason


@dataclass
class Job:
    decision: Decision
    report: StatusReport
    phase: str = "queued"
    cancelled: str | None = None


class DroneDispatcher:
    """The :class:`~coordinator.service.Dispatcher` of a MAVLink drone.

    ``bind(fleet)`` then ``start()``; ``close()`` ends the thread and the link.
    ``pilot_factory`` opens the link (a test may substitute it).
    """

    def __init__(
        self, config: DroneConfig, pilot_factory: Callable[[PilotConfig], Pilot] = Pilot
    ) -> None:
        self.config = config
        self._pilot_factory = pilot_factory
        self._fleet: FleetLink | None = None
        self._jobs: queue.SimpleQueue[Job] = queue.SimpleQueue()
        self._lock = threading.Lock()
        self._pilot: Pilot | None = None
        self._job: Job | None = None
        self._queued: dict[str, Job] = {}
        self._link_error = "not connected yet"
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._idle_since = time.monotonic()
        self._homing = False
        #: perf_counter time each decision was handed over (for the decision-to-ACK figure).
        self.handed_over: dict[str, float] = {}
        #: Decision handed over → the vehicle's first COMMAND_ACK for it (``/metrics``).
        self.first_ack = Summary()

    # --- lifecycle ---------------------------------------------------------------------------

    def bind(self, fleet: FleetLink) -> None:
        self._fleet = fleet

    def start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="voa-drone", daemon=True)
            self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10)
        with self._lock:
            pilot, self._pilot = self._pilot, None
        if pilot is not None:
            pilot.close()

    # --- the Dispatcher protocol (any thread) ------------------------------------------------

    def dispatch(self, decision: Decision, report: StatusReport) -> None:
        job = Job(decision, report)
        self.handed_over[decision.id] = time.perf_counter()
        with self._lock:
            self._queued[decision.id] = job
        self._jobs.put(job)

    def cancel(self, decision_id: str, reason: str) -> None:
        with self._lock:
            for job in (self._job, self._queued.get(decision_id)):
                if job is not None and job.decision.id == decision_id:
                    job.cancelled = reason

    # --- read side ---------------------------------------------------------------------------

    def helper_state(self) -> Helper | None:
        """The helper for feasibility (drone/feasibility.py) from the vehicle's real state, or
        None when it cannot take a job now (no link, no position, or busy)."""
        with self._lock:
            pilot, busy = self._pilot, self._job is not None or bool(self._queued)
        if pilot is None or busy or not pilot.link_ok:
            return None
        try:
            x, y, alt = pilot.position_map()
        except PilotError:
            return None
        c = self.config
        pct = pilot.battery_remaining()
        overhead = c.overhead_s + (c.takeoff_alt / CLIMB_MPS if alt < GROUND_M else 0.0)
        return Helper(
            position=(x, y),
            home=c.home,
            cruise_speed_mps=c.cruise_mps,
            battery_left_s=c.battery_s * (100.0 if pct is None else pct) / 100.0,
            takeoff_overhead_s=overhead,
            reserve_s=c.reserve_s,
            wait_in_air=True,
        )

    def status(self) -> dict[str, Any]:
        """The vehicle and the current job, for ``GET /drone``."""
        with self._lock:
            pilot, job, error = self._pilot, self._job, self._link_error
        doc: dict[str, Any] = {
            "url": self.config.url,
            "link": False,
            "mode": None,
            "armed": None,
            "position": None,
            "battery_pct": None,
            "link_error": error,
            "job": None,
        }
        if pilot is not None and pilot.link_ok:
            try:
                x, y, alt = pilot.position_map()
                doc["position"] = {"x": x, "y": y, "alt": alt}
            except PilotError:
                pass
            doc |= {
                "link": True,
                "mode": pilot.mode,
                "armed": pilot.armed,
                "battery_pct": pilot.battery_remaining(),
                "link_error": None,
            }
        if job is not None:
            d = job.decision
            doc["job"] = {
                "decision_id": d.id,
                "robot_id": d.robot_id,
                "kind": d.kind,
                "step": d.step,
                "phase": job.phase,
            }
        return doc

    # --- the thread --------------------------------------------------------------------------

    def _run(self) -> None:
        last_try = -1e9
        while not self._stop.is_set():
            try:
                job = self._jobs.get(timeout=0.1)
            except queue.Empty:
                job = None
            if job is not None:
                self._run_job(job)
                self._idle_since = time.monotonic()
                continue
            if self._pilot is None and time.monotonic() - last_try >= self.config.reconnect_s:
                last_try = time.monotonic()
                self._try_connect()
            self._maybe_return_home()

    def _connect(self) -> Pilot:
        """The open link, reopened if it was lost; LinkLost when the vehicle is not there."""
        pilot = self._try_connect()
        if pilot is None:
            raise LinkLost(f"no link to the drone: {self._link_error}")
        return pilot

    def _try_connect(self) -> Pilot | None:
        with self._lock:
            pilot = self._pilot
        if pilot is not None and pilot.link_ok:
            return pilot
        if pilot is not None:
            self._drop_pilot(pilot, "link lost")
        c = self.config
        try:
            pilot = self._pilot_factory(
                PilotConfig(url=c.url, frame=c.frame, connect_timeout_s=c.connect_timeout_s)
            )
        except PilotError as exc:
            with self._lock:
                self._link_error = exc.reason
            return None
        log.info("drone link up on %s", c.url)
        with self._lock:
            self._pilot, self._link_error = pilot, ""
        return pilot

    def _drop_pilot(self, pilot: Pilot, why: str) -> None:
        with self._lock:
            if self._pilot is pilot:
                self._pilot = None
            self._link_error = why
        pilot.close()

    def _maybe_return_home(self) -> None:
        """No job for ``linger_s`` and still in the air: RTL (once)."""
        pilot = self._pilot
        if pilot is None or self._homing or not pilot.link_ok:
            return
        if not pilot.armed or time.monotonic() - self._idle_since < self.config.linger_s:
            return
        try:
            log.info("no job: returning home")
            pilot.rtl()
            self._homing = True
        except LinkLost as exc:
            self._drop_pilot(pilot, exc.reason)
        except PilotError as exc:
            log.warning("RTL failed: %s", exc.reason)
            self._homing = True  # do not insist every tick; the vehicle decides

    def _run_job(self, job: Job) -> None:
        d = job.decision
        with self._lock:
            self._queued.pop(d.id, None)
            self._job = job
        pilot: Pilot | None = None
        try:
            if job.cancelled is not None:
                raise JobEnded("cancelled", job.cancelled)
            pilot = self._connect()
            self._set_phase(job, "dispatched", "the drone took the job")
            self._fly(pilot, job)
        except JobEnded as end:
            self._end(job, end.status, end.reason)
        except ArmRefused as exc:
            self._end(job, "failed", f"arming refused: {exc.reason}")
        except LinkLost as exc:
            self._end(job, "failed", f"drone link lost: {exc.reason}")
            if pilot is not None:
                self._drop_pilot(pilot, exc.reason)
        except PilotError as exc:
            self._end(job, "failed", f"drone: {exc.reason}")
        except Exception as exc:  # a bug must not end the dispatcher
            log.exception("job %s crashed", d.id)
            self._end(job, "failed", f"dispatcher error: {exc}")
        finally:
            with self._lock:
                self._job = None
            self.handed_over.pop(d.id, None)

    def _end(self, job: Job, status: DecisionStatus, reason: str) -> None:
        if job.cancelled is not None:
            status, reason = "cancelled", job.cancelled
        log.info("decision %s %s: %s", job.decision.id, status, reason)
        job.phase = status
        job.report(job.decision.id, status, reason)

    def _set_phase(self, job: Job, status: DecisionStatus, reason: str) -> None:
        self._check_cancel(job)
        job.phase = status
        job.report(job.decision.id, status, reason)

    def _check_cancel(self, job: Job) -> None:
        if job.cancelled is not None:
            raise JobEnded("cancelled", job.cancelled)

    # --- one job -----------------------------------------------------------------------------

    def _fly(self, pilot: Pilot, job: Job) -> None:
        c, d = self.config, job.decision
        fleet = self._fleet
        if fleet is None:
            raise JobEnded("failed", "dispatcher not bound to the fleet")
        plan = fleet.plan_of(d.robot_id)
        plan_id = d.record.get("plan_id")
        if plan is None or plan.plan_id != plan_id:
            raise JobEnded("cancelled", "plan changed")
        from robots.motion import Plan

        target = Plan.from_waypoints(plan.waypoints, plan.step_length).points[d.step]
        tx, ty = float(target[0]), float(target[1])
        self._check_robot(fleet, job, before_step=True)
        self._homing = False
        self._airborne(pilot, job)
        self._note_first_ack(pilot, d.id)
        self._set_phase(job, "en_route", f"flying to ({tx:.1f}, {ty:.1f})")
        pilot.goto(tx, ty, c.takeoff_alt)
        deadline = time.monotonic() + c.job_timeout_s
        while True:
            self._watch(pilot, fleet, job, deadline, before_step=True)
            x, y, _ = pilot.position_map()
            if math.hypot(x - tx, y - ty) <= c.arrive_tol_m:
                break
            time.sleep(c.poll_s)
        msg = AssistMsg(
            schema="voa.assist/1",
            robot_id=d.robot_id,
            decision_id=d.id,
            kind=d.kind,  # type: ignore[arg-type]
            step=d.step,
            plan_id=plan_id,
        )
        fleet.send_assist(msg)
        self._set_phase(job, "assisting", f"over p_{d.step}; assist sent")
        q_trace = float(plan.noise.q[0][0] + plan.noise.q[1][1])
        seen_correcting = False
        sent_at = time.monotonic()
        while True:
            self._watch(pilot, fleet, job, deadline, before_step=False)
            b = fleet.belief_of(d.robot_id)
            if b is not None and b.step >= d.step:
                done, seen_correcting = _reset_seen(d.kind, d.step, b, q_trace, seen_correcting)
                if done:
                    self._set_phase(job, "completed", f"robot belief reset at step {d.step}")
                    return
                if b.step > d.step + 1 and not seen_correcting:
                    raise JobEnded("failed", f"robot passed step {d.step} without the reset")
            elif b is not None and time.monotonic() - sent_at >= 1.0:
                fleet.send_assist(msg)  # the robot keeps one pending assist: resending is safe
                sent_at = time.monotonic()
            time.sleep(c.poll_s)

    def _note_first_ack(self, pilot: Pilot, decision_id: str) -> None:
        """Time from the hand-over to the first acknowledged command sent for this job (none
        when the vehicle was already flying in GUIDED and needed no command)."""
        handed = self.handed_over.get(decision_id)
        if handed is None:
            return
        for t in list(pilot.timings):
            if t.requested_at >= handed:
                if t.acked_at is not None:
                    self.first_ack.observe(t.acked_at - handed)
                return

    def _airborne(self, pilot: Pilot, job: Job) -> None:
        """GUIDED, armed and at the cruise altitude (or already flying)."""
        c = self.config
        pilot.set_mode("GUIDED")
        self._check_cancel(job)
        _, _, alt = pilot.position_map()
        if pilot.armed and alt >= GROUND_M:
            return  # in the air (e.g. returning home): the goto takes it on
        if not pilot.armed:
            try:
                pilot.wait_ready(timeout=3.0)
            except PilotTimeout as exc:
                # Try anyway: a refusal then carries the vehicle's own reason.
                log.info("vehicle not ready (%s): arming anyway", exc.reason)
            pilot.arm()
        self._check_cancel(job)
        pilot.takeoff(c.takeoff_alt)

    def _watch(
        self, pilot: Pilot, fleet: FleetLink, job: Job, deadline: float, before_step: bool
    ) -> None:
        """Raise when the job must end now: cancelled, link, battery, robot, time."""
        self._check_cancel(job)
        if not pilot.link_ok:
            raise LinkLost("no HEARTBEAT from the vehicle (or the link closed)")
        self._check_battery(pilot)
        self._check_robot(fleet, job, before_step)
        if time.monotonic() > deadline:
            raise JobEnded("failed", f"job took longer than {self.config.job_timeout_s:g} s")

    def _check_battery(self, pilot: Pilot) -> None:
        c = self.config
        pct = pilot.battery_remaining()
        if pct is None:
            return
        x, y, _ = pilot.position_map()
        back = math.hypot(x - c.home[0], y - c.home[1]) / c.cruise_mps
        if pct / 100.0 * c.battery_s < back + c.reserve_s:
            raise JobEnded("failed", f"low battery: {pct:.0f}% left, needed to return home")

    def _check_robot(self, fleet: FleetLink, job: Job, before_step: bool) -> None:
        d = job.decision
        if not fleet.is_online(d.robot_id):
            raise JobEnded("cancelled", "robot offline")
        b = fleet.belief_of(d.robot_id)
        if b is None:
            return
        if b.plan_id != d.record.get("plan_id"):
            raise JobEnded("cancelled", "plan changed")
        # Relocation must reach the robot before it counts step l; localization by step l.
        last_ok = d.step - 1 if d.kind == "relocation" else d.step
        if before_step and (b.step > last_ok or (b.step == last_ok and b.correcting)):
            raise JobEnded("failed", f"robot reached step {b.step} before the drone arrived")


def _reset_seen(
    kind: str, step: int, b: BeliefMsg, q_trace: float, seen_correcting: bool
) -> tuple[bool, bool]:
    """(reset shown, corrective path seen) for a belief at or past the assisted ``step``.

    Relocation: the covariance restarts at step ``l`` — ``Σ_{l→k}`` has trace
    ``(k − l)·tr Q`` (the trace of a per-step ``Q`` does not depend on its direction).
    Localization: ``correcting`` at step ``l`` and then the plan resumed, or no correction
    needed (on ``p_l`` with zero covariance).
    """
    trace = b.cov[0][0] + b.cov[1][1]
    if kind == "relocation":
        expected = (b.step - step) * q_trace
        return abs(trace - expected) <= RESET_TOL * max(1.0, expected), False
    if b.correcting:
        return False, True
    if seen_correcting:
        return True, True
    return b.step == step and trace <= RESET_TOL, False
