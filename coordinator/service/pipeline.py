"""The VOA pipeline: robots whose inputs changed → the pool's worker processes → scores.

The VOA thread hands robots whose inputs changed (``debounce_s`` after they first did, so a
burst of beliefs costs one computation) to the worker processes of
:class:`~coordinator.service.voa_pool.VoaPool` (or a Dask cluster's workers, ``voa_dask.py``)
as a pipeline, scores beliefs from each robot's VOA table where the table still holds
(spec §5–6: its values stay exact while the beliefs follow the model's prediction), stores
the scores in :class:`Shared` and runs the decision cycle (``decide``) at most every
``DECIDE_INTERVAL_S`` while scores change.

It also keeps the pipeline's figures: engine time, belief → VOA and belief → decision
latency, table hits and computations, superseded beliefs.  Zenoh's callbacks tell it what
changed (``belief``, ``changed``, ``new_plan``, ``offline``, ``assist_sent``) under the lock.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Iterable
from typing import Any

from coordinator.decide.normalise import Intercept, candidate_lattice
from coordinator.decide.scoring import (
    Cov,
    FollowUp,
    RobotScores,
    TableJob,
    TableResult,
    VoaTable,
    after_relocation_job,
    as_cov,
    fill_job,
    followup_scores,
    intercepts_of,
    score_table,
)
from coordinator.service.event_feed import voa_payload
from coordinator.service.fleet import RobotView
from coordinator.service.metrics import Histogram, LatencyWindow
from coordinator.service.records import robot_fragment
from coordinator.service.shared import Shared
from coordinator.service.voa_pool import MAX_CHUNK, Pool, make_pool
from coordinator.settings import CoordinatorSettings
from drone.feasibility import DroneState
from robots.wire.protocol import Kind, KindScores, RobotInputs, VoaTableRef

log = logging.getLogger("voa.coordinator")

#: Decisions are taken at most this often while scores change, and at least this often
#: otherwise (active decisions are released as their robots pass their step).
DECIDE_INTERVAL_S = 0.02
IDLE_DECIDE_S = 0.5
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


class VoaPipeline:
    """``start()`` opens the pool and runs the VOA thread; ``stop()`` ends both."""

    def __init__(self, shared: Shared, decide: Callable[[float], Any]) -> None:
        self.shared = shared
        self.decide = decide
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
        #: Tables of second assists (§13), per robot: the (plan, relocation step) wanted, the
        #: robots due for one (a fill-like piece), and those that came back (VOA thread).
        self._after_wanted: dict[str, tuple[str, int]] = {}
        self._after_queue: deque[str] = deque()
        self._after_tables: dict[str, VoaTable] = {}
        self._chunks_out = 0
        #: Running mean of one job's engine seconds (None until the first comes back).
        self._job_seconds: float | None = None
        self._results: queue.SimpleQueue[list[TableResult]] = queue.SimpleQueue()
        self._last_decide = 0.0
        self._scored_since_decide = False
        #: Each robot's VOA table (VOA thread only; ``_tables_stale`` says which to drop).
        self._tables: dict[str, VoaTable] = {}
        #: When (perf_counter) each robot's table came back from the engine (VOA thread): a
        #: belief received before then waited for the engine, whatever path scored it.
        self._table_ready: dict[str, float] = {}
        #: Robots whose table an event made stale (plan, assist, offline) → why; any thread.
        self._tables_stale: dict[str, str] = {}
        #: Each robot's latest belief not scored yet: (seq, perf_counter when it came).
        self._pending: dict[str, tuple[int, float]] = {}
        #: Beliefs scored since the last decision cycle: (received, path); under the lock.
        self._to_decide: list[tuple[float, str]] = []
        self._pool: Pool | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.voa_seconds = Histogram()
        #: Belief received (callback entry) → VOA from it stored, per belief that got there.
        self.belief_latency = LatencyWindow()
        #: Belief received → the first decision cycle whose inputs include it, by whether
        #: its scores came from the robot's table (``table``) or waited for the engine.
        self.decision_latency = {"table": LatencyWindow(), "recompute": LatencyWindow()}
        #: Accepted beliefs replaced by a newer one before a VOA from them was stored.
        self.beliefs_superseded = 0
        #: Beliefs scored from their robot's table (it followed the model's prediction).
        self.table_hits = 0
        #: Tables computed, by why the robot's previous table could not serve its belief.
        self.table_computations: Counter[str] = Counter()
        #: Pieces of tables filled in after their first answer.
        self.table_fills = 0
        self.compute_errors = 0

    def start(self) -> None:
        sh = self.shared
        self._pool = make_pool(sh.settings, sh.cmap)
        self._thread = threading.Thread(target=self._run, name="voa-worker", daemon=True)
        self._thread.start()

    @property
    def pool(self) -> Pool | None:
        """The pool computing VOA (None before ``start``)."""
        return self._pool

    def stop(self, timeout: float = 15.0) -> None:
        self._stop.set()
        self.shared.wake.set()
        if self._thread is not None:
            self._thread.join(timeout=timeout)
        if self._pool is not None:
            self._pool.close()

    # --- what changed (zenoh's threads, under the lock) ---------------------------------------

    def changed(self, rid: str) -> None:
        """``rid``'s inputs changed: due ``debounce_s`` from the first such change."""
        self._dirty.setdefault(rid, time.monotonic())

    def belief(self, rid: str, seq: int, received: float) -> None:
        """An accepted belief (``received``: perf_counter at the callback's entry)."""
        self.changed(rid)
        if self._pending.get(rid) is not None:
            self.beliefs_superseded += 1
        self._pending[rid] = (seq, received)

    def new_plan(self, rid: str, recovered: tuple[int, float] | None) -> None:
        """``rid`` is on a new plan; ``recovered``: (seq, received) of a belief that came
        before its plan and was kept, now accepted."""
        if self._pending.pop(rid, None) is not None:
            self.beliefs_superseded += 1  # its plan's belief will never be scored
        if recovered is not None:
            self._pending[rid] = recovered
        self.shared.scores.pop(rid, None)
        self._tables_stale[rid] = "plan"

    def offline(self, rid: str) -> None:
        self.shared.scores.pop(rid, None)
        self._tables_stale[rid] = "offline"
        self._pending.pop(rid, None)
        self._dirty.pop(rid, None)

    def policy_changed(self, tables: bool) -> None:
        """A new policy is in force: every online robot is scored again under it, and with
        ``tables`` (its kinds or localization method changed) from new VOA tables.  Scores
        of the old policy are dropped at once, so no decision uses them."""
        sh = self.shared
        for rid in sh.fleet.robot_ids():
            sh.scores.pop(rid, None)
            if not sh.fleet.is_online(rid):
                continue
            if tables:
                self._tables_stale[rid] = "policy"
            self.changed(rid)
        sh.wake.set()

    def assist_sent(self, rid: str) -> None:
        """What the robot believes after an assist is no prediction's: its table goes."""
        self._tables_stale[rid] = "assist"

    # --- the VOA thread ---------------------------------------------------------------------

    def _decision_cycle(self) -> None:
        """Account for the beliefs this cycle's inputs include, then decide."""
        self._scored_since_decide = False
        with self.shared.lock:
            at = time.perf_counter()
            for received, path in self._to_decide:
                self.decision_latency[path].observe(at - received)
            self._to_decide.clear()
        self.decide(self.shared.clock())

    def _run(self) -> None:
        """The VOA thread: hands due robots to the pool, takes its results, decides.

        The pool is fed as a pipeline — up to two chunks per worker out at any time, the next
        submitted as soon as one comes back — so the engine never waits for this process (a
        busy interpreter or a loaded machine used to leave it idle between rounds, and every
        such pause turned into a backlog).  A robot is due ``debounce_s`` after its inputs
        first changed (a burst of beliefs costs one computation: its latest), oldest first,
        and never while a job of it is out."""
        while not self._stop.is_set():
            self.shared.wake.wait(timeout=self._next_due())
            self.shared.wake.clear()
            if self._stop.is_set():
                return
            try:
                self._take_results()
                self._feed_pool()
                now = time.monotonic()
                due = DECIDE_INTERVAL_S if self._scored_since_decide else IDLE_DECIDE_S
                if now - self._last_decide >= due:
                    self._last_decide = now
                    self._decision_cycle()
            except Exception:  # one bad round must not end the service
                log.exception("VOA round failed")

    def _next_due(self) -> float:
        """Seconds until there is something to do without being woken."""
        now = time.monotonic()
        wait = self._last_decide + IDLE_DECIDE_S - now
        if self._scored_since_decide:
            wait = min(wait, self._last_decide + DECIDE_INTERVAL_S - now)
        # Robots waiting for room in the pool are not here: a chunk coming back wakes this thread.
        with self.shared.lock:
            first = next((t for r, t in self._dirty.items() if r not in self._in_flight), None)
        if first is not None:
            wait = min(wait, first + self.shared.settings.debounce_s - now)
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
        workers = self._workers()
        # Background chunks count one per worker at most: beyond that (a pool that runs
        # urgent chunks first, ``fills_per_worker``) they never hold up a job of ours.
        counted = self._chunks_out - self._fills_out + min(self._fills_out, workers)
        room = (2 * workers - counted) * chunk
        due_before = time.monotonic() - self.shared.settings.debounce_s
        with self.shared.lock:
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
            views = [v for v in (self.shared.fleet.robot(r) for r in taken) if v is not None]
            stale = {r: self._tables_stale.pop(r) for r in taken if r in self._tables_stale}
        for rid, why in stale.items():
            if self._tables.pop(rid, None) is not None:
                self._why_new[rid] = why
            if why != "assist":  # the belief a relocation leaves is the plan's, not the robot's
                self._after_tables.pop(rid, None)
                self._after_wanted.pop(rid, None)
        flies = self.shared.flies_a_drone()
        drones = self.shared.free_drones() if flies else None
        jobs: list[TableJob] = []
        for view in views:
            if not view.online or view.belief is None or view.belief.correcting:
                continue
            if flies and not drones:
                with self.shared.lock:  # no drone to fly: no candidates until one can
                    self.shared.scores.pop(view.robot_id, None)
                continue
            rid, b, plan = view.robot_id, view.belief, view.plan
            assert plan is not None
            table = self._tables.get(rid)
            follows = table is not None and table.follows(
                b.plan_id, b.step, as_cov(b.cov), self.shared.settings.table_rtol
            )
            if not follows and len(jobs) >= room:  # no room for its job: due again later
                self._block(rid, since_of[rid])
                continue
            picks = intercepts_of(self.shared.settings, plan.plan, b.step, plan.msg.speed, drones)
            if follows:
                assert table is not None
                missing = table.missing(i.step for i in picks)
                if not missing:
                    self._store_scores(self._scored(view, table, picks), "table")
                    self.table_hits += 1
                    self._scored_since_decide = True
                    continue
                job: TableJob | None = fill_job(table, plan.plan, plan.noise, missing)  # rare
            else:
                if table is not None:
                    self._why_new[rid] = "departed"
                lattice = candidate_lattice(plan.plan.m, self.shared.settings.max_candidates)
                ahead = [l for l in lattice if l > b.step]
                job = job_of(view, ahead, self.shared.settings, self.shared.fix_cov)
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

    def _workers(self) -> int:
        """The pool's workers now (a Dask cluster's may come and go), at least one."""
        return max(1, self._pool.workers if self._pool is not None else 1)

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
        """Fill in the tables' other steps (those off the candidate lattice), and the tables
        of second assists, a piece at a time and only while the pool is otherwise idle: no
        belief waits for them."""
        out = self._workers() * (self._pool.fills_per_worker if self._pool is not None else 1)
        while (
            self._after_queue
            and not self._blocked
            and self._fills_out < out
            and self._chunks_out == self._fills_out
        ):
            job = self._after_job(self._after_queue.popleft())
            if job is not None:
                self._fills_out += 1
                self._chunks_out += 1
                self._pool.submit([job], self._on_results, background=True)  # type: ignore[union-attr]
        while (
            self._fill_queue
            and not self._blocked
            and self._fills_out < out
            and self._chunks_out == self._fills_out
        ):
            rid, tid = self._fill_queue.popleft()
            table, view = self._tables.get(rid), self.shared.fleet.robot(rid)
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
            self._pool.submit([job], self._on_results, background=True)  # type: ignore[union-attr]

    def _after_job(self, rid: str) -> TableJob | None:
        """The job of ``rid``'s table of second assists, if it is still wanted."""
        want = self._after_wanted.get(rid)
        view = self.shared.fleet.robot(rid)
        if want is None or view is None or view.plan is None or view.belief is None:
            return None
        plan_id, l1 = want
        if view.plan.msg.plan_id != plan_id or view.belief.step >= l1:
            return None
        held = self._after_tables.get(rid)
        if held is not None and (held.plan_id, held.step) == want:
            return None
        settings = self.shared.settings
        lattice = candidate_lattice(view.plan.plan.m, settings.max_candidates)
        job = job_of(view, lattice, settings, self.shared.fix_cov)
        return None if job is None else after_relocation_job(job, l1, lattice)

    def _want_after(self, scores: RobotScores) -> None:
        """Ask for the table of second assists after ``scores``' best relocation candidate
        ahead, unless it is there or asked for already (only with drones, relocation among
        the kinds and ``second_assists``)."""
        settings = self.shared.settings
        if not (
            settings.second_assists
            and "relocation" in settings.kinds
            and self.shared.flies_a_drone()
        ):
            return
        step = scores.belief.step
        best = next((c for c in scores.ranked if c.kind == "relocation" and c.step > step), None)
        if best is None:
            return
        rid, want = scores.robot_id, (scores.plan_id, best.step)
        if self._after_wanted.get(rid) == want:
            return
        self._after_wanted[rid] = want
        if rid not in self._after_queue:
            self._after_queue.append(rid)

    def _take_after(self, result: TableResult) -> None:
        """Keep a table of second assists that is still wanted."""
        if result.table is None:
            self.compute_errors += 1
            log.warning("robot %s: VOA of second assists failed: %s", result.robot_id, result.error)
            return
        if self._after_wanted.get(result.robot_id) == (result.plan_id, result.after):
            self._after_tables[result.robot_id] = result.table

    def _scored(self, view: RobotView, table: VoaTable, picks: list[Intercept]) -> RobotScores:
        """``view``'s belief scored from ``table`` at ``picks`` (its candidates now), with
        its second assists when their table is there and still ahead."""
        assert view.plan is not None and view.belief is not None
        plan, b = view.plan, view.belief
        settings = self.shared.settings
        kinds = score_table(settings, table, plan.plan, b.step, picks)
        described = table.describe()
        fragment = fragment_of(view, kinds, described)
        after = self._after_tables.get(view.robot_id)
        followups: tuple[FollowUp, ...] = ()
        if after is not None and after.plan_id == table.plan_id and after.step > b.step:
            followups = followup_scores(settings, after, plan.plan, settings.helper_speed)
        return RobotScores(
            view.robot_id,
            table.plan_id,
            b,
            self.shared.clock(),
            kinds,
            fragment,
            described,
            followups,
        )

    def _on_results(self, results: list[TableResult]) -> None:
        """From the pool's thread: hand the results to the VOA thread."""
        self._results.put(results)
        self.shared.wake.set()

    def _take_results(self) -> None:
        """Store the tables that came back and score the beliefs they were asked for."""
        while True:
            try:
                batch = self._results.get_nowait()
            except queue.Empty:
                break
            self._chunks_out -= 1
            flies = self.shared.flies_a_drone()
            drones: list[DroneState] | None = None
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
                        with self.shared.lock:
                            self._dirty.setdefault(result.robot_id, time.monotonic())
                    continue
                rid = result.robot_id
                with self.shared.lock:
                    stale = self._tables_stale.get(rid)
                if stale is not None:
                    continue  # its plan changed or an assist went out meanwhile: already due
                table = result.table
                held = self._tables.get(rid)
                if result.fill_of is not None:
                    if held is None or held.id != result.fill_of:
                        with self.shared.lock:  # the table it extends is gone: start again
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
                if drones is None:  # once per batch: the drones' states, read from their links
                    drones = self.shared.free_drones() if flies else []
                if flies and not drones:
                    continue  # no drone to fly now: scored when one can
                assert view.plan is not None and view.belief is not None
                b = view.belief
                picks = intercepts_of(
                    self.shared.settings,
                    view.plan.plan,
                    b.step,
                    view.plan.msg.speed,
                    drones if flies else None,
                )
                if table.missing(i.step for i in picks):  # a drone moved meanwhile
                    with self.shared.lock:
                        self._dirty.setdefault(rid, time.monotonic())
                    continue
                self._store_scores(self._scored(view, table, picks))
                self._scored_since_decide = True

    def _take_fill(self, result: TableResult) -> None:
        """Merge a fill piece into its table, and queue the next piece."""
        if result.after is not None:
            self._take_after(result)
            return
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
        self._want_after(scores)
        rid = scores.robot_id
        with self.shared.lock:
            current = self.shared.fleet.robot(rid)
            if current is None or not current.online:
                return
            self.shared.scores[rid] = scores
            strategy = self.shared.settings.normalisation
            self.shared.events.publish_keyed(
                ("voa", rid),
                "voa",
                lambda: voa_payload(scores, strategy),
                1.0 / self.shared.settings.events_robot_hz,
            )
            pending = self._pending.get(rid)
            if pending is not None and pending[0] == scores.belief.seq:
                del self._pending[rid]
                self.belief_latency.observe(time.perf_counter() - pending[1])
                if pending[1] < self._table_ready.get(rid, -float("inf")):
                    path = "recompute"
                self._to_decide.append((pending[1], path))

    def _observe(self, seconds: float) -> None:
        with self.shared.lock:
            self.voa_seconds.observe(seconds)


def job_of(
    view: RobotView,
    steps: Iterable[int],
    settings: CoordinatorSettings,
    fix_cov: Cov | None = None,
) -> TableJob | None:
    """The job of a new table from a robot's latest belief, starting with ``steps``, under
    the policy of ``settings``, with its plan's landmark fixes and the helper's fix
    covariance ``fix_cov`` (map frame; None: the settings') — None without a plan or a
    belief."""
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
        kinds=tuple(settings.kinds),
        method=settings.localization_method,
        fixes=view.plan.fixes,
        fix_cov=fix_cov,
    )


def fragment_of(view: RobotView, kinds: dict[Kind, KindScores], table: VoaTableRef) -> bytes:
    """``view``'s part of a decision record, serialised when it is scored rather than at
    decision time (``coordinator/service/records.py``)."""
    assert view.plan is not None and view.belief is not None
    inputs = RobotInputs(
        plan=view.plan.msg,
        belief=view.belief,
        online_since=view.last_change,
        table=table,
        kinds=kinds,
    )
    return robot_fragment(inputs)
