"""Recording: each chosen decision's full record stored, then published, then dispatched.

A record lists every robot considered (about a megabyte with a thousand robots); building,
storing (fsync) and publishing it take tens of milliseconds, so it happens on this thread,
not under the lock the VOA thread decides with.  A cancellation that reaches a decision
while it is being written is applied once it is stored.
"""

from __future__ import annotations

import logging
import threading

from coordinator.service.decisions import Decisions, Inputs
from coordinator.service.records import record_json, robots_json
from coordinator.service.shared import Shared
from coordinator.service.store import Decision

log = logging.getLogger("voa.coordinator")


class Recorder:
    """``start()`` runs the recorder thread over ``decisions.to_record``; ``stop()`` lets it
    finish what was chosen (stored before the bus closes) and ends it."""

    def __init__(self, shared: Shared, decisions: Decisions) -> None:
        self.shared = shared
        self.decisions = decisions
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self._thread = threading.Thread(target=self._loop, name="voa-recorder", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 15.0) -> None:
        if self._thread is not None:
            self.decisions.to_record.put(None)
            self._thread.join(timeout=timeout)

    def _loop(self) -> None:
        sh, book = self.shared, self.decisions
        while True:
            item = book.to_record.get()
            if item is None:
                return
            try:
                self._record(*item)
            except Exception:  # one bad record must not end the service
                log.exception("recording decision %s failed", item[0].id)
                with sh.lock:
                    book.unrecorded.pop(item[0].id, None)
                    if sh.active.get(item[0].robot_id) is item[0]:
                        del sh.active[item[0].robot_id]

    def _record(self, d: Decision, inputs: Inputs) -> None:
        """Complete ``d``'s record from (robot, record fragment, current step) of every robot
        considered, store it, publish it, then dispatch it — or apply the cancellation that
        reached it while it was being written."""
        sh, book = self.shared, self.decisions
        full = record_json(d.record, robots_json(inputs))
        if not sh.store.add_decision(d, full):  # already decided from these very inputs
            with sh.lock:
                book.unrecorded.pop(d.id, None)
                if sh.active.get(d.robot_id) is d:
                    del sh.active[d.robot_id]
            return
        log.info(
            "decision %s: %s %s at step %d (score %.6g, voa %.6g)",
            d.id,
            d.robot_id,
            d.kind,
            d.step,
            d.record.choice.score or 0.0,
            d.record.choice.voa,
        )
        sh.publish(d, full)
        if sh.settings.record_retention:
            sh.store.trim_records(sh.settings.record_retention)
        with sh.lock:
            cancelled = book.unrecorded.pop(d.id, None)
            if cancelled is not None:
                reason, by = cancelled
                book.set_status(d.id, "cancelled", reason, sh.clock(), by)
                return
            if sh.active.get(d.robot_id) is not d:
                return  # no longer holds its robot (it passed the step): nothing to fly
        if sh.dispatcher is not None:
            sh.dispatcher.dispatch(d, book.report)
