"""The coordinator's imperative shell: bus in, VOA and decisions out, store behind.

Threads and what they own:

- zenoh callback threads (plans, beliefs, liveliness, plan replies) only update
  :class:`~coordinator.service.fleet.FleetState` under ``self._lock``, mark robots dirty and
  wake the worker; they never compute VOA (a slow callback blocks zenoh's receive thread);
- the VOA thread hands robots whose inputs changed (``debounce_s`` after they first did, so a
  burst of beliefs costs one computation) to the worker processes of
  :class:`~coordinator.service.voa_pool.VoaPool` as a pipeline, stores the scores that come back,
  and chooses (``_decide``, a millisecond under the lock);
- the recorder thread completes each chosen decision's record, stores it, and only then
  publishes and dispatches it (``_record``);
- the REST handlers read snapshots under the same lock, on the event loop (memory and
  sub-millisecond SQLite reads) or in FastAPI's thread pool (whole records).

A decision is *active* while its status is in ``store.ACTIVE`` and its robot is online on
the decision's plan.  An active decision holds its robot (one decision per robot) and the
helper (one helper).  Without a :class:`Dispatcher` a decision ends ``proposed``; it stops
being active when the robot passes the step.  With one, the dispatcher ends it (completed,
failed or cancelled); a dispatcher that also offers ``helper_state()`` (the drone's real
position and battery, :class:`coordinator.service.dispatcher.DroneDispatcher`) decides which
candidates are feasible (spec §10), and gets the service as its
:class:`~coordinator.service.dispatcher.FleetLink` (beliefs, liveliness, the assist publisher).
After a restart the decisions reloaded active go back to a dispatcher that can take them back
(:class:`Resumer`), before any new one: it resumes or ends each from the drone's real state.

Truth (``robots/<id>/truth``) is read for evaluation records only: a completed decision's
record gains ``outcome`` — the executed cost when the assist took effect and when the
mission ended, next to the predicted VOA.  It never enters a decision.  A robot
whose liveliness token goes away is offline at once and its active decision is cancelled
(reason ``robot offline``); after a router restart every token goes and comes back within ~1 s,
so such a restart cancels the decisions that were active (documented, accepted).
"""

from __future__ import annotations

import hashlib
import logging
import queue
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from types import TracebackType
from typing import Any, Protocol, runtime_checkable

from coordinator.decide.normalise import Intercept, Scored, candidate_lattice, choose
from coordinator.decide.scoring import (
    KindScores,
    RobotScores,
    TableJob,
    TableResult,
    VoaTable,
    as_cov,
    best_candidate,
    fill_job,
    intercepts_of,
    score_table,
)
from coordinator.service.fleet import EARLY_BELIEFS_MAX, FleetState, MsgKind, RobotView
from coordinator.service.metrics import Histogram, LatencyWindow
from coordinator.service.records import decision_json, record_json, robot_fragment, robots_json
from coordinator.service.store import (
    ACTIVE,
    Decision,
    DecisionStatus,
    RobotEvent,
    StatusChange,
    Store,
    TransitionError,
)
from coordinator.service.voa_pool import MAX_CHUNK, VoaPool
from coordinator.settings import CoordinatorSettings
from drone.feasibility import DroneState
from robots.model.costmap import CostMap

log = logging.getLogger("voa.coordinator")

DECISION_SCHEMA = "voa.decision/1"
#: Decisions are taken at most this often while scores change, and at least this often
#: otherwise (active decisions are released as their robots pass their step).
DECIDE_INTERVAL_S = 0.02
IDLE_DECIDE_S = 0.5
#: A plan query is sent at most this often per robot (beliefs of an unknown robot trigger it).
PLAN_QUERY_INTERVAL_S = 1.0
#: Steps of a table computed per fill piece: a piece holds a worker about as long as a first
#: answer does, so a robot waiting for one never queues behind a whole plan's worth.
FILL_STEPS = 15
#: A chunk of jobs for the pool holds about this much engine time: on a fine map a robot's
#: table costs ~0.2 s, and a belief that arrives while its robot's job waits in a chunk waits
#: for the whole chunk, so chunks shrink to one job there; on small maps, where a job costs a
#: millisecond and the chunk's round trip as much, they grow to ``MAX_CHUNK``.
CHUNK_BUDGET_S = 0.05
#: Weight of the newest job in the running mean of a job's engine time.
JOB_SECONDS_WEIGHT = 0.2
#: After a restart, reloaded decisions of robots not seen online within this time are dropped.
RELOAD_GRACE_S = 3.0

StatusReport = Callable[[str, DecisionStatus, str], None]


class Dispatcher(Protocol):
    """Takes a decision to the helper (the drone issue implements it).  It reports progress
    through ``report(decision_id, status, reason)`` from any thread."""

    def dispatch(self, decision: Decision, report: StatusReport) -> None: ...

    def cancel(self, decision_id: str, reason: str) -> None: ...


@runtime_checkable
class HelperSource(Protocol):
    """A dispatcher that knows its drone's real state (``None``: it cannot take a job)."""

    def helper_state(self) -> DroneState | None: ...


@runtime_checkable
class Resumer(Protocol):
    """A dispatcher that can take back a decision that was active when the coordinator
    stopped (it reads the drone's real state and resumes or ends it)."""

    def resume(self, decision: Decision, report: StatusReport) -> None: ...


