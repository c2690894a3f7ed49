"""The drone side of a decision: :class:`DroneDispatcher` flies the helper to the robot.

One job at a time, on the dispatcher's own thread, through a :class:`~drone.client.pilot.Pilot`
(pymavlink, map metres).  A decision goes

    proposed → dispatched → en_route → assisting → completed | failed | cancelled

- ``dispatched``: the drone took the job (link up, vehicle answering);
- ``en_route``: GUIDED, armed, taking off / flying to the intercept point ``p_l``;
- ``assisting``: the drone is over ``p_l`` and the robot has been sent its
  ``robots/<id>/assist`` (kept pending by the robot until it reaches step ``l``);
- ``completed``: the robot's belief shows the reset — relocation: covariance ``Σ_{l→k}``
  (zero at step ``l``); localization and approx_localization: a corrective path driven,
  then the plan resumed (or, with no correction needed, the fix's covariance at step ``l``:
  zero, or at most the helper's ``R_h``).

approx_localization (docs/model.md §12) is flown as localization is — to the intercept
``p_l``, hovering over the robot for the fix, served up to step ``l`` itself — and its
assist carries the helper's fix covariance ``fix_cov`` (``DroneConfig.fix_cov``, R_h in the
map's frame; no measured ``fix``: the simulated robot draws it).

It follows the portable habits of ``spec/mavlink-vehicle.md`` through the Pilot: no reliance
on ACKs ArduCopter does not send, bounded resends, position targets confirmed from
telemetry.  Whatever ends a job early — the link (no HEARTBEAT), a refused command, a low
battery, the robot going offline or passing the step, a cancellation — ends the decision
``failed`` or ``cancelled`` with a reason, and the dispatcher goes on: the next job, or RTL
when none comes; a lost link is reopened in the background, so a restarted vehicle serves
later decisions.

A job that was in flight when the coordinator stopped (a ``kill -9``: the store reloads it
active) or when the link dropped is *taken back* once the link is up (:meth:`resume`; after a
dropped link the job itself waits up to ``relink_s`` for it): the dispatcher reads the
vehicle's real state — mode, armed, position, battery — and :func:`take_back` either resumes
the job toward the same intercept (still GUIDED, armed and in the air, and ``p_l`` still
reachable before the robot) with a history entry saying so, or ends it: ``cancelled`` when
the robot passed the step meanwhile, else ``failed`` with the reason (``coordinator
restarted; drone not on the job``, …).  A reloaded ``proposed`` decision is flown afresh.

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
from dataclasses import dataclass, field, replace
from typing import Any

from coordinator.service.metrics import LatencyWindow
from coordinator.service.shared import FleetLink, HelperView, StatusReport
from coordinator.service.store import Decision, DecisionStatus
from drone.client.mapframe import MapFrame
from drone.client.pilot import ArmRefused, LinkLost, Pilot, PilotConfig, PilotError, PilotTimeout
from drone.feasibility import DroneState, feasibility
from robots.wire.protocol import AssistMsg, BeliefMsg, PlanMsg

log = logging.getLogger("voa.dispatcher")

#: Vertical speed assumed when estimating a takeoff (ArduCopter's WPNAV_SPEED_UP, m/s).
CLIMB_MPS = 2.5
#: Below this map altitude the drone counts as on the ground.
GROUND_M = 0.5
#: A belief covariance trace this close to its expected value after a reset counts as reset.
RESET_TOL = 1e-6
#: Statuses of a job the drone may be busy with.
FLYING: tuple[DecisionStatus, ...] = ("dispatched", "en_route", "assisting")


@dataclass(frozen=True)
class DroneConfig:
    """The helper as the dispatcher flies it.  Distances are map metres; ``cruise_mps``,
    ``battery_s``, ``reserve_s`` and ``overhead_s`` are simulated (vehicle) seconds."""

    url: str
    frame: MapFrame
    #: Where it lands and charges until the vehicle reports its own HOME_POSITION.
    home: tuple[float, float] = (0.0, 0.0)
    #: Its name in the fleet of helpers (``d1``, ``d2``, … in ``--mavlink`` order).
    id: str = "d1"
    cruise_mps: float = 5.0
    takeoff_alt: float = 10.0
    battery_s: float = 1200.0
    reserve_s: float = 60.0
    overhead_s: float = 10.0
    arrive_tol_m: float = 1.5
    connect_timeout_s: float = 2.0
    reconnect_s: float = 1.0
    linger_s: float = 0.5  # idle this long after a job before returning home
    #: … and this long when the job's flight plan has more assists after it (§13): the
    #: coordinator re-plans from where the drone hovers and sends the next one.
    linger_planned_s: float = 3.0
    poll_s: float = 0.02
    job_timeout_s: float = 600.0  # wall seconds: a job never runs longer
    #: Wall seconds a job in flight waits for the link (back) before it fails.
    relink_s: float = 5.0
    #: Wall seconds a taken-back job waits for its robot to be heard after a restart.
    robot_wait_s: float = 3.0
    #: Wall seconds to wait for the vehicle's first position on a fresh link.
    state_wait_s: float = 2.0
    #: MAVLink 2 signing key of the link (drone/signing.py); None: unsigned.
    signing_key: bytes | None = field(default=None, repr=False)
    #: The helper's fix covariance R_h (map frame, m²): approx_localization's assists carry it.
    fix_cov: tuple[tuple[float, float], tuple[float, float]] = ((0.0, 0.0), (0.0, 0.0))


class JobEnded(Exception):
    """A job ends before ``completed``: with this status and reason."""

    def __init__(self, status: DecisionStatus, reason: str) -> None:
        super().__init__(reason)
        self.status = status
        self.reason = reason


@dataclass(frozen=True)
class Interruption:
    """What stopped a job in flight: ``event`` names it in a resumption ("resumed after …"),
    ``ended`` starts the reason when the job has to end because of it."""

    event: str
    ended: str


RESTART = Interruption("coordinator restart", "coordinator restarted")


def link_loss(reason: str) -> Interruption:
    return Interruption(f"drone link loss ({reason})", f"drone link lost ({reason}) and back")


@dataclass(frozen=True)
class VehicleState:
    """The vehicle as read from its telemetry: ``position`` (x, y, alt) map metres,
    ``battery_pct`` 0–100 or None when not reported."""

    mode: str | None
    armed: bool
    position: tuple[float, float, float]
    battery_pct: float | None


@dataclass
class Job:
    decision: Decision
    report: StatusReport
    phase: str = "queued"
    cancelled: str | None = None
    #: Set when the job is taken back after an interruption (None: a fresh dispatch).
    interrupted: Interruption | None = None


class DroneDispatcher:
    """The :class:`~coordinator.service.shared.Dispatcher` of a MAVLink drone.

    ``bind(fleet)`` then ``start()``; ``close()`` ends the thread and the link.
    ``pilot_factory`` opens the link (a test may substitute it).
    """

    def __init__(
        self, config: DroneConfig, pilot_factory: Callable[[PilotConfig], Pilot] = Pilot
    ) -> None:
        self.config = config
        self.has_drone = True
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
        self._linger = config.linger_s
        self._homing = False
        #: An operator asked for RTL: sent at once, without the idle wait (then cleared).
        self._rtl_now = threading.Event()
        #: Sent home by an operator: no new job until the vehicle has landed (disarmed).
        self._sent_home = threading.Event()
        #: perf_counter time each decision was handed over (for the decision-to-ACK figure).
        self.handed_over: dict[str, float] = {}
        #: Decision handed over → the vehicle's first COMMAND_ACK for it (``/metrics``).
        self.first_ack = LatencyWindow()

    # --- lifecycle ---------------------------------------------------------------------------

    def bind(self, fleet: FleetLink) -> None:
        self._fleet = fleet

    def start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(
                target=self._run, name=f"voa-drone-{self.config.id}", daemon=True
            )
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

    def resume(self, decision: Decision, report: StatusReport) -> None:
        """Take back ``decision``, active when the coordinator stopped: once the link is up,
        the vehicle's real state decides whether it carries on or ends (:func:`take_back`).
        Queued before any new job, so the drone is not sent home first."""
        job = Job(decision, report, phase=decision.status, interrupted=RESTART)
        with self._lock:
            self._queued[decision.id] = job
        self._jobs.put(job)

    def cancel(self, decision_id: str, reason: str) -> None:
        with self._lock:
            for job in (self._job, self._queued.get(decision_id)):
                if job is not None and job.decision.id == decision_id:
                    job.cancelled = reason

    def return_home(self, reason: str, drone_id: str | None = None) -> bool:
        """Cancel the current and queued jobs; the thread sends RTL as soon as they end, and
        the drone takes no new job (``helper_state`` is None) until it has landed.  False for
        another drone's ``drone_id``."""
        if drone_id not in (None, self.config.id):
            return False
        self._sent_home.set()
        with self._lock:
            for job in (self._job, *self._queued.values()):
                if job is not None and job.cancelled is None:
                    job.cancelled = reason
        self._rtl_now.set()
        return True

    # --- read side ---------------------------------------------------------------------------

    def helper_state(self) -> DroneState | None:
        """The helper for feasibility (drone/feasibility.py) from the vehicle's real state, or
        None when it cannot take a job now (no link, no position, or busy)."""
        with self._lock:
            busy = self._job is not None or bool(self._queued)
        return None if busy else self.vehicle_state()

    def helpers(self) -> list[HelperView]:
        return [HelperView(self.config.id, self.vehicle_state(), self.busy_with())]

    def vehicle_state(self) -> DroneState | None:
        """The vehicle's real state, busy or not (None: no link or position, or on its way
        home after an operator's RTL).  Home is where the vehicle says (HOME_POSITION), else
        the configured one."""
        with self._lock:
            pilot = self._pilot
        if pilot is None or not pilot.link_ok:
            return None
        if self._sent_home.is_set():
            if pilot.armed or self._rtl_now.is_set():
                return None  # on its way home: free once it has landed
            self._sent_home.clear()
        try:
            x, y, alt = pilot.position_map()
        except PilotError:
            return None
        c = self.config
        pct = pilot.battery_remaining()
        overhead = c.overhead_s + (c.takeoff_alt / CLIMB_MPS if alt < GROUND_M else 0.0)
        return DroneState(
            position=(x, y),
            home=self.home(pilot),
            cruise_speed_mps=c.cruise_mps,
            battery_left_s=c.battery_s * (100.0 if pct is None else pct) / 100.0,
            takeoff_overhead_s=overhead,
            reserve_s=c.reserve_s,
            wait_in_air=True,
            landed=alt < GROUND_M and not pilot.armed,
        )

    def home(self, pilot: Pilot | None = None) -> tuple[float, float]:
        """Map (x, y) of the vehicle's home: its HOME_POSITION once heard, else the
        configured one (a drone booted elsewhere than ``--helper-home`` lands at its own)."""
        pilot = self._pilot if pilot is None else pilot
        g = None if pilot is None else pilot.home
        if g is None:
            return self.config.home
        x, y, _ = self.config.frame.from_global(
            round(g.lat_deg * 1e7), round(g.lon_deg * 1e7), g.alt_m
        )
        return (x, y)

    def busy_with(self) -> Decision | None:
        """The decision the drone flies now or has queued next (None: idle)."""
        with self._lock:
            job = self._job or next(iter(self._queued.values()), None)
        return None if job is None else job.decision

    def status(self) -> dict[str, Any]:
        """The vehicle and the current job, for ``GET /drone``."""
        with self._lock:
            pilot, job, error = self._pilot, self._job, self._link_error
        doc: dict[str, Any] = {
            "id": self.config.id,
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
                flight = job.decision.record.flight
                more = flight is not None and len(flight.sequence) > 1
                self._linger = self.config.linger_planned_s if more else self.config.linger_s
                continue
            pilot = self._pilot
            down = pilot is None or not pilot.link_ok  # a dead link is reopened too
            if down and time.monotonic() - last_try >= self.config.reconnect_s:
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
                PilotConfig(
                    url=c.url,
                    frame=c.frame,
                    connect_timeout_s=c.connect_timeout_s,
                    signing_key=c.signing_key,
                )
            )
        except PilotError as exc:
            with self._lock:
                self._link_error = exc.reason
            return None
        log.info("drone %s link up on %s", c.id, c.url)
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
        """No job for ``linger_s`` and still in the air: RTL (once); at once when an
        operator asked for it."""
        pilot = self._pilot
        asked = self._rtl_now.is_set()
        if pilot is None or (self._homing and not asked) or not pilot.link_ok:
            return
        if not pilot.armed:
            self._rtl_now.clear()  # on the ground already: nothing to bring home
            return
        if not asked and time.monotonic() - self._idle_since < self._linger:
            return
        try:
            log.info(
                "drone %s returning home%s", self.config.id, " (operator)" if asked else ": no job"
            )
            self._rtl_now.clear()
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
        try:
            self._attempt(job)
        except JobEnded as end:
            self._end(job, end.status, end.reason)
        except ArmRefused as exc:
            self._end(job, "failed", f"arming refused: {exc.reason}")
        except LinkLost as exc:
            self._end(job, "failed", f"drone link lost: {exc.reason}")
        except PilotError as exc:
            self._end(job, "failed", f"drone: {exc.reason}")
        except Exception as exc:  # a bug must not end the dispatcher
            log.exception("job %s crashed", d.id)
            self._end(job, "failed", f"dispatcher error: {exc}")
        finally:
            with self._lock:
                self._job = None
            self.handed_over.pop(d.id, None)

    def _attempt(self, job: Job) -> None:
        """Fly ``job`` (or take it back); a link lost on the way is waited for up to
        ``relink_s`` and the job taken back on the new link, as after a restart."""
        if job.cancelled is not None:
            raise JobEnded("cancelled", job.cancelled)
        if job.interrupted is None:
            pilot = self._connect()
        else:
            try:
                pilot = self._await_link(job)
            except LinkLost as exc:
                raise JobEnded("failed", f"{job.interrupted.ended}; {exc.reason}") from None
        while True:
            try:
                if job.interrupted is None:
                    self._set_phase(job, "dispatched", "the drone took the job")
                    self._fly(pilot, job)
                else:
                    self._take_back(pilot, job, job.interrupted)
                return
            except LinkLost as exc:
                self._drop_pilot(pilot, exc.reason)
                if job.phase not in FLYING:  # not taken on: nothing to take back
                    raise
                log.info("decision %s: drone link lost (%s), waiting", job.decision.id, exc.reason)
                job.interrupted = link_loss(exc.reason)
                try:
                    pilot = self._await_link(job)
                except LinkLost:
                    raise exc from None

    def _await_link(self, job: Job) -> Pilot:
        """The link, retried every ``reconnect_s`` for ``relink_s``; LinkLost after that."""
        deadline = time.monotonic() + self.config.relink_s
        while True:
            self._check_cancel(job)
            pilot = self._try_connect()
            if pilot is not None:
                return pilot
            if time.monotonic() >= deadline or self._stop.is_set():
                raise LinkLost(f"no link to the drone: {self._link_error}")
            self._stop.wait(self.config.reconnect_s)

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

    def _target(self, job: Job) -> tuple[FleetLink, PlanMsg, tuple[float, float]]:
        """The fleet, the robot's plan (still the decision's) and ``p_l`` in map metres."""
        fleet, d = self._fleet, job.decision
        if fleet is None:
            raise JobEnded("failed", "dispatcher not bound to the fleet")
        plan = fleet.plan_of(d.robot_id)
        if plan is None or plan.plan_id != d.record.plan_id:
            raise JobEnded("cancelled", "plan changed")
        from robots.model.motion import Plan

        target = Plan.from_waypoints(plan.waypoints, plan.step_length).points[d.step]
        return fleet, plan, (float(target[0]), float(target[1]))

    def _fly(self, pilot: Pilot, job: Job) -> None:
        c, d = self.config, job.decision
        fleet, plan, (tx, ty) = self._target(job)
        self._check_robot(fleet, job, before_step=True)
        self._homing = False
        self._airborne(pilot, job)
        self._note_first_ack(pilot, d.id)
        self._set_phase(job, "en_route", f"flying to ({tx:.1f}, {ty:.1f})")
        deadline = time.monotonic() + c.job_timeout_s
        self._approach(pilot, fleet, job, plan, (tx, ty), deadline)

    def _take_back(self, pilot: Pilot, job: Job, why: Interruption) -> None:
        """Carry on with a job interrupted by ``why`` from what the vehicle is doing now, or
        end it (:func:`take_back` decides); a never-flown ``proposed`` one is flown afresh."""
        d = job.decision
        belief = self._await_robot(job, why)
        fleet, plan, target = self._target(job)
        if job.phase == "proposed":
            job.interrupted = None
            self._set_phase(job, "dispatched", f"the drone took the job after a {why.event}")
            self._fly(pilot, job)
            return
        vehicle = self._vehicle_state(pilot)
        status, reason = take_back(
            job.phase,
            d.kind,
            d.step,
            (belief.step, belief.correcting),
            target,
            plan.step_length / plan.speed,
            vehicle,
            replace(self.config, home=self.home(pilot)),
            why,
        )
        log.info("decision %s taken back (%s): %s %s", d.id, job.phase, status, reason)
        if status not in ("en_route", "assisting"):
            raise JobEnded(status, reason)
        self._homing = False
        deadline = time.monotonic() + self.config.job_timeout_s
        if status == "assisting":
            self._assist(pilot, fleet, job, plan, deadline, reason=reason)
            return
        self._set_phase(job, "en_route", reason)
        self._approach(pilot, fleet, job, plan, target, deadline)

    def _await_robot(self, job: Job, why: Interruption) -> BeliefMsg:
        """The robot's belief once it is online with a plan and a belief (a restarted
        coordinator hears them within a second or so), for at most ``robot_wait_s``."""
        fleet, rid = self._fleet, job.decision.robot_id
        if fleet is None:
            raise JobEnded("failed", "dispatcher not bound to the fleet")
        deadline = time.monotonic() + self.config.robot_wait_s
        while True:
            self._check_cancel(job)
            online, belief = fleet.is_online(rid), fleet.belief_of(rid)
            if online and belief is not None and fleet.plan_of(rid) is not None:
                return belief
            if time.monotonic() >= deadline:
                if not online:
                    raise JobEnded("cancelled", "robot offline")
                raise JobEnded("cancelled", f"{why.ended}; no plan or belief from {rid}")
            time.sleep(self.config.poll_s)

    def _vehicle_state(self, pilot: Pilot) -> VehicleState:
        """Mode, armed, position and battery from the link's telemetry (its first position
        is awaited for ``state_wait_s``)."""
        deadline = time.monotonic() + self.config.state_wait_s
        while True:
            if not pilot.link_ok:
                raise LinkLost("no HEARTBEAT from the vehicle (or the link closed)")
            try:
                position = pilot.position_map()
            except PilotError:
                if time.monotonic() >= deadline:
                    raise PilotTimeout(
                        f"no position from the vehicle within {self.config.state_wait_s:g} s"
                    ) from None
                time.sleep(self.config.poll_s)
                continue
            return VehicleState(pilot.mode, pilot.armed, position, pilot.battery_remaining())

    def _approach(
        self,
        pilot: Pilot,
        fleet: FleetLink,
        job: Job,
        plan: PlanMsg,
        target: tuple[float, float],
        deadline: float,
    ) -> None:
        """Fly to ``target`` (map metres), send the assist there and see it through."""
        c = self.config
        tx, ty = target
        pilot.goto(tx, ty, c.takeoff_alt)
        while True:
            self._watch(pilot, fleet, job, deadline, before_step=True)
            x, y, _ = pilot.position_map()
            if math.hypot(x - tx, y - ty) <= c.arrive_tol_m:
                break
            time.sleep(c.poll_s)
        self._assist(pilot, fleet, job, plan, deadline, reason=None)

    def _assist(
        self,
        pilot: Pilot,
        fleet: FleetLink,
        job: Job,
        plan: PlanMsg,
        deadline: float,
        reason: str | None,
    ) -> None:
        """Over ``p_l``: send the assist (again while the robot has not reached the step) and
        wait for its belief to show the reset.  ``reason``: the ``assisting`` entry's (None:
        the assist is sent first, as on arrival)."""
        c, d = self.config, job.decision
        held = fleet.belief_of(d.robot_id)  # its run: an assist replayed into another is refused
        run_id = held.run_id if held is not None else None
        msg = assist_message(d, run_id, c.fix_cov, _measured(fleet, d, plan))
        if reason is None:
            fleet.send_assist(msg)
            self._set_phase(job, "assisting", f"over p_{d.step}; assist sent")
            sent_at = time.monotonic()
        else:
            self._set_phase(job, "assisting", reason)
            sent_at = -math.inf  # sent again below unless the robot is already at the step
        q_trace = float(plan.noise.q[0][0] + plan.noise.q[1][1])
        fix_trace = c.fix_cov[0][0] + c.fix_cov[1][1] if d.kind == "approx_localization" else 0.0
        seen_correcting = False
        while True:
            self._watch(pilot, fleet, job, deadline, before_step=False)
            b = fleet.belief_of(d.robot_id)
            if b is not None and b.step >= d.step:
                done, seen_correcting = _reset_seen(
                    d.kind, d.step, b, q_trace, seen_correcting, fix_trace
                )
                if done:
                    self._set_phase(job, "completed", f"robot belief reset at step {d.step}")
                    return
                if b.step > d.step + 1 and not seen_correcting:
                    raise JobEnded("failed", f"robot passed step {d.step} without the reset")
            elif b is not None and time.monotonic() - sent_at >= 1.0:
                if plan.measured_fix:  # the newest measurement of where the robot is
                    msg = assist_message(d, run_id, c.fix_cov, _measured(fleet, d, plan))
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
        hx, hy = self.home(pilot)
        back = math.hypot(x - hx, y - hy) / c.cruise_mps
        if pct / 100.0 * c.battery_s < back + c.reserve_s:
            raise JobEnded("failed", f"low battery: {pct:.0f}% left, needed to return home")

    def _check_robot(self, fleet: FleetLink, job: Job, before_step: bool) -> None:
        d = job.decision
        if not fleet.is_online(d.robot_id):
            raise JobEnded("cancelled", "robot offline")
        b = fleet.belief_of(d.robot_id)
        if b is None:
            return
        if b.plan_id != d.record.plan_id:
            raise JobEnded("cancelled", "plan changed")
        # Relocation must reach the robot before it counts step l; localization by step l.
        last_ok = d.step - 1 if d.kind == "relocation" else d.step
        if before_step and (b.step > last_ok or (b.step == last_ok and b.correcting)):
            raise JobEnded("failed", f"robot reached step {b.step} before the drone arrived")


