"""What must hold however processes die: the chaos run's invariants, as pure checks over what
it saw — the decision messages on the bus, the coordinator's store, the drone's job and the
REST probes.

Each check returns the violations it finds (an empty list: it holds) and is called
continuously during the run and once more at the end.
"""

from __future__ import annotations

import itertools
from collections import Counter
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

#: Statuses in which the drone works on a decision (coordinator/service/dispatcher.py FLYING).
FLYING = frozenset({"dispatched", "en_route", "assisting"})


@dataclass(frozen=True)
class StoredDecision:
    id: str
    robot_id: str
    plan_id: str
    kind: str
    step: int
    #: The belief sequence number the decision was made from.
    seq: int | None
    status: str
    #: Every status in its history, in order.
    statuses: tuple[str, ...]


@dataclass
class BusLog:
    """Decision messages seen on the bus: id → every status seen, in order."""

    statuses: dict[str, list[str]] = field(default_factory=dict)

    def saw(self, decision_id: str, status: str) -> None:
        seen = self.statuses.setdefault(decision_id, [])
        if not seen or seen[-1] != status:
            seen.append(status)


def lost_decisions(bus: BusLog, stored: Mapping[str, StoredDecision]) -> list[str]:
    """A decision published on the bus that the store does not have, or a status the bus saw
    that its stored history lacks: each publication follows its write, so nothing the bus
    saw may be missing from the store, whatever was killed when."""
    out = []
    for did, statuses in sorted(bus.statuses.items()):
        d = stored.get(did)
        if d is None:
            out.append(f"decision {did} was published but is not in the store")
            continue
        missing = [s for s in statuses if s not in d.statuses]
        if missing:
            out.append(f"decision {did}: statuses {missing} published but not in its history")
    return out


def duplicated_decisions(stored: Iterable[StoredDecision]) -> list[str]:
    """Two decisions from the very same inputs (robot, plan, belief, kind, step): a restarted
    coordinator must not decide again what its predecessor had decided.  (Plans never repeat
    in a chaos run — each round of missions has paths of its own — so the same plan and belief
    sequence number is the same belief.)"""
    keys = Counter((d.robot_id, d.plan_id, d.seq, d.kind, d.step) for d in stored)
    return [
        f"{n} decisions for robot {r} plan {p} belief {s} ({k} at step {l})"
        for (r, p, s, k, l), n in sorted(keys.items(), key=str)
        if n > 1 and s is not None
    ]


def two_jobs(stored: Iterable[StoredDecision]) -> list[str]:
    """The drone never holds two jobs: at most one decision in a flying status."""
    flying = sorted(d.id for d in stored if d.status in FLYING)
    return [f"the drone holds {len(flying)} jobs: {', '.join(flying)}"] if len(flying) > 1 else []


@dataclass
class Stale:
    """Tracks how long a decision has been in a flying status while the drone (its job on
    ``GET /drone``) works on something else, counted only while the coordinator is up and
    linked to the drone."""

    limit_s: float = 5.0
    _since: dict[str, float] = field(default_factory=dict)

    def check(
        self, now: float, stored: Iterable[StoredDecision], drone_job: str | None, watched: bool
    ) -> list[str]:
        if not watched:  # nobody can move it on now: the clock starts again when one can
            self._since.clear()
            return []
        out = []
        flying = {d.id for d in stored if d.status in FLYING}
        for did in flying:
            if did == drone_job:
                self._since.pop(did, None)
                continue
            since = self._since.setdefault(did, now)
            if now - since > self.limit_s:
                out.append(
                    f"decision {did} has been flying for {now - since:.1f} s without the drone "
                    f"working on it (drone job: {drone_job})"
                )
        for did in list(self._since):
            if did not in flying:
                del self._since[did]
        return out


@dataclass
class Progress:
    """Help resumes: whenever a robot could be helped (online, a feasible candidate with a
    positive score, no decision active, the coordinator up, linked and not paused), a new
    decision follows within ``limit_s``."""

    limit_s: float = 30.0
    _waiting_since: float | None = None
    _last_count: int = -1

    def check(self, now: float, helpable: bool, decisions: int, watched: bool) -> list[str]:
        if decisions != self._last_count:
            self._last_count = decisions
            self._waiting_since = None
        if not (helpable and watched):
            self._waiting_since = None
            return []
        if self._waiting_since is None:
            self._waiting_since = now
        if now - self._waiting_since > self.limit_s:
            waited = now - self._waiting_since
            self._waiting_since = now  # reported once per window
            return [f"no new decision for {waited:.1f} s while a robot could be helped"]
        return []


def plan_events(
    bus_plans: Mapping[str, set[str]], stored_plans: Mapping[str, list[str]]
) -> list[str]:
    """Every plan the coordinator was up to see (``bus_plans``: robot → plan ids seen while it
    was) is in its store, once (``stored_plans``: robot → plan ids of its ``plan`` events)."""
    out = []
    for rid in sorted(set(bus_plans) | set(stored_plans)):
        have = Counter(stored_plans.get(rid, []))
        due = sorted(bus_plans.get(rid, set()))
        out += [f"robot {rid}: plan {p} not recorded" for p in due if not have[p]]
        out += [f"robot {rid}: plan {p} recorded {n} times" for p, n in have.items() if n > 1]
    return out


def presence_events(stored: Mapping[str, list[str]]) -> list[str]:
    """A robot's online and offline events alternate: a restarted coordinator neither repeats
    an online nor drops the offline of a robot that left while it was down."""
    out = []
    for rid, events in sorted(stored.items()):
        for a, b in itertools.pairwise(events):
            if a == b:
                out.append(f"robot {rid}: two {a} events in a row")
                break
    return out