def decision_id(robot_id: str, plan_id: str, kind: str, step: int, seq: int, epoch: float) -> str:
    """Deterministic: the same inputs name the same decision, so replays are no-ops.
    ``epoch`` (when the robot last came online or changed plan) separates a restarted robot
    process, whose seeded simulation repeats the very same (plan, seq, step) sequence."""
    text = f"{robot_id}|{plan_id}|{kind}|{step}|{seq}|{epoch:.6f}"
    return "d-" + hashlib.sha256(text.encode()).hexdigest()[:16]


class Service:
    """``with Service(settings, store, cmap) as service:`` joins the bus and runs the worker."""

    def __init__(
        self,
        settings: CoordinatorSettings,
        store: Store,
        cmap: CostMap,
        dispatcher: Dispatcher | None = None,
        clock: Callable[[], float] = time.time,
    ) -> None:
        from robots.wire.protocol import Keys

        self.settings = settings
        self.store = store
        self.cmap = cmap
        self.dispatcher = dispatcher
        self._clock = clock
        self.keys = Keys(settings.fleet)
        self.fleet = FleetState(self.keys)
        self._lock = threading.RLock()
        #: Robots whose VOA inputs changed → when they first did (monotonic s), oldest first.
        self._dirty: dict[str, float] = {}
        #: Robots with a job in the pool → the view it was made from (VOA thread only).
        self._in_flight: dict[str, RobotView] = {}
        #: Robots due for a new table while the pool had no room → since when (VOA thread).
        self._blocked: dict[str, float] = {}
        #: Why a robot's next table is computed, when not for its first belief (VOA thread).
        self._why_new: dict[str, str] = {}
        #: Tables being filled in: robots with pieces queued or out, and the queue (VOA thread).
        self._filling: set[str] = set()
        self._fill_queue: deque[tuple[str, str]] = deque()
        self._fills_out = 0
        self._chunks_out = 0
        self._max_chunks = 2 * max(1, settings.workers)
        #: Running mean of one job's engine seconds (None until the first comes back).
        self._job_seconds: float | None = None
        self._results: queue.SimpleQueue[list[TableResult]] = queue.SimpleQueue()
        self._last_decide = 0.0
        self._scored_since_decide = False
        self._scores: dict[str, RobotScores] = {}
        #: Each robot's VOA table (VOA thread only; ``_tables_stale`` says which to drop).
        self._tables: dict[str, VoaTable] = {}
        #: When (perf_counter) each robot's table came back from the engine (VOA thread): a
        #: belief received before then waited for the engine, whatever path scored it.
        self._table_ready: dict[str, float] = {}
        #: Status changes the lifecycle does not allow, refused (``store.TRANSITIONS``).
        self.refused_transitions = 0
        #: Robots whose table an event made stale (plan, assist, offline) → why; any thread.
        self._tables_stale: dict[str, str] = {}
        self._active: dict[str, Decision] = {}
        self._plan_asked: dict[str, float] = {}
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._worker: threading.Thread | None = None
        #: Decisions chosen but not stored yet → the reason of a cancellation that reached
        #: them meanwhile (None: none did); the recorder thread stores them in order.
        self._unrecorded: dict[str, str | None] = {}
        self._to_record: queue.Queue[tuple[Decision, Any] | None] = queue.Queue()
        self._recorder: threading.Thread | None = None
        self._pool: VoaPool | None = None
        self._bus: Any = None
        self._bus_cm: Any = None
        self._publisher: Any = None
        self._started = 0.0
        self._reloaded: set[str] = set()
        #: Latest truth per robot and completed decisions awaiting their final cost
        #: (evaluation only: never read when deciding).
        self._truths: dict[str, Any] = {}
        #: Completed decisions (id, seq of the belief that showed the assist) per robot whose
        #: outcome still waits for a truth (the one of that seq, or the final one).
        self._awaiting_outcome: dict[str, list[_PendingOutcome]] = {}
        self.voa_seconds = Histogram()
        #: Belief received (callback entry) → VOA from it stored, per belief that got there.
        self.belief_latency = LatencyWindow()
        #: Accepted beliefs replaced by a newer one before a VOA from them was stored.
        self.beliefs_superseded = 0
        #: Beliefs scored from their robot's table (it followed the model's prediction).
        self.table_hits = 0
        #: Tables computed, by why the robot's previous table could not serve its belief.
        self.table_computations: Counter[str] = Counter()
        #: Pieces of tables filled in after their first answer.
        self.table_fills = 0
        self._pending: dict[str, tuple[int, float]] = {}
        #: When a belief refused for want of its plan came, per robot, in case the plan follows.
        self._early_received: dict[str, float] = {}
        #: Beliefs scored since the last decision cycle: (received, path); under the lock.
        self._to_decide: list[tuple[float, str]] = []
        #: Belief received → the first decision cycle whose inputs include it, by whether
        #: its scores came from the robot's table (``table``) or waited for the engine.
        self.decision_latency = {"table": LatencyWindow(), "recompute": LatencyWindow()}
        self.compute_errors = 0
        self.published: Counter[str] = Counter()

    # --- lifecycle ---------------------------------------------------------------------------

    def __enter__(self) -> Service:
        from robots.wire.bus import BusSettings, open_session

        self._started = self._clock()
        for d in self.store.active_decisions():
            self._active[d.robot_id] = d
            self._reloaded.add(d.id)
        if self._active:
            log.info("reloaded %d active decision(s) from the store", len(self._active))
        bus_settings = BusSettings(
            mode="client", connect=tuple(self.settings.connect), fleet=self.settings.fleet
        )
        self._bus_cm = open_session(bus_settings)
        self._bus = self._bus_cm.__enter__()
        try:
            self._declare()
        except BaseException:
            self._bus_cm.__exit__(None, None, None)
            raise
        self._pool = VoaPool(self.settings, self.cmap, self.settings.workers)
        self._worker = threading.Thread(target=self._run, name="voa-worker", daemon=True)
        self._recorder = threading.Thread(
            target=self._record_loop, name="voa-recorder", daemon=True
        )
        self._worker.start()
        self._recorder.start()
        # A drone dispatcher flies through this service's view of the fleet.
        bind = getattr(self.dispatcher, "bind", None)
        if bind is not None:
            bind(self)
        if isinstance(self.dispatcher, Resumer):
            # Reloaded decisions go back to the drone before any new one: it resumes or ends
            # each from the vehicle's real state, so none holds the helper forever.
            for d in self._active.values():
                self.dispatcher.resume(d, self.report)
        if bind is not None:
            self.dispatcher.start()  # type: ignore[union-attr]
        log.info(
            "coordinator up: fleet %s via %s, map %s (%s), normalisation %s",
            self.settings.fleet,
            ",".join(self.settings.connect),
            self.settings.map,
            self.cmap.version,
            self.settings.normalisation,
        )
        return self

    def _declare(self) -> None:
        from robots.wire.protocol import encoding_of

        bus, keys = self._bus, self.keys
        self._publisher = bus.publisher(keys.decisions, encoding_of(DECISION_SCHEMA))
        bus.subscribe(keys.all_plans(), lambda s: self._on_sample("plan", s))
        bus.subscribe(keys.all_beliefs(), lambda s: self._on_sample("belief", s))
        bus.subscribe(keys.all_truths(), self._on_truth)
        bus.subscribe_liveliness(keys.all_alive_robots(), self._on_alive, history=True)
        bus.token(keys.alive_coordinator)
        self._ask_plans(keys.all_plans())

    def __exit__(
        self, t: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None
    ) -> None:
        self._stop.set()
        self._wake.set()
        if self._worker is not None:
            self._worker.join(timeout=15)
        if self._recorder is not None:  # what was chosen is stored before the bus closes
            self._to_record.put(None)
            self._recorder.join(timeout=15)
        if self._pool is not None:
            self._pool.close()
        close = getattr(self.dispatcher, "close", None)
        if close is not None:
            close()
        if self._bus_cm is not None:
            self._bus_cm.__exit__(None, None, None)
            self._bus = None
        log.info("coordinator stopped")

    @property
    def connected(self) -> bool:
        """The session is open and reaches at least one router (a client has no other path)."""
        bus = self._bus
        if bus is None or self._stop.is_set():
            return False
        try:
            return bool(list(bus.session.info.routers_zid()))
        except Exception:  # a closing session: not connected
            return False

    # --- zenoh callbacks (zenoh's threads: update state, wake the worker, return) ------------

    def _on_sample(self, kind: MsgKind, sample: Any) -> None:
        received = time.perf_counter()
        key, payload = str(sample.key_expr), sample.payload.to_bytes()
        now = self._clock()
        with self._lock:
            verdict = self.fleet.ingest(kind, key, payload, now)
            rid = verdict.robot_id
            if verdict.accepted and rid is not None:
                self._dirty.setdefault(rid, time.monotonic())
                if kind == "belief":
                    b = self.fleet.robot(rid).belief  # type: ignore[union-attr]
                    if self._pending.get(rid) is not None:
                        self.beliefs_superseded += 1
                    self._pending[rid] = (b.seq, received)  # type: ignore[union-attr]
                if verdict.new_plan:
                    if self._pending.pop(rid, None) is not None:
                        self.beliefs_superseded += 1  # its plan's belief will never be scored
                    early = self._early_received.pop(rid, None)
                    if verdict.recovered_belief and early is not None:
                        b = self.fleet.robot(rid).belief  # type: ignore[union-attr]
                        self._pending[rid] = (b.seq, early)  # type: ignore[union-attr]
                    plan_id = self.fleet.robot(rid).plan.msg.plan_id  # type: ignore[union-attr]
                    self._scores.pop(rid, None)
                    self._tables_stale[rid] = "plan"
                    held = self._active.get(rid)
                    # A plan new to us may be the one a reloaded decision was made for.
                    if held is not None and held.record.get("plan_id") != plan_id:
                        self._cancel(rid, "plan changed", now)
        if not verdict.accepted:
            if kind == "belief" and rid is not None and verdict.reason in EARLY_REASONS:
                with self._lock:  # its plan may be just behind it (FleetState keeps it)
                    self._early_received.pop(rid, None)
                    self._early_received[rid] = received
                    if len(self._early_received) > EARLY_BELIEFS_MAX:
                        del self._early_received[next(iter(self._early_received))]
            log.warning("%s on %s rejected: %s (%s)", kind, key, verdict.reason, verdict.detail)
            if verdict.reason == "unknown_robot" and rid is not None:
                self._ask_plan_of(rid, now)
            return
        if verdict.new_plan and rid is not None:
            log.info("robot %s: plan %s", rid, plan_id)
            self._event(rid, "plan", now, {"plan_id": plan_id})
        self._wake.set()

    def _on_alive(self, sample: Any) -> None:
        import zenoh

        rid = self.keys.robot_of(str(sample.key_expr))
        if rid is None:
            return
        online = sample.kind == zenoh.SampleKind.PUT
        now = self._clock()
        with self._lock:
            changed = self.fleet.set_online(rid, online, now)
            known = self.fleet.robot(rid)
            if not online:
                self._cancel(rid, "robot offline", now)
                self._scores.pop(rid, None)
                self._tables_stale[rid] = "offline"
                self._pending.pop(rid, None)
                self._dirty.pop(rid, None)
            else:
                self._dirty.setdefault(rid, time.monotonic())
        if changed:
            log.info("robot %s %s", rid, "online" if online else "offline")
            self._event(rid, "online" if online else "offline", now, {})
        if online and (known is None or known.plan is None):
            self._ask_plan_of(rid, now)
        self._wake.set()

    def _on_truth(self, sample: Any) -> None:
        """Evaluation only: keep the latest truth; complete the outcomes waiting for it."""
        from robots.wire.protocol import ProtocolError, TruthMsg, decode

        try:
            truth = decode(sample.payload.to_bytes(), TruthMsg)
        except ProtocolError:
            return
        with self._lock:
            self._truths[truth.robot_id] = truth
            waiting = self._awaiting_outcome.get(truth.robot_id, [])
            for w in waiting:
                outcome = w.update(truth)
                if outcome:
                    d = self.store.set_outcome(w.decision_id, outcome)
                    if d is not None:
                        self._publish(d)
            if waiting:
                still = [w for w in waiting if not w.done]
                if still:
                    self._awaiting_outcome[truth.robot_id] = still
                else:
                    del self._awaiting_outcome[truth.robot_id]

    # --- FleetLink: the dispatcher's view of the robots (any thread) -------------------------

    def belief_of(self, robot_id: str) -> Any:
        with self._lock:
            view = self.fleet.robot(robot_id)
            return None if view is None else view.belief

    def plan_of(self, robot_id: str) -> Any:
        with self._lock:
            view = self.fleet.robot(robot_id)
            return None if view is None or view.plan is None else view.plan.msg

    def is_online(self, robot_id: str) -> bool:
        with self._lock:
            view = self.fleet.robot(robot_id)
            return view is not None and view.online

    def send_assist(self, msg: Any) -> None:
        from robots.wire.protocol import encode, encoding_of

        bus = self._bus
        if bus is not None:
            with self._lock:  # what the robot believes after the assist is no prediction's
                self._tables_stale[msg.robot_id] = "assist"
            bus.session.put(self.keys.assist(msg.robot_id), encode(msg), encoding=encoding_of(msg))
            self.published["assist"] += 1

    def _ask_plan_of(self, rid: str, now: float) -> None:
        with self._lock:
            if now - self._plan_asked.get(rid, -1e9) < PLAN_QUERY_INTERVAL_S:
                return
            self._plan_asked[rid] = now
        self._ask_plans(self.keys.plan(rid))

    def _ask_plans(self, selector: str) -> None:
        def on_reply(reply: Any) -> None:
            if reply.ok is not None:
                self._on_sample("plan", reply.ok)

        if self._bus is not None:
            self._bus.session.get(selector, on_reply, timeout=2.0)

    def _event(self, rid: str, event: str, now: float, detail: dict[str, Any]) -> None:
        eid = f"{rid}:{event}:{int(now * 1e9)}"
        self.store.add_event(
            RobotEvent(id=eid, robot_id=rid, event=event, at=now, detail=detail)  # type: ignore[arg-type]
        )

    # --- decisions ---------------------------------------------------------------------------

    def _cancel(self, rid: str, reason: str, now: float) -> None:
        """Cancel ``rid``'s active decision (caller holds the lock)."""
        d = self._active.pop(rid, None)
        if d is None:
            return
        if d.id in self._unrecorded:  # not stored yet: the recorder cancels it once it is
            self._unrecorded[d.id] = reason
            return
        self._set_status(d.id, "cancelled", reason, now)
        if self.dispatcher is not None:
            self.dispatcher.cancel(d.id, reason)

    def report(self, decision_id: str, status: DecisionStatus, reason: str = "") -> None:
        """Status from the dispatcher (any thread).  A decision that has ended stays ended: a
        late report (e.g. after the service cancelled it) changes nothing."""
        with self._lock:
            known = self.store.get_decision(decision_id)
            if known is None or known.status not in ACTIVE:
                return
            if status == known.status:  # e.g. resumed after a restart: said in the history
                if reason:
                    noted, changed = self.store.add_note(decision_id, self._clock(), reason)
                    if noted is not None and changed:
                        log.info("decision %s %s (%s)", decision_id, status, reason)
                        self._publish(noted)
                return
            d = self._set_status(decision_id, status, reason, self._clock())
            if d is not None and status == "completed":
                d = self._record_outcome(d)
            if d is not None and d.status not in ACTIVE:
                current = self._active.get(d.robot_id)
                if current is not None and current.id == d.id:
                    del self._active[d.robot_id]

    def _record_outcome(self, d: Decision) -> Decision:
        """The realised result next to the prediction (caller holds the lock).

        The cost "at the assist" comes from the first truth at or after the belief that
        showed the assist done (``seq``): a robot puts its truth right after its belief, so
        the truth held here may be one step older, and then the outcome waits for the next."""
        view = self.fleet.robot(d.robot_id)
        at_seq = view.belief.seq if view is not None and view.belief is not None else 0
        pending = _PendingOutcome(d.id, at_seq)
        outcome: dict[str, Any] = {
            "predicted_voa": d.record.get("choice", {}).get("voa"),
            "executed_cost_at_assist": None,
            "truth_step_at_assist": None,
            "executed_cost": None,
            "finished": False,
        }
        truth = self._truths.get(d.robot_id)
        if truth is not None:
            outcome |= pending.update(truth)
        if not pending.done:
            self._awaiting_outcome.setdefault(d.robot_id, []).append(pending)
        updated = self.store.set_outcome(d.id, outcome)
        if updated is not None:
            self._publish(updated)
            return updated
        return d

    def _set_status(
        self, did: str, status: DecisionStatus, reason: str, now: float
    ) -> Decision | None:
        try:
            d, changed = self.store.set_status(did, status, now, reason)
        except TransitionError as exc:  # a confused report must not end the caller's thread
            self.refused_transitions += 1
            log.warning("%s (%s): refused", exc, reason or "-")
            return None
        if d is not None and changed:
            log.info("decision %s %s (%s)", did, status, reason or "-")
            self._publish(d)
        return d

    def _publish(self, d: Decision, record_json: bytes | None = None) -> None:
        if self._publisher is None:
            return
        self._publisher.put(decision_json(d, DECISION_SCHEMA, record_json))
        self.published[d.status] += 1

    def _refresh_active(self, now: float) -> None:
        """Forget active decisions that no longer hold their robot (caller holds the lock)."""
        for rid, d in list(self._active.items()):
            view = self.fleet.robot(rid)
            plan_id = d.record.get("plan_id")
            if view is not None and view.online and view.belief is not None:
                if view.belief.plan_id != plan_id:
                    self._cancel(rid, "plan changed", now)
                elif view.belief.step >= d.step and self.dispatcher is None:
                    del self._active[rid]
                    log.info("decision %s: robot %s reached step %d", d.id, rid, d.step)
            elif (
                d.id in self._reloaded
                and (view is None or not view.online)
                and now - self._started > RELOAD_GRACE_S
            ):
                # Its robot never came back after our restart: nothing holds it any more.  (One
                # that is back but has not sent a belief yet still holds it.)
                del self._active[rid]

    def _decide(self, now: float) -> Decision | None:
        """Choose over the fleet's latest scores (spec §10); the recorder thread records it.

        Only choosing happens here, under the lock: with a thousand robots the record (every
        robot considered, about a megabyte), its fsync and its publication take tens of
        milliseconds, which would hold up the VOA of every belief behind them.  The decision
        holds its robot and the helper from now on; it is stored before it is published or
        dispatched (``_record``)."""
        s = self.settings
        self._scored_since_decide = False
        with self._lock:
            # This cycle's inputs include every belief scored so far: each is accounted for.
            at = time.perf_counter()
            for received, path in self._to_decide:
                self.decision_latency[path].observe(at - received)
            self._to_decide.clear()
            self._refresh_active(now)
            if len(self._active) >= 1:  # the one helper is taken: nothing to choose
                return None
            inputs: list[tuple[str, bytes, int]] = []
            candidates: list[Scored] = []
            fleet = self.fleet
            for rid, scores in self._scores.items():
                belief = fleet.belief_of(rid)
                if belief is None or not fleet.is_online(rid):
                    continue
                if rid in self._active or belief.correcting or belief.plan_id != scores.plan_id:
                    continue
                best = best_candidate(scores, belief.step, s.threshold)
                if best is not None:
                    candidates.append(best)
                inputs.append((rid, scores.fragment, belief.step))
            choice = choose(candidates, s.threshold, self._active, 1 - len(self._active))
            if choice is None:
                return None
            chosen = self._scores[choice.robot_id]
            seq = int(chosen.belief["seq"])
            epoch = self.fleet.robot(choice.robot_id).last_change  # type: ignore[union-attr]
            did = decision_id(choice.robot_id, chosen.plan_id, choice.kind, choice.step, seq, epoch)
            record = {
                "plan_id": chosen.plan_id,
                "strategy": s.normalisation,
                "threshold": s.threshold,
                "map": s.map,
                "map_version": self.cmap.version,
                "model": {
                    "kinds": list(s.kinds),
                    "localization_method": s.localization_method,
                    "max_candidates": s.max_candidates,
                    "helper": {
                        "home": list(s.helper_home),
                        "speed": s.helper_speed,
                        "range": s.helper_range,
                    },
                },
                "choice": {
                    "robot_id": choice.robot_id,
                    "kind": choice.kind,
                    "step": choice.step,
                    "voa": choice.voa,
                    "score": choice.score,
                },
            }
            d = Decision(
                id=did,
                robot_id=choice.robot_id,
                kind=choice.kind,
                step=choice.step,
                status="proposed",
                created_at=now,
                updated_at=now,
                record=record,
                history=[StatusChange(status="proposed", at=now, reason="")],
            )
            self._active[d.robot_id] = d
            self._unrecorded[d.id] = None
        self._to_record.put((d, inputs))
        return d

    def _record_loop(self) -> None:
        while True:
            item = self._to_record.get()
            if item is None:
                return
            try:
                self._record(*item)
            except Exception:  # one bad record must not end the service
                log.exception("recording decision %s failed", item[0].id)
                with self._lock:
                    self._unrecorded.pop(item[0].id, None)
                    if self._active.get(item[0].robot_id) is item[0]:
                        del self._active[item[0].robot_id]

    def _record(self, d: Decision, inputs: list[tuple[str, bytes, int]]) -> None:
        """Complete ``d``'s record from (robot, record fragment, current step) of every robot
        considered, store it, publish it, then dispatch it — or apply the cancellation that
        reached it while it was being written."""
        robots = robots_json(inputs)
        full = record_json(d.record, robots)
        if not self.store.add_decision(d, full):  # already decided from these very inputs
            with self._lock:
                self._unrecorded.pop(d.id, None)
                if self._active.get(d.robot_id) is d:
                    del self._active[d.robot_id]
            return
        log.info(
            "decision %s: %s %s at step %d (score %.6g, voa %.6g)",
            d.id,
            d.robot_id,
            d.kind,
            d.step,
            d.record["choice"]["score"] or 0.0,
            d.record["choice"]["voa"],
        )
        self._publish(d, full)
        with self._lock:
            reason = self._unrecorded.pop(d.id, None)
            if reason is not None:
                self._set_status(d.id, "cancelled", reason, self._clock())
                return
            if self._active.get(d.robot_id) is not d:
                return  # no longer holds its robot (it passed the step): nothing to fly
        if self.dispatcher is not None:
            self.dispatcher.dispatch(d, self.report)

    # --- the worker --------------------------------------------------------------------------

    def _run(self) -> None:
        """The VOA thread: hands due robots to the pool, takes its results, decides.

        The pool is fed as a pipeline — up to two chunks per worker out at any time, the next
        submitted as soon as one comes back — so the engine never waits for this process (a
        busy interpreter or a loaded machine used to leave it idle between rounds, and every
        such pause turned into a backlog).  A robot is due ``debounce_s`` after its inputs
        first changed (a burst of beliefs costs one computation: its latest), oldest first,
        and never while a job of it is out."""
        while not self._stop.is_set():
            self._wake.wait(timeout=self._next_due())
            self._wake.clear()
            if self._stop.is_set():
                return
            try:
                self._take_results()
                self._feed_pool()
                now = time.monotonic()
                due = DECIDE_INTERVAL_S if self._scored_since_decide else IDLE_DECIDE_S
                if now - self._last_decide >= due:
                    self._last_decide = now
                    self._decide(self._clock())
            except Exception:  # one bad round must not end the service
                log.exception("VOA round failed")

    def _next_due(self) -> float:
        """Seconds until there is something to do without being woken."""
        now = time.monotonic()
        wait = self._last_decide + IDLE_DECIDE_S - now
        if self._scored_since_decide:
            wait = min(wait, self._last_decide + DECIDE_INTERVAL_S - now)
        # Robots waiting for room in the pool are not here: a chunk coming back wakes this thread.
        with self._lock:
            first = next((t for r, t in self._dirty.items() if r not in self._in_flight), None)
        if first is not None:
            wait = min(wait, first + self.settings.debounce_s - now)
        return max(0.0, wait)

    def _feed_pool(self) -> None:
        """Score the due robots, oldest first.

        A robot whose belief follows its table's prediction and whose candidates are all in
        the table is scored here, at once, however busy the pool is.  One that needs a new
        table gets a job for its candidates now (the rest of its plan is filled in afterwards,
        ``_submit_fills``), while the pool has room: everything when it is idle, only full
        chunks while it is busy (on a small map a chunk's round trip costs about as much as
        scoring a robot, so trickling single robots would halve the throughput); the others
        stay due, their jobs not built until there is room, and are built then from their
        latest beliefs."""
        chunk = self._chunk_size()
        room = (self._max_chunks - self._chunks_out) * chunk
        due_before = time.monotonic() - self.settings.debounce_s
        with self._lock:
            if room > 0 and self._blocked:  # waiting for room, which there is now
                # Only as many as there is room for (at a fleet's start-up hundreds wait, and
                # going through all of them at every chunk's return kept the lock busy), and
                # those whose latest belief is the newest first: that belief is then scored
                # about one job's time after it came in.  Oldest first, each robot's job would
                # start from a belief up to a beat (1 s at 1 Hz) old, and the robot's next
                # belief would not come before the table did.  Every waiting robot is served
                # either way, one per slot: the order only decides which belief waits.
                def newest(kv: tuple[str, float]) -> float:
                    pending = self._pending.get(kv[0])  # (seq, perf_counter when it came)
                    return float("inf") if pending is None else -pending[1]

                for rid, since in sorted(self._blocked.items(), key=newest)[:room]:
                    del self._blocked[rid]
                    self._dirty[rid] = min(since, self._dirty.get(rid, since))
                self._dirty = dict(sorted(self._dirty.items(), key=lambda kv: kv[1]))
            since_of: dict[str, float] = {}
            for rid, since in self._dirty.items():
                if since > due_before:
                    break
                if rid not in self._in_flight:
                    since_of[rid] = since
            taken = list(since_of)
            for rid in taken:
                del self._dirty[rid]
            views = [v for v in (self.fleet.robot(r) for r in taken) if v is not None]
            stale = {r: self._tables_stale.pop(r) for r in taken if r in self._tables_stale}
        for rid, why in stale.items():
            if self._tables.pop(rid, None) is not None:
                self._why_new[rid] = why
        source = self.dispatcher if isinstance(self.dispatcher, HelperSource) else None
        drone = self._drone_state()
        jobs: list[TableJob] = []
        for view in views:
            if not view.online or view.belief is None or view.belief.correcting:
                continue
            if drone is None and source is not None:
                with self._lock:  # no drone to fly: no candidates until it can
                    self._scores.pop(view.robot_id, None)
                continue
            rid, b, plan = view.robot_id, view.belief, view.plan
            assert plan is not None
            table = self._tables.get(rid)
            if table is None and len(jobs) >= room:  # no room for its job: due again later
                self._block(rid, since_of[rid])
                continue
            picks = intercepts_of(self.settings, plan.plan, b.step, plan.msg.speed, drone)
            if table is not None and table.follows(
                b.plan_id, b.step, as_cov(b.cov), self.settings.table_rtol
            ):
                missing = table.missing(i.step for i in picks)
                if not missing:
                    self._store_scores(self._scored(view, table, picks), "table")
                    self.table_hits += 1
                    self._scored_since_decide = True
                    continue
                job: TableJob | None = fill_job(table, plan.plan, plan.noise, missing)  # rare
            else:
                if len(jobs) >= room:
                    self._block(rid, since_of[rid])
                    continue
                if table is not None:
                    self._why_new[rid] = "departed"
                lattice = candidate_lattice(plan.plan.m, self.settings.max_candidates)
                ahead = [l for l in lattice if l > b.step]
                job = job_of(view, ahead)
            if job is not None:
                jobs.append(job)
                self._in_flight[rid] = view
        assert self._pool is not None, "the service is not running"
        fits = min(len(jobs), max(0, room))
        if self._chunks_out:
            fits = fits // chunk * chunk
        for job in jobs[fits:]:  # no room yet: due again once a chunk comes back
            self._in_flight.pop(job.robot_id, None)
            self._block(job.robot_id, since_of[job.robot_id])
        jobs = jobs[:fits]
        for i in range(0, len(jobs), chunk):
            self._chunks_out += 1
            self._pool.submit(jobs[i : i + chunk], self._on_results)
        self._submit_fills()

    def _block(self, rid: str, since: float) -> None:
        """``rid`` waits for room in the pool; a new belief meanwhile keeps its place."""
        self._blocked[rid] = min(since, self._blocked.get(rid, since))

    def _chunk_size(self) -> int:
        """Jobs per chunk: about ``CHUNK_BUDGET_S`` of engine time, one until a job's cost
        is known."""
        if self._job_seconds is None:
            return 1
        return max(1, min(MAX_CHUNK, int(CHUNK_BUDGET_S / max(self._job_seconds, 1e-9))))

    def _submit_fills(self) -> None:
        """Fill in the tables' other steps (those off the candidate lattice), a piece at a
        time and only while the pool is otherwise idle: no belief waits for them."""
        workers = max(1, self.settings.workers)
        while (
            self._fill_queue
            and not self._blocked
            and self._fills_out < workers
            and self._chunks_out == self._fills_out
        ):
            rid, tid = self._fill_queue.popleft()
            table, view = self._tables.get(rid), self.fleet.robot(rid)
            plan = None if view is None else view.plan
            steps: list[int] = []
            if table is not None and table.id == tid and plan is not None:
                steps = table.ahead_missing()[:FILL_STEPS]
            if table is None or plan is None or not steps or plan.msg.plan_id != table.plan_id:
                self._filling.discard(rid)  # complete, or no longer this robot's table
                continue
            self._fills_out += 1
            self._chunks_out += 1
            job = fill_job(table, plan.plan, plan.noise, steps, piece=True)
            self._pool.submit([job], self._on_results)  # type: ignore[union-attr]

    def _scored(self, view: RobotView, table: VoaTable, picks: list[Intercept]) -> RobotScores:
        """``view``'s belief scored from ``table`` at ``picks`` (its candidates now)."""
        assert view.plan is not None and view.belief is not None
        plan, b = view.plan, view.belief
        kinds = score_table(self.settings, table, plan.plan, b.step, picks)
        belief = b.model_dump(by_alias=True)
        described = table.describe()
        fragment = self._fragment(view, belief, kinds, described)
        return RobotScores(
            view.robot_id, table.plan_id, belief, self._clock(), kinds, fragment, described
        )

    def _drone_state(self) -> DroneState | None:
        """The drone's real state (None without a drone dispatcher or when it cannot fly)."""
        if isinstance(self.dispatcher, HelperSource):
            return self.dispatcher.helper_state()
        return None

    def _on_results(self, results: list[TableResult]) -> None:
        """From the pool's thread: hand the results to the VOA thread."""
        self._results.put(results)
        self._wake.set()

    def _take_results(self) -> None:
        """Store the tables that came back and score the beliefs they were asked for."""
        while True:
            try:
                batch = self._results.get_nowait()
            except queue.Empty:
                break
            self._chunks_out -= 1
            for result in batch:
                for seconds in result.seconds:
                    self._observe(seconds)
                if result.seconds and not result.piece:
                    spent, w = sum(result.seconds), JOB_SECONDS_WEIGHT
                    mean = self._job_seconds
                    self._job_seconds = spent if mean is None else (1 - w) * mean + w * spent
                if result.piece:  # a piece of a fill: no belief waits on it alone
                    self._fills_out -= 1
                    self._take_fill(result)
                    continue
                view = self._in_flight.pop(result.robot_id, None)
                if view is None:
                    continue  # cannot happen: one job per robot at a time
                if result.table is None:
                    self.compute_errors += 1
                    log.warning("robot %s: VOA failed: %s", result.robot_id, result.error)
                    if result.worker_died:  # its belief is still held: score it again
                        with self._lock:
                            self._dirty.setdefault(result.robot_id, time.monotonic())
                    continue
                rid = result.robot_id
                with self._lock:
                    stale = self._tables_stale.get(rid)
                if stale is not None:
                    continue  # its plan changed or an assist went out meanwhile: already due
                table = result.table
                held = self._tables.get(rid)
                if result.fill_of is not None:
                    if held is None or held.id != result.fill_of:
                        with self._lock:  # the table it extends is gone: start again
                            self._dirty.setdefault(rid, time.monotonic())
                        continue
                    table = held.merged(table)
                else:
                    self.table_computations[self._why_new.pop(rid, "first")] += 1
                self._tables[rid] = table
                self._table_ready[rid] = time.perf_counter()
                if table.ahead_missing() and rid not in self._filling:
                    self._filling.add(rid)
                    self._fill_queue.append((rid, table.id))
                drone = self._drone_state()
                if drone is None and isinstance(self.dispatcher, HelperSource):
                    continue  # no drone to fly now: scored when it can
                assert view.plan is not None and view.belief is not None
                b = view.belief
                picks = intercepts_of(
                    self.settings, view.plan.plan, b.step, view.plan.msg.speed, drone
                )
                if table.missing(i.step for i in picks):  # the drone moved meanwhile
                    with self._lock:
                        self._dirty.setdefault(rid, time.monotonic())
                    continue
                self._store_scores(self._scored(view, table, picks))
                self._scored_since_decide = True

    def _take_fill(self, result: TableResult) -> None:
        """Merge a fill piece into its table, and queue the next piece."""
        rid = result.robot_id
        held = self._tables.get(rid)
        if result.table is None:
            self.compute_errors += 1
            log.warning("robot %s: VOA table fill failed: %s", rid, result.error)
            self._filling.discard(rid)
            return
        if held is None or held.id != result.fill_of:
            self._filling.discard(rid)
            return
        merged = held.merged(result.table)
        self._tables[rid] = merged
        self.table_fills += 1
        if merged.ahead_missing():
            self._fill_queue.append((rid, merged.id))
        else:
            self._filling.discard(rid)

    def _store_scores(self, scores: RobotScores, path: str = "recompute") -> None:
        """Keep ``scores`` if its robot is still online; time the belief it answers, to its
        VOA now and to the next decision cycle (``path``: ``table`` when the belief was
        scored from a table its robot already had when the belief came in, ``recompute``
        when it waited for the engine — also when a job of its robot was out as it arrived
        and the table that job brought back scored it)."""
        scores.best_ahead  # noqa: B018 -- rank now, not under the lock when deciding
        rid = scores.robot_id
        with self._lock:
            current = self.fleet.robot(rid)
            if current is None or not current.online:
                return
            self._scores[rid] = scores
            pending = self._pending.get(rid)
            if pending is not None and pending[0] == scores.belief.get("seq"):
                del self._pending[rid]
                self.belief_latency.observe(time.perf_counter() - pending[1])
                if pending[1] < self._table_ready.get(rid, -float("inf")):
                    path = "recompute"
                self._to_decide.append((pending[1], path))

    def _fragment(
        self,
        view: RobotView,
        belief: dict[str, Any],
        kinds: dict[str, KindScores],
        table: dict[str, Any],
    ) -> bytes:
        """This robot's part of a decision record, serialised now rather than at decision time
        (``coordinator/service/records.py``)."""
        assert view.plan is not None
        return robot_fragment(view.plan.doc, belief, view.last_change, kinds, table)

    def _observe(self, seconds: float) -> None:
        with self._lock:
            self.voa_seconds.observe(seconds)

    # --- read side (REST) --------------------------------------------------------------------

    def robot_page(
        self, online: bool | None, limit: int, offset: int
    ) -> tuple[int, list[tuple[str, int, str | None]]]:
        """One page of robots in id order as (id, view version, active decision id), and the
        total; ``robot(id)`` gives the view (readers cache by version: most are unchanged)."""
        with self._lock:
            ids = self.fleet.robot_ids()
            if online is not None:
                ids = [r for r in ids if self.fleet.is_online(r) == online]
            page = []
            for rid in ids[offset : offset + limit]:
                d = self._active.get(rid)
                page.append((rid, self.fleet.version(rid), None if d is None else d.id))
            return len(ids), page

    def online_count(self) -> int:
        with self._lock:
            return self.fleet.online_count()

    def robot(self, rid: str) -> RobotView | None:
        with self._lock:
            return self.fleet.robot(rid)

    def scores(self, rid: str) -> RobotScores | None:
        with self._lock:
            return self._scores.get(rid)

    def active(self) -> dict[str, Decision]:
        with self._lock:
            return dict(self._active)

    def counters(self) -> tuple[Counter[MsgKind], Counter[tuple[MsgKind, str]], int]:
        with self._lock:
            return (
                Counter(self.fleet.received),
                Counter(self.fleet.rejected),
                self.fleet.online_count(),
            )


