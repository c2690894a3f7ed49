"""The coordinator service, composed: bus in, VOA and decisions out, store behind.

Its parts, each in its own module and each with one job:

- :mod:`~coordinator.service.ingest` — zenoh's callbacks: plans, beliefs and liveliness
  validated into the fleet's state, the pipeline told what changed;
- :mod:`~coordinator.service.pipeline` — the VOA thread: robots whose inputs changed to the
  worker processes, scores from each robot's VOA table, the decision cycle;
- :mod:`~coordinator.service.decisions` — choosing (spec §10) and each decision's status;
- :mod:`~coordinator.service.recorder` — the recorder thread: a decision's full record
  stored, then published, then dispatched;
- :mod:`~coordinator.service.outcomes` — truths, for the evaluation records only;
- :mod:`~coordinator.service.event_feed` — the live stream's payloads and the ticker that
  sends what is due (``GET /events``, :mod:`~coordinator.service.events`);
- :mod:`~coordinator.service.control` — the operator's levers (cancel, pause, requests,
  RTL, policy: :mod:`~coordinator.service.policy`), each in the
  :mod:`~coordinator.service.audit` trail;

meeting in :class:`~coordinator.service.shared.Shared` under one lock.  The REST handlers
read snapshots under that lock (memory and sub-millisecond SQLite reads) or in FastAPI's
thread pool (whole records).  The dispatcher (:class:`~coordinator.service.shared.Dispatcher`)
gets this service as its :class:`~coordinator.service.shared.FleetLink`; after a restart the
decisions reloaded active go back to it before any new one.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from collections.abc import Callable
from types import TracebackType
from typing import Any

from coordinator.decide.scoring import RobotScores
from coordinator.service.audit import AuditLog
from coordinator.service.control import Control
from coordinator.service.decisions import RELOAD_GRACE_S, Decisions, landmarks_params
from coordinator.service.event_feed import EventTicker
from coordinator.service.fleet import FleetState, MsgKind, RobotView
from coordinator.service.ingest import Ingest
from coordinator.service.leadership import Leadership
from coordinator.service.outcomes import Outcomes
from coordinator.service.pipeline import VoaPipeline
from coordinator.service.recorder import Recorder
from coordinator.service.shared import Dispatcher, Shared
from coordinator.service.store import Decision, DecisionStatus, Store
from coordinator.settings import CoordinatorSettings
from robots.model.costmap import CostMap
from robots.model.sensing import Landmarks
from robots.wire.protocol import DECISION_SCHEMA, AssistMsg, BeliefMsg, Keys, PlanMsg, TruthMsg

log = logging.getLogger("voa.coordinator")


class Service:
    """``with Service(settings, store, cmap) as service:`` joins the bus and runs the parts."""

    def __init__(
        self,
        settings: CoordinatorSettings,
        store: Store,
        cmap: CostMap,
        dispatcher: Dispatcher | None = None,
        clock: Callable[[], float] = time.time,
        landmarks: Landmarks | None = None,
    ) -> None:
        """``landmarks``: the ``--landmarks`` file's, loaded in the map's frame (None: loaded
        here from ``settings.landmarks`` when that names a file; LandmarkError if it is bad)."""
        self.store, self.cmap, self.dispatcher = store, cmap, dispatcher
        self.keys = Keys(settings.fleet)
        if landmarks is None and settings.landmarks:
            from robots.model.sensing import load_landmarks

            landmarks = load_landmarks(settings.landmarks, cmap)
        self.landmarks = landmarks
        self.fleet = FleetState(self.keys, landmarks)
        self.shared = Shared(settings, store, cmap, self.fleet, clock, dispatcher)
        if landmarks is not None:  # named in every decision record (an unreadable file: OSError)
            self.shared.landmarks = landmarks_params(landmarks, settings.landmarks)
        self.outcomes = Outcomes(self.shared)
        self.decisions = Decisions(self.shared, self.outcomes)
        self.pipeline = VoaPipeline(self.shared, self.decisions.decide)
        self.recorder = Recorder(self.shared, self.decisions)
        self.ingest = Ingest(self.shared, self.keys, self.pipeline, self.decisions)
        self.ticker = EventTicker(self.shared)
        self.audit = AuditLog(store, clock, lambda e: self.shared.events.publish("audit", e))
        self.control = Control(self.shared, self.decisions, self.pipeline, self.audit)
        self._bus: Any = None
        self._settle: threading.Timer | None = None
        self._bus_cm: Any = None
        self._stopping = False
        self.leadership = Leadership(store, settings.fleet, settings.advertised_url())
        #: What to do when, active, this coordinator loses the lead (its store connection):
        #: ``voa coordinator`` stops the process (SIGTERM), so a supervisor restarts it as a
        #: standby; it can no longer write in any case.
        self.on_lead_lost: Callable[[], None] = lambda: log.critical("the lead is lost")

    # --- lifecycle ---------------------------------------------------------------------------

    def __enter__(self) -> Service:
        from robots.wire.bus import open_session
        from robots.wire.security import COORDINATOR

        # On a shared (PostgreSQL) store another coordinator may be the active one: then
        # this one joins the bus as a standby — it sees the fleet and serves reads — and
        # takes charge when the lead comes free (coordinator/service/leadership.py).
        leads = self.leadership.try_lead()
        self.shared.standby = not leads
        reloaded = self._reload() if leads else []
        self._bus_cm = open_session(self.settings.bus(identity=COORDINATOR))
        self._bus = self._bus_cm.__enter__()
        try:
            self._declare()
            if leads:
                self._take_charge(reloaded)  # a Dask scheduler that does not answer stops us
        except BaseException:
            self._bus_cm.__exit__(None, None, None)
            raise
        if not leads:
            leader = self.leadership.leader()
            log.info(
                "standby for fleet %s: %s leads (%s); taking over when it stops",
                self.settings.fleet,
                leader.name if leader else "another coordinator",
                leader.url if leader else "?",
            )
        self.ticker.start()
        self.leadership.start(self._promote, self.on_lead_lost)
        log.info(
            "coordinator up: fleet %s via %s, map %s (%s), normalisation %s",
            self.settings.fleet,
            ",".join(self.settings.connect),
            self.settings.map,
            self.cmap.version,
            self.settings.normalisation,
        )
        if self.landmarks is not None:
            sensing = self.landmarks.sensing
            log.info(
                "landmarks: %d from %s, fleet sensing %s",
                len(self.landmarks.points),
                self.settings.landmarks,
                "none (robots declare their own)"
                if sensing is None
                else f"range {sensing.range:g}, cov {sensing.cov.tolist()}",
            )
        return self

    def _reload(self) -> list[Decision]:
        with self.shared.lock:
            reloaded = self.decisions.reload()
        self.control.load()
        return reloaded

    def _take_charge(self, reloaded: list[Decision]) -> None:
        """Decide, record and fly: at start-up, or when a standby takes over."""
        self.shared.standby = False
        self.pipeline.start()
        self.recorder.start()
        # The liveliness history has come in by then: robots gone while we were down are
        # recorded offline (their offline event was nobody's to see).
        self._settle = threading.Timer(RELOAD_GRACE_S, self.ingest.settle_presence)
        self._settle.daemon = True
        self._settle.start()
        if self.dispatcher is not None:
            # A drone dispatcher flies through this service's view of the fleet; reloaded
            # decisions go back to it before any new one: it resumes or ends each from the
            # vehicle's real state, so none holds the helper forever.
            self.dispatcher.bind(self)
            for d in reloaded:
                self.dispatcher.resume(d, self.report)
            self.dispatcher.start()

    def _promote(self) -> None:
        """The lead came free and this standby took it: what the active one left in flight
        is reloaded and resumed (or ended) as after a restart."""
        if self._stopping:
            return
        reloaded = self._reload()
        log.warning(
            "taking over fleet %s as the active coordinator: %d decision(s) in flight",
            self.settings.fleet,
            len(reloaded),
        )
        self._take_charge(reloaded)

    @property
    def standby(self) -> bool:
        """Another coordinator leads: this one serves reads only."""
        return self.shared.standby

    def _declare(self) -> None:
        from robots.wire.protocol import encoding_of

        bus, keys, ingest = self._bus, self.keys, self.ingest
        ingest.bus = bus
        self.ticker.telemetry.bus = bus  # each drone's status on <fleet>/drones/<id>
        self.shared.publisher = bus.publisher(keys.decisions, encoding_of(DECISION_SCHEMA))
        bus.subscribe(keys.all_plans(), lambda s: ingest.on_sample("plan", s))
        bus.subscribe(keys.all_beliefs(), lambda s: ingest.on_sample("belief", s))
        bus.subscribe(keys.all_truths(), self.outcomes.on_truth)
        bus.subscribe_liveliness(keys.all_alive_robots(), ingest.on_alive, history=True)
        bus.token(keys.alive_coordinator)
        ingest.ask_plans(keys.all_plans())

    def __exit__(
        self, t: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None
    ) -> None:
        self._stopping = True
        self.leadership.stop()
        if self._settle is not None:
            self._settle.cancel()
        self.pipeline.stop()
        self.recorder.stop()  # what was chosen is stored before the bus closes
        self.ticker.stop()
        if self.dispatcher is not None:
            self.dispatcher.close()
        if self._bus_cm is not None:
            self._bus_cm.__exit__(None, None, None)
            self._bus = None
            self.ingest.bus = None
        log.info("coordinator stopped")

    @property
    def settings(self) -> CoordinatorSettings:
        """The settings in force: the start-up ones with the policy in force (``PUT /policy``
        replaces that part)."""
        return self.shared.settings

    @property
    def connected(self) -> bool:
        """The session is open and reaches at least one router (a client has no other path)."""
        bus = self._bus
        if bus is None or self._stopping:
            return False
        try:
            return bool(list(bus.session.info.routers_zid()))
        except Exception:  # a closing session: not connected
            return False

    def report(self, decision_id: str, status: DecisionStatus, reason: str = "") -> None:
        """Status from the dispatcher (any thread)."""
        self.decisions.report(decision_id, status, reason)

    # --- FleetLink: the dispatcher's view of the robots (any thread) -------------------------

    def belief_of(self, robot_id: str) -> BeliefMsg | None:
        with self.shared.lock:
            view = self.fleet.robot(robot_id)
            return None if view is None else view.belief

    def plan_of(self, robot_id: str) -> PlanMsg | None:
        with self.shared.lock:
            view = self.fleet.robot(robot_id)
            return None if view is None or view.plan is None else view.plan.msg

    def is_online(self, robot_id: str) -> bool:
        with self.shared.lock:
            view = self.fleet.robot(robot_id)
            return view is not None and view.online

    def truth_of(self, robot_id: str) -> TruthMsg | None:
        with self.shared.lock:
            return self.outcomes.latest(robot_id)

    def send_assist(self, msg: AssistMsg) -> None:
        from robots.wire.protocol import encode, encoding_of

        bus = self._bus
        if bus is not None:
            with self.shared.lock:
                self.pipeline.assist_sent(msg.robot_id)
            bus.session.put(self.keys.assist(msg.robot_id), encode(msg), encoding=encoding_of(msg))
            self.shared.published["assist"] += 1

    # --- read side (REST) --------------------------------------------------------------------

    @property
    def lock(self) -> Any:
        """The lock every part's shared state is read under."""
        return self.shared.lock

    def robot_page(
        self, online: bool | None, limit: int, offset: int
    ) -> tuple[int, list[tuple[str, int, str | None]]]:
        """One page of robots in id order as (id, view version, active decision id), and the
        total; ``robot(id)`` gives the view (readers cache by version: most are unchanged)."""
        with self.shared.lock:
            ids = self.fleet.robot_ids()
            if online is not None:
                ids = [r for r in ids if self.fleet.is_online(r) == online]
            page = []
            for rid in ids[offset : offset + limit]:
                d = self.shared.active.get(rid)
                page.append((rid, self.fleet.version(rid), None if d is None else d.id))
            return len(ids), page

    def online_count(self) -> int:
        with self.shared.lock:
            return self.fleet.online_count()

    def robot(self, rid: str) -> RobotView | None:
        with self.shared.lock:
            return self.fleet.robot(rid)

    def scores(self, rid: str) -> RobotScores | None:
        with self.shared.lock:
            return self.shared.scores.get(rid)

    def active(self) -> dict[str, Decision]:
        with self.shared.lock:
            return dict(self.shared.active)

    def counters(self) -> tuple[Counter[MsgKind], Counter[tuple[MsgKind, str]], int]:
        with self.shared.lock:
            return (
                Counter(self.fleet.received),
                Counter(self.fleet.rejected),
                self.fleet.online_count(),
            )