def take_back(
    phase: str,
    kind: str,
    step: int,
    robot: tuple[int, bool],
    target: tuple[float, float],
    step_duration_s: float,
    vehicle: VehicleState,
    config: DroneConfig,
    why: Interruption,
) -> tuple[DecisionStatus, str]:
    """What becomes of a job in ``phase`` interrupted by ``why``: ``(status, reason)``.

    ``robot`` is the robot's (step, correcting) now, ``target`` ``p_l`` (map metres),
    ``step_duration_s`` the robot's seconds per step.  The drone is *on the job* when it is
    armed, in GUIDED and in the air (what it was left doing: the dispatcher's own target).

    - ``assisting`` and on the job: resumed over ``p_l`` (the robot's belief decides);
    - the robot passed the step (relocation counts step ``l`` at arrival, so ``l − 1`` is
      the last step it may be at; localization ``l``, not yet correcting): ``cancelled``;
    - not on the job: ``failed``, ``<why>; drone not on the job``;
    - ``p_l`` out of reach in time or battery (drone/feasibility.py from the real position,
      no take-off, waiting in the air): ``failed`` saying which;
    - else ``en_route``: resumed toward ``p_l``.
    """
    x, y, alt = vehicle.position
    on_job = vehicle.armed and vehicle.mode == "GUIDED" and alt >= GROUND_M
    where = f"{vehicle.mode} at ({x:.1f}, {y:.1f}, {alt:.1f})"
    if phase == "assisting" and on_job:
        return "assisting", f"resumed after {why.event}: {where}, over p_{step}"
    robot_step, correcting = robot
    last_ok = step - 1 if kind == "relocation" else step
    if robot_step > last_ok or (robot_step == last_ok and correcting):
        return "cancelled", f"{why.ended}; robot passed step {step}"
    if not on_job:
        return "failed", f"{why.ended}; drone not on the job"
    pct = 100.0 if vehicle.battery_pct is None else vehicle.battery_pct
    helper = DroneState(
        position=(x, y),
        home=config.home,
        cruise_speed_mps=config.cruise_mps,
        battery_left_s=config.battery_s * pct / 100.0,
        reserve_s=config.reserve_s,
        wait_in_air=True,
    )
    f = feasibility(helper, robot_step, step_duration_s, [step], [target])
    # "Passed" is decided above (localization may still be served at the robot's own step).
    if f.flight_s[0] > f.robot_s[0]:
        return "failed", (
            f"{why.ended}; p_{step} out of reach in time "
            f"({f.flight_s[0]:.0f} s to fly, robot there in {f.robot_s[0]:.0f} s)"
        )
    if not f.in_range[0]:
        return "failed", f"{why.ended}; not enough battery left for p_{step} and home"
    return "en_route", (
        f"resumed after {why.event}: {where}, flying on to ({target[0]:.1f}, {target[1]:.1f})"
    )