#: Refusals of a belief whose plan may still be on its way (FleetState keeps the belief).
EARLY_REASONS = ("unknown_robot", "plan_mismatch")


@dataclass
class _PendingOutcome:
    """A completed decision's outcome, filled from the robot's truths as they come."""

    decision_id: str
    #: ``seq`` of the belief that showed the assist done.
    at_seq: int
    have_assist: bool = False
    done: bool = False

    def update(self, truth: Any) -> dict[str, Any]:
        """What ``truth`` adds: the cost at the assist (once, from the first truth at or after
        ``at_seq``) and, when the mission has finished, the final cost."""
        out: dict[str, Any] = {}
        if not self.have_assist and truth.seq >= self.at_seq:
            self.have_assist = True
            out |= {
                "executed_cost_at_assist": truth.executed_cost,
                "truth_step_at_assist": truth.step,
            }
        if truth.finished and self.have_assist:
            self.done = True
            out |= {"executed_cost": truth.executed_cost, "finished": True}
        return out


def job_of(view: RobotView, steps: Iterable[int]) -> TableJob | None:
    """The job of a new table from a robot's latest belief, starting with ``steps`` (None
    without a plan or a belief)."""
    if view.plan is None or view.belief is None:
        return None
    b, cov = view.belief, view.belief.cov
    return TableJob(
        view.robot_id,
        view.plan.msg.plan_id,
        view.plan.plan,
        view.plan.noise,
        b.step,
        as_cov(cov),
        b.seq,
        tuple(steps),
    )
