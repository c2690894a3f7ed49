"""Flights for a fleet of helpers: which drone serves which (robot, kind, step), in what order.

Pure, typed, no I/O (its section is docs/model.md §13). The inputs are the
drones — where each is, how fast it flies, its battery, reserve, home, take-off overhead and
from when it is free — and the candidates the service already scored by the policy of
voa-model.md §10: a robot, a kind, a step ``l``, the normalised score, the raw VOA, the
intercept ``p_l`` and the time ``t_l`` (seconds from now) at which the robot reaches step ``l``.

**The flight model.** A drone free from ``a`` at position ``x`` may fly one sequence of assists
``j_1, …, j_n`` and then home. It must be at ``p_{j_1}`` no later than ``t_{j_1}``:
``(|p_{j_1} − x| / v + overhead) ≤ t_{j_1} − a``; it hovers there until the robot arrives and
assists for ``service_s``, so it leaves ``j_i`` at ``t_{j_i} + service_{j_i}`` — a fixed time,
whatever the route before — and must reach the next intercept in time:
``t_{j_i} + service_{j_i} + |p_{j_{i+1}} − p_{j_i}| / v ≤ t_{j_{i+1}}``. It stays in the air
between assists (the overhead is paid once, on take-off). As in ``drone/feasibility.py`` it
waits on the ground and leaves just in time (or, with ``wait_in_air``, takes off at ``a`` and
hovers), so the battery it uses is the first leg's ``use`` (the flight time, or ``t_{j_1} − a``
with ``wait_in_air``) plus the time from the first intercept to the end of the last assist
plus the return home, and that plus the reserve must be at most the battery left at ``a``.
One assist with no service time is then exactly ``drone/feasibility.py``'s eligibility.

Because departures are fixed times the windows order every feasible sequence by ``t`` (ties
only between assists at the same point and time with no service), so a flight is a path in a
directed acyclic graph and its battery depends only on its first and last assist.

**The objective** is the sum of the scores of the planned assists, each counted only when it
is strictly above the policy's threshold (the others are dropped before planning: leaving an
assist out of a feasible flight leaves it feasible, by the triangle inequality). **At most one
first assist per robot per plan** (over all drones), and at most one *second* assist: a
candidate with ``after = l₁`` is valued from the belief the robot's relocation at step ``l₁``
leaves (exact: that belief is zero at ``l₁``) and is planned only together with that
relocation. After a localization the belief is a mixture over the corrective path's length,
so no second assist follows one.

**Solvers.** ``milp``: an exact mixed-integer programme on that graph (``scipy.optimize.milp``,
HiGHS): binary start, arc and end variables per drone, flow conservation, at most one start
per drone, at most one assist per robot, the battery as one linear row per drone over the
start and end variables (no big-M: the fixed departure times turn the windows into which arcs
exist). A second solve breaks ties among optimal plans towards the lowest sum of the
candidates' ranks in :func:`coordinator.decide.normalise.choice_key` order, so one drone with
one assist per flight takes exactly :func:`~coordinator.decide.normalise.choose`'s candidate.
``heuristic``: today's choice applied repeatedly (the greedy plan), then best insertion,
replacement and move-and-insert moves, then seeded perturbations, within a time budget.
``plan(solver="auto")`` uses ``milp`` when the graph has at most :data:`EXACT_MAX_VARS`
variables and the heuristic otherwise (or when the MILP does not finish in its budget).
Every result says which solver made it, its objective and the greedy plan's objective.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray
from scipy import sparse
from scipy.optimize import Bounds, LinearConstraint, milp

from coordinator.decide.normalise import Scored, choice_key
from coordinator.settings import KindName
from drone.feasibility import DroneState

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
SolverName = Literal["milp", "heuristic", "none"]

#: ``solver="auto"`` solves exactly up to this many MILP variables (start, end and arc
#: variables over all drones); measured: such instances solve within ~50 ms (see
#: docs/model.md §13).
EXACT_MAX_VARS = 500
#: Scores closer than this (relative) count as tied in the MILP's tie-breaking solve.
TIE_RTOL = 1e-9


@dataclass(frozen=True)
class Drone:
    """One helper as the planner sees it, in map metres and seconds from now.

    ``battery_s`` is the flight time left at ``available_from_s`` (for a drone charging at
    home or busy with a job: when it is free again, where it will then be)."""

    id: str
    position: tuple[float, float]
    home: tuple[float, float]
    speed: float
    battery_s: float
    reserve_s: float = 60.0
    takeoff_overhead_s: float = 0.0
    available_from_s: float = 0.0
    wait_in_air: bool = False

    def __post_init__(self) -> None:
        if not (math.isfinite(self.speed) and self.speed > 0):
            raise ValueError(f"drone {self.id}: speed must be positive, got {self.speed}")
        for name in ("battery_s", "reserve_s", "takeoff_overhead_s", "available_from_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"drone {self.id}: {name} must be finite and ≥ 0, got {value}")

    @classmethod
    def from_state(cls, id: str, state: DroneState, available_from_s: float = 0.0) -> Drone:
        return cls(
            id,
            state.position,
            state.home,
            state.cruise_speed_mps,
            state.battery_left_s,
            state.reserve_s,
            state.takeoff_overhead_s,
            available_from_s,
            state.wait_in_air,
        )


@dataclass(frozen=True)
class Candidate:
    """One (robot, kind, step) the policy scored (§10), with where and when it can be served:
    the drone must be at ``point`` (``p_l``) by ``time_s`` (``t_l``), then assists for
    ``service_s``."""

    robot_id: str
    kind: KindName
    step: int
    score: float | None
    voa: float
    point: tuple[float, float]
    time_s: float
    service_s: float = 0.0
    #: A second assist: the step of this robot's relocation it follows, its score and VOA
    #: valued from the belief that relocation leaves (None: a first assist).  Planned only
    #: together with that relocation (at most one second assist per robot).
    after: int | None = None

    def scored(self) -> Scored:
        return Scored(self.robot_id, self.kind, self.step, self.voa, self.score)


@dataclass(frozen=True)
class Visit:
    candidate: Candidate
    #: Earliest arrival at the intercept; the drone hovers from then until ``time_s``.
    arrive_s: float
    depart_s: float


@dataclass(frozen=True)
class Flight:
    drone_id: str
    visits: tuple[Visit, ...]
    takeoff_s: float
    home_s: float
    battery_used_s: float
    score: float


@dataclass(frozen=True)
class PlanResult:
    """One flight per drone (input order; an empty flight stays home), the solver that made
    them, their objective, whether it is proven optimal, and the greedy plan for comparison."""

    flights: tuple[Flight, ...]
    objective: float
    solver: SolverName
    optimal: bool
    greedy_objective: float
    greedy: tuple[Flight, ...]
    n_candidates: int
    n_vars: int
    elapsed_s: float


def _dist(
    ax: FloatArray, ay: FloatArray, bx: FloatArray | float, by: FloatArray | float
) -> FloatArray:
    # The one distance every check uses, so that equal legs compare equal everywhere.
    return np.asarray(np.hypot(ax - bx, ay - by), dtype=np.float64)


class _Instance:
    """The candidates above the threshold, as arrays, and per drone what only it decides."""

    def __init__(
        self, drones: Sequence[Drone], candidates: Sequence[Candidate], threshold: float
    ) -> None:
        ids = [d.id for d in drones]
        if len(set(ids)) != len(ids):
            raise ValueError(f"drone ids must be unique, got {ids}")
        keep = [
            c
            for c in candidates
            if c.score is not None and math.isfinite(c.score) and c.score > threshold
        ]
        for c in keep:
            if not (math.isfinite(c.time_s) and math.isfinite(c.service_s) and c.service_s >= 0):
                raise ValueError(f"candidate {c.robot_id}/{c.kind}/{c.step}: bad time")
            if c.after is not None and not c.after < c.step:
                raise ValueError(
                    f"candidate {c.robot_id}/{c.kind}/{c.step}: a second assist must follow "
                    f"its relocation (after {c.after})"
                )
        # A second assist whose relocation is not among the candidates can never be planned.
        firsts = {(c.robot_id, c.step) for c in keep if c.after is None and c.kind == "relocation"}
        keep = [c for c in keep if c.after is None or (c.robot_id, c.after) in firsts]
        # Canonical order: the order of choose (score, robot id, step, kind) — input order never
        # matters, and ``prio`` ranks ties as choose does.
        keep.sort(key=lambda c: choice_key(c.scored()))
        self.drones = list(drones)
        self.cands = keep
        n = len(keep)
        self.n = n
        self.prio = np.arange(n, dtype=np.int64)
        self.score = np.array([c.score for c in keep], dtype=np.float64)
        pts = np.array([c.point for c in keep], dtype=np.float64).reshape(n, 2)
        self.px, self.py = pts[:, 0].copy(), pts[:, 1].copy()
        self.t = np.array([c.time_s for c in keep], dtype=np.float64)
        self.dep = self.t + np.array([c.service_s for c in keep], dtype=np.float64)

        # A robot's second assists count as another robot's in "at most one per robot": one
        # first and one second each.
        def who(c: Candidate) -> tuple[str, bool]:
            return (c.robot_id, c.after is not None)

        robots = sorted({who(c) for c in keep})
        code = {r: i for i, r in enumerate(robots)}
        self.robot = np.array([code[who(c)] for c in keep], dtype=np.int64)
        self.n_robots = len(robots)
        index = {
            (c.robot_id, c.step): i
            for i, c in enumerate(keep)
            if c.after is None and c.kind == "relocation"
        }
        #: Each candidate's relocation it follows (index), −1 for a first assist.
        self.parent = np.array(
            [-1 if c.after is None else index[(c.robot_id, c.after)] for c in keep],
            dtype=np.int64,
        )
        self.children: dict[int, list[int]] = {}
        for j, p in enumerate(self.parent.tolist()):
            if p >= 0:
                self.children.setdefault(p, []).append(j)
        # Sequence order: by time, ties by the canonical order.
        order = np.lexsort((self.prio, self.t))
        self.rank = np.empty(n, dtype=np.int64)
        self.rank[order] = np.arange(n)
        k = len(drones)
        self.first_ok = np.zeros((k, n), dtype=bool)
        self.first_use = np.zeros((k, n))
        self.back = np.zeros((k, n))
        self.single_ok = np.zeros((k, n), dtype=bool)
        for d, dr in enumerate(drones):
            flight = _dist(self.px, self.py, dr.position[0], dr.position[1]) / dr.speed
            flight = flight + dr.takeoff_overhead_s
            window = self.t - dr.available_from_s
            self.first_ok[d] = flight <= window
            self.first_use[d] = np.maximum(flight, window) if dr.wait_in_air else flight
            self.back[d] = _dist(self.px, self.py, dr.home[0], dr.home[1]) / dr.speed
            self.single_ok[d] = self.first_ok[d] & (
                self.need(d, np.arange(n), np.arange(n)) <= dr.battery_s
            )

    def need(self, d: int, f: IntArray | int, k: IntArray | int) -> FloatArray:
        """Battery a flight of drone ``d`` from first assist ``f`` to last ``k`` needs,
        reserve included (the order of the sums is feasibility.py's for one assist)."""
        use = self.first_use[d, f] + (self.dep[k] - self.t[f])
        return np.asarray(use + self.back[d, k] + self.drones[d].reserve_s, dtype=np.float64)

    def arc_ok(self, d: int, i: IntArray | int, j: IntArray | int) -> NDArray[np.bool_]:
        """Whether drone ``d`` leaving assist ``i`` reaches ``j`` in time (elementwise)."""
        leg = _dist(self.px[i], self.py[i], self.px[j], self.py[j]) / self.drones[d].speed
        return np.asarray(self.dep[i] + leg <= self.t[j])

    def insert_ok(self, d: int, seq: list[int], ks: IntArray) -> NDArray[np.bool_]:
        """For each candidate in ``ks``, whether inserting it into drone ``d``'s sequence
        ``seq`` (sorted by rank) keeps the flight feasible."""
        if not seq:
            return np.asarray(self.single_ok[d, ks])
        s = np.asarray(seq, dtype=np.int64)
        m = s.size
        pos = np.searchsorted(self.rank[s], self.rank[ks])
        has_prev, has_next = pos > 0, pos < m
        prev = s[np.maximum(pos - 1, 0)]
        nxt = s[np.minimum(pos, m - 1)]
        ok = np.where(has_prev, self.arc_ok(d, prev, ks), self.first_ok[d, ks])
        ok &= np.where(has_next, self.arc_ok(d, ks, nxt), True)
        first = np.where(has_prev, s[0], ks)
        last = np.where(has_next, s[-1], ks)
        ok &= self.need(d, first, last) <= self.drones[d].battery_s
        return np.asarray(ok)

    def feasible(self, d: int, seq: Sequence[int]) -> bool:
        if not seq:
            return True
        s = np.asarray(seq, dtype=np.int64)
        if not self.first_ok[d, s[0]]:
            return False
        if s.size > 1 and not self.arc_ok(d, s[:-1], s[1:]).all():
            return False
        return bool(self.need(d, int(s[0]), int(s[-1])) <= self.drones[d].battery_s)

    def flight(self, d: int, seq: Sequence[int]) -> Flight:
        dr = self.drones[d]
        if not seq:
            return Flight(dr.id, (), dr.available_from_s, dr.available_from_s, 0.0, 0.0)
        visits = []
        f = seq[0]
        first_leg = float(self.first_use[d, f])
        fly = (
            first_leg
            if not dr.wait_in_air
            else float(
                _dist(self.px[f], self.py[f], dr.position[0], dr.position[1]) / dr.speed
                + dr.takeoff_overhead_s
            )
        )
        takeoff = dr.available_from_s if dr.wait_in_air else float(self.t[f]) - fly
        arrive = takeoff + fly
        for i, j in enumerate(seq):
            if i:
                prev = seq[i - 1]
                leg = _dist(self.px[prev], self.py[prev], self.px[j], self.py[j]) / dr.speed
                arrive = float(self.dep[prev] + leg)
            visits.append(Visit(self.cands[j], arrive, float(self.dep[j])))
        k = seq[-1]
        used = float(self.need(d, f, k)) - dr.reserve_s
        return Flight(
            dr.id,
            tuple(visits),
            takeoff,
            float(self.dep[k] + self.back[d, k]),
            used,
            float(self.score[list(seq)].sum()),
        )


def _objective(inst: _Instance, seqs: Sequence[Sequence[int]]) -> float:
    return float(sum(inst.score[list(s)].sum() for s in seqs if s))


def _free(inst: _Instance, used_robots: NDArray[np.bool_], planned: NDArray[np.bool_]) -> IntArray:
    """Candidates that may join the plan: not in it, their robot (first or second) not
    served yet, and a second assist only once its relocation is planned."""
    parent_in = (inst.parent < 0) | planned[np.maximum(inst.parent, 0)]
    return np.flatnonzero(~planned & ~used_robots[inst.robot] & parent_in)


def _greedy(inst: _Instance, max_assists: int | None) -> list[list[int]]:
    """Today's policy applied repeatedly: the drone free earliest (ties: input order) takes
    :func:`~coordinator.decide.normalise.choose`'s candidate among those it can serve next
    (in time from where it is, with the battery to come home), until none can serve more."""
    k = len(inst.drones)
    seqs: list[list[int]] = [[] for _ in range(k)]
    done = [False] * k
    used = np.zeros(inst.n_robots, dtype=bool)
    planned = np.zeros(inst.n, dtype=bool)
    while not all(done):
        free_at = [
            math.inf
            if done[d]
            else (inst.dep[seqs[d][-1]] if seqs[d] else inst.drones[d].available_from_s)
            for d in range(k)
        ]
        d = int(np.argmin(free_at))
        ks = _free(inst, used, planned)
        if max_assists is not None and len(seqs[d]) >= max_assists:
            ks = ks[:0]
        s = seqs[d]
        if s:
            ok = inst.arc_ok(d, s[-1], ks) & (inst.need(d, s[0], ks) <= inst.drones[d].battery_s)
        else:
            ok = inst.single_ok[d, ks]
        ks = ks[ok]
        if ks.size == 0:
            done[d] = True
            continue
        j = int(ks[np.argmin(inst.prio[ks])])  # prio is choose's order
        s.append(j)
        used[inst.robot[j]] = True
        planned[j] = True
    return seqs


def _insert(seq: list[int], j: int, rank: IntArray) -> list[int]:
    pos = int(np.searchsorted(rank[np.asarray(seq, dtype=np.int64)], rank[j])) if seq else 0
    return [*seq[:pos], j, *seq[pos:]]


class _Search:
    """Local search over the fleet's sequences: insertions, replacements, moves."""

    def __init__(self, inst: _Instance, seqs: list[list[int]], max_assists: int | None) -> None:
        self.inst = inst
        self.max = max_assists
        self.seqs = [list(s) for s in seqs]
        self.used = np.zeros(inst.n_robots, dtype=bool)
        self.planned = np.zeros(inst.n, dtype=bool)
        for s in self.seqs:
            self.planned[s] = True
            self.used[inst.robot[s]] = True

    def _room(self, d: int, seq: list[int]) -> bool:
        return self.max is None or len(seq) < self.max

    def _best_insert(self, d: int, seq: list[int], ks: IntArray) -> int | None:
        if ks.size == 0 or not self._room(d, seq):
            return None
        ok = self.inst.insert_ok(d, seq, ks)
        if not ok.any():
            return None
        cand = ks[ok]
        return int(cand[np.argmin(self.inst.prio[cand])])  # highest score, then choose's ties

    def _add(self, d: int, j: int) -> None:
        self.seqs[d] = _insert(self.seqs[d], j, self.inst.rank)
        self.planned[j] = True
        self.used[self.inst.robot[j]] = True

    def _drop(self, d: int, j: int) -> None:
        """Take ``j`` out of drone ``d``'s flight, and the second assist that follows it."""
        self.seqs[d].remove(j)
        self.planned[j] = False
        self.used[self.inst.robot[j]] = False
        for f in self.inst.children.get(j, []):
            if self.planned[f]:
                e = next(i for i, s in enumerate(self.seqs) if f in s)
                self._drop(e, f)

    def _followed(self, j: int) -> bool:
        """A planned second assist depends on ``j``."""
        return any(self.planned[f] for f in self.inst.children.get(j, []))

    def insertions(self, deadline: float) -> None:
        inst = self.inst
        while time.perf_counter() < deadline:
            ks = _free(inst, self.used, self.planned)
            best: tuple[int, int] | None = None
            for d in range(len(inst.drones)):
                j = self._best_insert(d, self.seqs[d], ks)
                if j is not None and (best is None or inst.prio[j] < inst.prio[best[1]]):
                    best = (d, j)
            if best is None:
                return
            self._add(*best)

    def improve_once(self) -> bool:
        """Apply the best improving replacement or move-and-insert; False when none."""
        inst = self.inst
        best_gain, best_move = 1e-12, None
        for d in range(len(inst.drones)):
            for j in list(self.seqs[d]):
                if self._followed(j):
                    continue  # its second assist would be left without it
                rest = [x for x in self.seqs[d] if x != j]
                self.used[inst.robot[j]] = False
                self.planned[j] = False
                ks = _free(inst, self.used, self.planned)
                ks = ks[ks != j]
                # Replace j by a better candidate in the same flight.
                k = self._best_insert(d, rest, ks)
                if k is not None and inst.score[k] - inst.score[j] > best_gain:
                    best_gain, best_move = inst.score[k] - inst.score[j], ("rep", d, j, k, -1)
                # Move j to another flight and fill the room it leaves.
                if k is not None:
                    for e in range(len(inst.drones)):
                        if e == d or not self._room(e, self.seqs[e]):
                            continue
                        if inst.insert_ok(e, self.seqs[e], np.array([j]))[0]:
                            ks2 = ks[inst.robot[ks] != inst.robot[j]]
                            k2 = self._best_insert(d, rest, ks2)
                            if k2 is not None and inst.score[k2] > best_gain:
                                best_gain, best_move = inst.score[k2], ("mov", d, j, k2, e)
                            break
                self.used[inst.robot[j]] = True
                self.planned[j] = True
        if best_move is None:
            return False
        op, d, j, k, e = best_move
        self._drop(d, j)
        if op == "mov":
            self._add(e, j)
        self._add(d, k)
        return True

    def run(self, deadline: float) -> None:
        self.insertions(deadline)
        while time.perf_counter() < deadline and self.improve_once():
            self.insertions(deadline)


def _heuristic(
    inst: _Instance,
    start: list[list[int]],
    max_assists: int | None,
    budget_s: float,
    seed: int,
    max_rounds: int = 50,
) -> list[list[int]]:
    deadline = time.perf_counter() + budget_s
    best: list[list[int]] = []
    best_obj = -math.inf
    # Two starts: the greedy plan, and best insertion from empty flights.
    starts: list[list[list[int]]] = [start, [[] for _ in start]]
    for first in starts:
        search = _Search(inst, first, max_assists)
        search.run(deadline)
        obj = _objective(inst, search.seqs)
        if obj > best_obj + 1e-12:
            best, best_obj = [list(s) for s in search.seqs], obj
    rng = np.random.default_rng(seed)
    for _ in range(max_rounds):
        if time.perf_counter() >= deadline or not any(best):
            break
        # Perturb: drop a random run of assists from one flight, then search again.
        trial = _Search(inst, best, max_assists)
        d = int(rng.choice([i for i, s in enumerate(best) if s]))
        s = trial.seqs[d]
        a = int(rng.integers(len(s)))
        dropped = s[a : a + 1 + int(rng.integers(3))]
        for j in dropped:
            if j in trial.seqs[d]:  # not already gone with the relocation it followed
                trial._drop(d, j)
        # Forbid the dropped ones for the first refill so the search goes elsewhere (and
        # the second assists of dropped relocations, which would read them as planned).
        banned = [*dropped, *(f for j in dropped for f in inst.children.get(j, []))]
        banned = [j for j in banned if not trial.planned[j]]
        trial.planned[banned] = True
        trial.insertions(deadline)
        trial.planned[banned] = False
        trial.run(deadline)
        obj = _objective(inst, trial.seqs)
        if obj > best_obj + 1e-12:
            best, best_obj = [list(x) for x in trial.seqs], obj
    return best


@dataclass
class _Model:
    c: FloatArray
    a: sparse.csr_array
    lo: FloatArray
    hi: FloatArray
    visit: sparse.csr_array  # (drones·n, vars): visits of candidate j by drone d
    starts: list[tuple[int, int, int]]  # (var, drone, j)
    arcs: list[tuple[int, int, int, int]]  # (var, drone, i, j)


def _model(inst: _Instance, max_assists: int | None) -> _Model:
    n, k = inst.n, len(inst.drones)
    starts: list[tuple[int, int, int]] = []
    ends: list[tuple[int, int, int]] = []
    arcs: list[tuple[int, int, int, int]] = []
    var = 0
    for d in range(k):
        nodes = np.flatnonzero(inst.single_ok[d])
        for node in nodes.tolist():
            starts.append((var, d, node))
            ends.append((var + 1, d, node))
            var += 2
        if nodes.size < 2:
            continue
        gi, gj = np.meshgrid(nodes, nodes, indexing="ij")
        ii, jj = gi.ravel(), gj.ravel()
        m = (inst.rank[ii] < inst.rank[jj]) & (inst.robot[ii] != inst.robot[jj])
        ii, jj = ii[m], jj[m]
        # An arc is usable only if the two-assist flight over it is (sub-flights of feasible
        # flights are feasible).
        m = inst.arc_ok(d, ii, jj) & (inst.need(d, ii, jj) <= inst.drones[d].battery_s)
        for i, j in zip(ii[m].tolist(), jj[m].tolist(), strict=True):
            arcs.append((var, d, i, j))
            var += 1
    nv = var
    # visit[d·n + j] = start(d, j) + Σ_i arc(d, i, j)
    vr = [d * n + j for _, d, j in starts] + [d * n + j for _, d, _, j in arcs]
    vc = [v for v, _, _ in starts] + [v for v, _, _, _ in arcs]
    visit = sparse.csr_array((np.ones(len(vr)), (vr, vc)), shape=(k * n, nv))
    rows, cols, vals, lo, hi = [], [], [], [], []
    r = 0

    def row(entries: list[tuple[int, float]], low: float, high: float) -> None:
        nonlocal r
        for cidx, v in entries:
            rows.append(r)
            cols.append(cidx)
            vals.append(v)
        lo.append(low)
        hi.append(high)
        r += 1

    flow: dict[tuple[int, int], list[tuple[int, float]]] = {}
    for v, d, j in starts:
        flow.setdefault((d, j), []).append((v, 1.0))
    for v, d, j in ends:
        flow[(d, j)].append((v, -1.0))
    for v, d, i, j in arcs:
        flow[(d, j)].append((v, 1.0))
        flow[(d, i)].append((v, -1.0))
    for entries in flow.values():
        row(entries, 0.0, 0.0)
    by_robot: dict[int, list[tuple[int, float]]] = {}
    for v, _, j in starts:
        by_robot.setdefault(int(inst.robot[j]), []).append((v, 1.0))
    for v, _, _, j in arcs:
        by_robot.setdefault(int(inst.robot[j]), []).append((v, 1.0))
    for entries in by_robot.values():
        if len(entries) > 1:
            row(entries, -np.inf, 1.0)
    # A second assist is visited only if its relocation is: visits(f) − visits(p) ≤ 0.
    into: dict[int, list[int]] = {}
    for v, _, j in starts:
        into.setdefault(j, []).append(v)
    for v, _, _, j in arcs:
        into.setdefault(j, []).append(v)
    for f in np.flatnonzero(inst.parent >= 0).tolist():
        if into.get(f):
            p = int(inst.parent[f])
            row([(v, 1.0) for v in into[f]] + [(v, -1.0) for v in into.get(p, [])], -np.inf, 0.0)
    for d, dr in enumerate(inst.drones):
        st = [(v, 1.0) for v, dd, _ in starts if dd == d]
        if not st:
            continue
        row(st, -np.inf, 1.0)
        if max_assists is not None:
            cnt = st + [(v, 1.0) for v, dd, _, _ in arcs if dd == d]
            row(cnt, -np.inf, float(max_assists))
        bat = [
            (v, float(inst.first_use[d, j] - inst.t[j] + dr.reserve_s - dr.battery_s))
            for v, dd, j in starts
            if dd == d
        ]
        bat += [(v, float(inst.dep[j] + inst.back[d, j])) for v, dd, j in ends if dd == d]
        row(bat, -np.inf, 0.0)
    a = sparse.csr_array((vals, (rows, cols)), shape=(r, nv))
    c = np.zeros(nv)
    for v, _, j in starts:
        c[v] = inst.score[j]
    for v, _, _, j in arcs:
        c[v] = inst.score[j]
    return _Model(c, a, np.array(lo), np.array(hi), visit, starts, arcs)


def n_vars(inst_drones: Sequence[Drone], candidates: Sequence[Candidate], threshold: float) -> int:
    """The size of the exact model for this instance (what ``solver="auto"`` decides by)."""
    inst = _Instance(inst_drones, candidates, threshold)
    return _model(inst, None).c.size


def _solve_milp(
    inst: _Instance, model: _Model, budget_s: float
) -> tuple[list[list[int]], bool] | None:
    """The optimal sequences, ties broken to the lowest rank sum, and whether HiGHS proved
    them optimal (else its best within the budget); None when it found nothing feasible."""
    nv = model.c.size
    k = len(inst.drones)
    if nv == 0:
        return [[] for _ in range(k)], True
    deadline = time.perf_counter() + budget_s
    cons = [LinearConstraint(model.a, model.lo, model.hi)] if model.a.shape[0] else []
    # HiGHS's presolve costs more than it saves on these small graphs (measured: 8 ms against
    # 88 ms at 527 variables), whose relaxation is often integral already.
    opts = {"mip_rel_gap": 0.0, "time_limit": max(budget_s, 1e-3), "presolve": False}
    res = milp(
        -model.c, constraints=cons, integrality=np.ones(nv), bounds=Bounds(0, 1), options=opts
    )
    if res.x is None:
        return None
    optimal = res.status == 0
    x = np.round(res.x)
    seqs = _extract(inst, model, x)
    left = deadline - time.perf_counter()
    if optimal and left > 0:
        opt = float(model.c @ x)
        prio = np.zeros(nv)
        for v, _, j in model.starts:
            prio[v] = inst.prio[j] + 1.0
        for v, _, _, j in model.arcs:
            prio[v] = inst.prio[j] + 1.0
        tie = LinearConstraint(model.c, opt - TIE_RTOL * max(1.0, abs(opt)), np.inf)
        res2 = milp(
            prio,
            constraints=[*cons, tie],
            integrality=np.ones(nv),
            bounds=Bounds(0, 1),
            options={**opts, "time_limit": max(left, 1e-3)},
        )
        if res2.x is not None and res2.status == 0:
            seqs2 = _extract(inst, model, np.round(res2.x))
            ok = all(inst.feasible(d, s) for d, s in enumerate(seqs2))
            if ok and _objective(inst, seqs2) >= _objective(inst, seqs):
                seqs = seqs2
    if not all(inst.feasible(d, s) for d, s in enumerate(seqs)):
        return None  # within HiGHS's tolerance but not exactly: let the heuristic answer
    return seqs, optimal


def _extract(inst: _Instance, model: _Model, x: FloatArray) -> list[list[int]]:
    k = len(inst.drones)
    nxt: dict[tuple[int, int], int] = {}
    for v, d, i, j in model.arcs:
        if x[v] > 0.5:
            nxt[(d, i)] = j
    seqs: list[list[int]] = [[] for _ in range(k)]
    for v, d, j in model.starts:
        if x[v] > 0.5:
            s = [j]
            while (d, s[-1]) in nxt:
                s.append(nxt[(d, s[-1])])
            seqs[d] = s
    return seqs


def plan(
    drones: Sequence[Drone],
    candidates: Sequence[Candidate],
    threshold: float,
    *,
    max_assists: int | None = None,
    solver: Literal["auto", "milp", "heuristic"] = "auto",
    time_budget_s: float = 0.05,
    exact_max_vars: int = EXACT_MAX_VARS,
    seed: int = 0,
) -> PlanResult:
    """The flights that maximise the total score above ``threshold`` (module docstring):
    exact (``milp``) for instances of at most ``exact_max_vars`` variables, else the
    heuristic within ``time_budget_s``; ``max_assists`` bounds the assists per flight
    (1: one job at a time). At most one assist per robot over the whole plan."""
    t0 = time.perf_counter()
    if max_assists is not None and max_assists < 1:
        raise ValueError(f"max_assists must be ≥ 1, got {max_assists}")
    inst = _Instance(drones, candidates, threshold)
    greedy = _greedy(inst, max_assists)
    nodes = inst.single_ok.sum(axis=1)
    bound = int((2 * nodes + nodes * (nodes - 1) // 2).sum())  # variables before arc pruning
    build = solver == "milp" or (solver == "auto" and bound <= 8 * exact_max_vars)
    model = _model(inst, max_assists) if build else None
    nv = model.c.size if model is not None else bound
    seqs: list[list[int]] | None = None
    used: SolverName = "heuristic"
    optimal = False
    if model is not None and (solver == "milp" or nv <= exact_max_vars):
        budget = time_budget_s if solver == "auto" else max(time_budget_s, 60.0)
        out = _solve_milp(inst, model, budget)
        if out is not None:
            seqs, optimal = out
            used = "milp"
    if not optimal:
        # No proof of optimality: the heuristic from the greedy plan, and the better of it
        # and whatever the MILP found.
        left = max(time_budget_s - (time.perf_counter() - t0), 0.25 * time_budget_s)
        found = _heuristic(inst, greedy, max_assists, left, seed)
        if seqs is None or _objective(inst, found) > _objective(inst, seqs):
            seqs, used = found, "heuristic"
    if inst.n == 0:
        used = "none"
        optimal = True
    assert seqs is not None
    best = _objective(inst, seqs)
    if _objective(inst, greedy) >= best - TIE_RTOL * max(1.0, abs(best)):
        # Tied with the plan of today's choice: take that one, whether or not the MILP's
        # tie-breaking solve finished in the budget (one drone, one job is choose's pick).
        seqs = greedy
    flights = tuple(inst.flight(d, s) for d, s in enumerate(seqs))
    return PlanResult(
        flights,
        _objective(inst, seqs),
        used,
        optimal,
        _objective(inst, greedy),
        tuple(inst.flight(d, s) for d, s in enumerate(greedy)),
        inst.n,
        nv,
        time.perf_counter() - t0,
    )


# -- seeded instances and the benchmark ----------------------------------------------------


def random_instance(
    seed: int,
    robots: int = 50,
    per_robot: int = 15,
    drones: int = 3,
    *,
    site_m: float = 300.0,
    horizon_s: float = 600.0,
    service_s: float = 20.0,
) -> tuple[list[Drone], list[Candidate], float]:
    """A seeded fleet: robots crossing a square site at 0.5 m/s, each with ``per_robot``
    candidate steps spread over the horizon and path-length scores; drones at 5 m/s with
    10–20 min of battery around a home near the centre, one of them busy for two minutes.
    Returns (drones, candidates, threshold)."""
    rng = np.random.default_rng(seed)
    cands: list[Candidate] = []
    for r in range(robots):
        start = rng.uniform(0, site_m, 2)
        heading = rng.uniform(0, 2 * np.pi)
        speed = 0.5
        first = rng.uniform(5.0, 60.0)
        times = first + np.sort(rng.uniform(0, horizon_s, per_robot))
        hump = rng.uniform(0.2, 1.0) * np.exp(-((times / horizon_s - rng.uniform()) ** 2) * 4)
        length = speed * (first + horizon_s)
        for i, t in enumerate(times):
            p = start + speed * t * np.array([np.cos(heading), np.sin(heading)])
            voa = float(hump[i] * rng.gamma(2.0, 1.0))
            kind: KindName = "relocation" if i % 2 == 0 else "localization"
            cands.append(
                Candidate(
                    f"r{r:03d}",
                    kind,
                    i + 1,
                    voa / length,
                    voa,
                    (float(p[0]), float(p[1])),
                    float(t),
                    service_s,
                )
            )
    fleet = [
        Drone(
            f"d{i + 1}",
            (site_m / 2 + float(rng.normal(0, 20)), site_m / 2 + float(rng.normal(0, 20))),
            (site_m / 2, site_m / 2),
            5.0,
            float(rng.uniform(600, 1200)),
            60.0,
            10.0,
            120.0 if i == drones - 1 and drones > 1 else 0.0,
        )
        for i in range(drones)
    ]
    scores = np.array([c.score for c in cands], dtype=np.float64)
    threshold = float(np.quantile(scores, 0.3)) if scores.size else 0.0
    return fleet, cands, threshold


def plan_bench(
    seeds: int = 30,
    robots: int = 50,
    per_robot: int = 15,
    drones: int = 3,
    quiet: bool = False,
    **kw: object,
) -> dict[str, float]:
    """Planning time over seeded :func:`random_instance`\\ s against the greedy plan's on the
    same instances (the baseline, measured in the same run): prints and returns p50/p99 (ms)
    of both, their ratio, how often the MILP answered, and the mean objective over greedy's."""
    times, greedy_times, ratios, exact = [], [], [], 0
    for seed in range(seeds):
        fleet, cands, thr = random_instance(seed, robots, per_robot, drones)
        t0 = time.perf_counter()
        _greedy(_Instance(fleet, cands, thr), None)
        greedy_times.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        res = plan(fleet, cands, thr, seed=seed, **kw)  # type: ignore[arg-type]
        times.append(time.perf_counter() - t0)
        exact += res.solver == "milp"
        if res.greedy_objective > 0:
            ratios.append(res.objective / res.greedy_objective)
    ms, greedy_ms = np.array(times) * 1e3, np.array(greedy_times) * 1e3
    out = {
        "p50_ms": float(np.percentile(ms, 50)),
        "p99_ms": float(np.percentile(ms, 99)),
        "max_ms": float(ms.max()),
        "greedy_p50_ms": float(np.percentile(greedy_ms, 50)),
        "greedy_p99_ms": float(np.percentile(greedy_ms, 99)),
        "milp_share": exact / seeds,
        "objective_over_greedy": float(np.mean(ratios)) if ratios else float("nan"),
    }
    out["p99_over_greedy"] = out["p99_ms"] / max(out["greedy_p99_ms"], 1e-9)
    if not quiet:
        print(
            f"planning {robots} robots × {per_robot} candidates × {drones} drones, {seeds} "
            f"seeds: p50 {out['p50_ms']:.1f} ms, p99 {out['p99_ms']:.1f} ms, max "
            f"{out['max_ms']:.1f} ms; greedy plan p99 {out['greedy_p99_ms']:.1f} ms (planner "
            f"{out['p99_over_greedy']:.1f}× greedy); milp {out['milp_share']:.0%}, "
            f"objective/greedy {out['objective_over_greedy']:.3f}"
        )
    return out