def _measured(fleet: FleetLink, d: Decision, plan: PlanMsg) -> tuple[float, float] | None:
    """Where the helper measures the robot to be, for a robot that takes a measured fix
    (``PlanMsg.measured_fix``: a ROS 2 robot's initialpose): the simulated drone reads the
    robot's reported truth.  None for our simulated robots (they draw their own fix) and
    for relocation."""
    if not plan.measured_fix or d.kind == "relocation":
        return None
    truth = fleet.truth_of(d.robot_id)
    return None if truth is None else truth.position


def assist_message(
    d: Decision,
    run_id: str | None,
    fix_cov: tuple[tuple[float, float], tuple[float, float]],
    fix: tuple[float, float] | None = None,
) -> AssistMsg:
    """The assist of decision ``d`` for the robot's run ``run_id``: approx_localization's
    carries the helper's fix covariance ``fix_cov`` (the wire requires it there and refuses
    it for the other kinds), a localization of a robot that takes a measured fix the
    position ``fix``."""
    return AssistMsg(
        schema="voa.assist/1",
        robot_id=d.robot_id,
        decision_id=d.id,
        kind=d.kind,
        step=d.step,
        plan_id=d.record.plan_id,
        run_id=run_id,
        fix_cov=fix_cov if d.kind == "approx_localization" else None,
        fix=fix,  # None: a simulated robot draws its own
    )


def _reset_seen(
    kind: str,
    step: int,
    b: BeliefMsg,
    q_trace: float,
    seen_correcting: bool,
    fix_trace: float = 0.0,
) -> tuple[bool, bool]:
    """(reset shown, corrective path seen) for a belief at or past the assisted ``step``.

    Relocation: the covariance restarts at step ``l`` — ``Σ_{l→k}`` has trace
    ``(k − l)·tr Q`` (the trace of a per-step ``Q`` does not depend on its direction).
    Localization: ``correcting`` at step ``l`` and then the plan resumed, or no correction
    needed (on ``p_l`` with zero covariance).  approx_localization likewise, its belief
    after a fix needing no correction being the Kalman posterior ``P_0``, whose trace is at
    most ``fix_trace`` (tr R_h: the posterior is below the fix's own covariance).
    """
    trace = b.cov[0][0] + b.cov[1][1]
    if kind == "relocation":
        expected = (b.step - step) * q_trace
        return abs(trace - expected) <= RESET_TOL * max(1.0, expected), False
    if b.correcting:
        return False, True
    if seen_correcting:
        return True, True
    return b.step == step and trace <= fix_trace + RESET_TOL * max(1.0, fix_trace), False
