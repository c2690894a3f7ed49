"""``voa bench``: the engine's speed on the paper setting, beside the direct-summation oracle
measured in the same run.

Setting: 100×100 paper random map (seed 0), straight paper path (10, 10) → (70, 70),
ΔΣ = 0.2, the 15 paper candidates.  ``relocation_small`` is the per-call cost the live
coordinator pays per robot in the load benchmark's setting: a 16×16 random map, a straight
20-step plan, a robot at step 3 with Σ_3 = 0.6·I and 5 candidates; ``localization_small_paper``
(the service's default localization method) and ``localization_small_exact`` are the same
robot's localization call with a correlated belief Σ_3.  Fast figures are
medians of repeated runs, each job in a process that has run only the jobs before it (a
long-running coordinator is faster still: its allocator no longer hands out fresh pages).
The oracle is far too slow to run whole (hours for localization), so its figure is its
measured time per Gaussian (it sums every cell) times the number of Gaussians the direct
formula needs for the job; the AECD oracle is a step-by-step simulator timed on a sample
of runs.  The landmark table (``_landmark_figures``) times landmark fixes (§11) and
approx_localization (§12) on the paper setting, each as a ratio against the same call
without what it adds (approx_localization: against exact localization on the same
inputs), both measured in the same run; its slow calls are timed once.

Where the time goes (one core): the engine is numpy/scipy only.  Its dominant costs are
the normal CDF (``scipy.special.ndtr``, ~15 ns a value; libm's ``erfc`` compiled by
Numba measured the same, 16.5 ns, so a JIT compiler would not move it) and small matrix
products that already run in BLAS; no compiler library is used.  ``localization_paper``
sums 333 284 corrective Gaussians (m' per lattice cell), each a distinct mean, whose
per-Gaussian windows alone hold ~234 M multiply-adds and, by direct CDFs, 17.5 M CDF
values (~260 ms): the engine replaces the CDFs by Taylor rows around shared references
(``axis_masses``) and batches the contractions per tile, and what is left is a few
hundred ns per Gaussian.  Its 10 ms target (30 ns per Gaussian) is below the cost of one
window contraction at the throughput numpy reaches on matrices this small; the same sum
compiled with Numba, one Gaussian at a time, measured 223 ms on one core (136 ms on two).
``localization_exact`` evaluates two refinement levels (spec §6: refine until two agree),
each ~1.2 M windowed CDFs for the near tables and far lattices, ~1.25 M far-lattice
weights and ~3 200 resumed-plan Chebyshev tables (83 kernels).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--repeats", type=int, default=7, help="timed repeats per figure (median)")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def _median_ms(fn: Callable[[], object], repeats: int) -> float:
    fn()  # warm caches (padded maps, scipy imports)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return 1000 * statistics.median(times)


def run(args: argparse.Namespace) -> int:
    from coordinator.voa import oracle
    from coordinator.voa.aecd import run_aecd
    from coordinator.voa.engine import OUTER_SIGMAS, Belief, Method, compute_voa
    from robots.model.costmap import CostMap
    from robots.model.mapgen import paper_random_map
    from robots.model.motion import MotionNoise, Plan, belief_covariances, paper_candidates

    if args.repeats < 1:
        print("voa: error: --repeats must be at least 1", file=sys.stderr)
        return 2
    cmap = CostMap(paper_random_map(0))
    plan = Plan.from_waypoints([[10.0, 10.0], [70.0, 70.0]])
    noise = MotionNoise.isotropic(0.2)
    steps = paper_candidates(plan.m)
    m = plan.m
    sigma = belief_covariances(plan, noise)

    def log(msg: str) -> None:
        print(f"bench: {msg}", file=sys.stderr, flush=True)

    small_map = CostMap(np.random.default_rng(0).random((16, 16)))
    small_plan = Plan.from_waypoints([[2.0, 2.0], [14.0, 18.0]])
    small_steps = [5, 8, 11, 14, 17]
    small_belief = Belief(3, 0.6 * np.eye(2))
    correlated = Belief(3, np.array([[0.8, 0.3], [0.3, 0.4]]))

    def small_localization(method: Method) -> object:
        return compute_voa(
            small_map, small_plan, noise, "localization", small_steps, correlated, method=method
        )

    fast: dict[str, float] = {}
    jobs: dict[str, Callable[[], object]] = {
        "relocation": lambda: compute_voa(cmap, plan, noise, "relocation", steps),
        "localization_exact": lambda: compute_voa(
            cmap, plan, noise, "localization", steps, method="exact"
        ),
        "localization_paper": lambda: compute_voa(
            cmap, plan, noise, "localization", steps, method="paper"
        ),
        "aecd_1000_runs": lambda: run_aecd(
            cmap, plan, noise, "relocation", [steps[7]], runs=1000, seed=1
        ),
        "relocation_small": lambda: compute_voa(
            small_map, small_plan, noise, "relocation", small_steps, belief=small_belief
        ),
        # The service's localization call (its default method) for a robot whose belief is
        # correlated, and the exact rule for the same robot.
        "localization_small_paper": lambda: small_localization("paper"),
        "localization_small_exact": lambda: small_localization("exact"),
    }
    # Short jobs get more repeats: their medians are otherwise at the mercy of one pause.
    repeats = {"relocation_small": 20 * args.repeats, "localization_small_paper": 3 * args.repeats}
    for name, job in jobs.items():
        log(f"timing {name} ({args.repeats} repeats)")
        fast[name] = _median_ms(job, repeats.get(name, args.repeats))

    log("timing the oracle per Gaussian")
    probe = [(plan.points[k], sigma[k]) for k in (10, 40, 80)]

    def oracle_call_on(m: CostMap, mu: np.ndarray, cov: np.ndarray) -> Callable[[], float]:
        return lambda: oracle.oracle_expected_cost(m, mu, cov)

    def oracle_call(mu: np.ndarray, cov: np.ndarray) -> Callable[[], float]:
        return oracle_call_on(cmap, mu, cov)

    per_gaussian_ms = statistics.median(_median_ms(oracle_call(mu, c), 2) for mu, c in probe)
    counts = {
        "relocation": sum(2 * (m - l + 1) for l in steps),
        "localization_paper": sum(_paper_count(plan, sigma[l], l, OUTER_SIGMAS) for l in steps),
        "localization_exact": sum(_exact_count(plan, sigma[l], l, OUTER_SIGMAS) for l in steps),
    }
    oracle_ms = {name: n * per_gaussian_ms for name, n in counts.items()}
    small_sigma = belief_covariances(small_plan, noise, 3, small_belief.cov)
    small_probe = [(small_plan.points[k], small_sigma[k]) for k in (6, 12, 18)]
    small_per_gaussian_ms = statistics.median(
        _median_ms(oracle_call_on(small_map, mu, c), 5) for mu, c in small_probe
    )
    small_count = sum(2 * (small_plan.m - l + 1) for l in small_steps)
    oracle_ms["relocation_small"] = small_count * small_per_gaussian_ms
    corr_sigma = belief_covariances(small_plan, noise, 3, correlated.cov)
    small_counts = {
        "localization_small_paper": sum(
            _paper_count(small_plan, corr_sigma[l], l, OUTER_SIGMAS) for l in small_steps
        ),
        "localization_small_exact": sum(
            _exact_count(small_plan, corr_sigma[l], l, OUTER_SIGMAS) for l in small_steps
        ),
    }
    for name, n in small_counts.items():
        oracle_ms[name] = n * small_per_gaussian_ms
    log("timing the step-by-step AECD simulator")
    rng = np.random.default_rng(1)
    sample = 50
    t = time.perf_counter()
    for _ in range(sample):
        oracle.oracle_paired_run(cmap, plan, noise, "relocation", steps[7], rng)
    oracle_ms["aecd_1000_runs"] = 1000 * (time.perf_counter() - t) * 1000 / sample

    fine = _fine_figures(args.repeats, log)
    marks = _landmark_figures(args.repeats, log, cmap, plan, noise, steps)
    doc: dict[str, Any] = {
        "setting": f"paper map seed 0, path (10,10)->(70,70), m={m}, dsigma=0.2, 15 candidates",
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, "
        f"Python {platform.python_version()}",
        "oracle_per_gaussian_ms": per_gaussian_ms,
        "oracle_gaussians": {**counts, "relocation_small": small_count, **small_counts},
        "small_setting": "16x16 random map (seed 0), path (2,2)->(14,18), m=20, belief step 3, "
        "5 candidates; localization_small_*: belief [[0.8,0.3],[0.3,0.4]]",
    }
    for name in jobs:
        doc[f"{name}_ms"] = fast[name]
        doc[f"{name}_oracle_ms"] = oracle_ms[name]
        doc[f"{name}_speedup"] = oracle_ms[name] / fast[name]
    doc["fine"] = fine
    doc["landmarks"] = marks
    if args.json:
        print(json.dumps(doc))
    else:
        print(f"{doc['setting']}\n{doc['machine']}")
        print(f"{'figure':<26}{'engine ms':>12}{'oracle ms':>16}{'speed-up':>12}")
        for name in jobs:
            print(
                f"{name:<26}{fast[name]:>12.3f}{oracle_ms[name]:>16.0f}"
                f"{oracle_ms[name] / fast[name]:>11.0f}×"
            )
        print("(oracle: per-Gaussian time × Gaussians of the direct formula; AECD: sampled runs)")
        print(f"(*_small: {doc['small_setting']})")
        print(f"\nfine setting: {fine['setting']}")
        print(f"{'figure':<34}{'ms':>10}{'cpu ms':>10}{'baseline ms':>14}{'ratio':>11}")
        for name, base in _FINE_BASELINES.items():
            print(
                f"{name:<34}{fine[name + '_ms']:>10.1f}{fine[name + '_cpu_ms']:>10.1f}"
                f"{fine[base + '_ms']:>14.1f}{fine[base + '_ms'] / fine[name + '_ms']:>10.1f}×"
            )
        print(
            "(baselines: relocation — the oracle's per-Gaussian time × its Gaussians; "
            "localization — the polar rule with smoothed maps off, i.e. the dense path of "
            "before; relocation and exact: the engine's default rules, separable and polar: "
            "its rules without the Fourier ones (what anisotropic beliefs and noise take); "
            "cold: per-map caches filled in the call, warm: kept from an earlier call; "
            "cpu ms: this process's CPU time, which other jobs on a loaded machine inflate "
            "far less than the wall time)"
        )
        print(f"\nlandmark setting: {marks['setting']}")
        print(
            f"{'figure':<35}{'cands':>6}{'ms':>9}{'cpu ms':>9}  {'baseline':<38}"
            f"{'ms':>8}{'cpu ms':>8}{'ratio':>8}{'cpu':>8}"
        )
        for name, base in marks["baselines"].items():
            print(
                f"{name:<35}{len(marks['candidates'][name]):>6}{marks[name + '_ms']:>9.1f}"
                f"{marks[name + '_cpu_ms']:>9.1f}  {base:<38}{marks[base + '_ms']:>8.1f}"
                f"{marks[base + '_cpu_ms']:>8.1f}{marks[name + '_ratio']:>7.2f}×"
                f"{marks[name + '_cpu_ratio']:>7.2f}×"
            )
        print(
            "(ratio: figure ms / baseline ms, both from this run, cpu: the same of CPU "
            "times — what the fixes or R_h cost "
            "over the same call without them; baselines: the same kind, map, plan and "
            "candidates without fixes, and for approx_localization exact localization on the "
            f"same inputs (with the same fixes for *_fixes); cands: {marks['candidate_note']}; "
            f"calls over {_SLOW_MS:.0f} ms timed once, the others medians of the repeats)"
        )
    return 0


#: Landmark figures and the baseline each is printed against (``_landmark_figures``).
_LANDMARK_BASELINES = {
    "relocation_fixes": "relocation_no_fixes",
    "localization_exact_fixes": "localization_exact_no_fixes",
    "approx_localization_iso": "localization_exact_no_fixes",
    "approx_localization_corr": "localization_exact_no_fixes_1",
    "approx_localization_iso_fixes": "localization_exact_fixes",
    "aecd_1000_runs_fixes": "aecd_1000_runs_no_fixes",
    "aecd_localization_1000_runs_fixes": "aecd_localization_1000_runs_no_fixes",
}

#: A job whose one call takes longer than this (ms) is timed once; the others are medians.
_SLOW_MS = 500.0


def _timed(fn: Callable[[], object], repeats: int) -> tuple[float, float, int]:
    """Wall and CPU time (ms) of ``fn`` and how many timed calls they are the median of: one
    untimed call first (warm caches) unless it takes over ``_SLOW_MS``, when that first call
    is the figure (the map's caches are warm from the paper table; a slow call is dominated
    by its own quadrature, not by them)."""
    wall, cpu = time.perf_counter(), time.process_time()
    fn()
    first = 1000 * (time.perf_counter() - wall), 1000 * (time.process_time() - cpu)
    if first[0] > _SLOW_MS:
        return first[0], first[1], 1
    walls, cpus = [], []
    for _ in range(repeats):
        wall, cpu = time.perf_counter(), time.process_time()
        fn()
        walls.append(1000 * (time.perf_counter() - wall))
        cpus.append(1000 * (time.process_time() - cpu))
    return statistics.median(walls), statistics.median(cpus), repeats


def _landmark_figures(
    repeats: int,
    log: Callable[[str], None],
    cmap: Any,
    plan: Any,
    noise: Any,
    steps: list[int],
) -> dict[str, Any]:
    """Landmark fixes (§11) and approx_localization (§12) on the paper setting, each beside
    the same computation without what it adds, measured in the same run.

    Two landmarks beside the paper path, (30, 31) and (52, 50), sensed within 4 m with
    ``R = 0.05·I``: 14 fixed steps (26–32 and 55–61) of the 85.  The helper's ``R_h``:
    ``0.3·I`` (isotropic) and ``[[0.3, 0.05], [0.05, 0.2]]`` (correlated).  Relocation takes
    the 15 paper candidates.  Localization with fixes and approx_localization take the
    general polar quadrature (no Fourier rule): ~0.5–2 s per candidate, and ~5–20 s with a
    correlated ``R_h``, so they take the candidates 24, 40 and 56 (paper candidates 4, 8 and
    12), the correlated ``R_h`` only 40, and their baselines the same candidates.  The Monte
    Carlo: 1000 paired runs at candidate 40, relocation (as ``aecd_1000_runs``) and
    localization, with and without fixes."""
    from coordinator.voa.aecd import run_aecd
    from coordinator.voa.engine import compute_voa
    from robots.model.sensing import Landmarks, Sensing, plan_fixes

    landmarks = Landmarks(np.array([[30.0, 31.0], [52.0, 50.0]]), Sensing.of(4.0, [0.05, 0, 0.05]))
    fixes = plan_fixes(plan, landmarks, landmarks.sensing)
    assert fixes is not None
    iso, corr = [0.3, 0.0, 0.3], [0.3, 0.05, 0.2]
    three = [steps[3], steps[7], steps[11]]
    one = [steps[7]]

    def voa(kind: Any, cands: list[int], **kw: Any) -> Callable[[], object]:
        return lambda: compute_voa(cmap, plan, noise, kind, cands, method="exact", **kw)

    def aecd(kind: Any, **kw: Any) -> Callable[[], object]:
        return lambda: run_aecd(cmap, plan, noise, kind, one, runs=1000, seed=1, **kw)

    # Each baseline just before the figures it is printed against.
    jobs: dict[str, tuple[list[int], Callable[[], object]]] = {
        "relocation_no_fixes": (steps, voa("relocation", steps)),
        "relocation_fixes": (steps, voa("relocation", steps, fixes=fixes)),
        "localization_exact_no_fixes": (three, voa("localization", three)),
        "localization_exact_fixes": (three, voa("localization", three, fixes=fixes)),
        "approx_localization_iso": (three, voa("approx_localization", three, fix_cov=iso)),
        "approx_localization_iso_fixes": (
            three,
            voa("approx_localization", three, fixes=fixes, fix_cov=iso),
        ),
        "localization_exact_no_fixes_1": (one, voa("localization", one)),
        "approx_localization_corr": (one, voa("approx_localization", one, fix_cov=corr)),
        "aecd_1000_runs_no_fixes": (one, aecd("relocation")),
        "aecd_1000_runs_fixes": (one, aecd("relocation", fixes=fixes)),
        "aecd_localization_1000_runs_no_fixes": (one, aecd("localization")),
        "aecd_localization_1000_runs_fixes": (one, aecd("localization", fixes=fixes)),
    }
    fixed = fixes.indices
    out: dict[str, Any] = {
        "setting": "the paper setting; landmarks (30,31), (52,50), range 4, R = 0.05 I: "
        f"{len(fixed)} fixed steps {fixed}; R_h iso [0.3,0,0.3], corr [0.3,0.05,0.2] "
        "([xx,xy,yy]); AECD: 1000 runs at step "
        f"{one[0]}",
        "fixed_steps": fixed,
        "baselines": dict(_LANDMARK_BASELINES),
        "ratio": "figure_ms / baseline_ms (cpu_ratio: of the *_cpu_ms)",
        "candidates": {name: cands for name, (cands, _) in jobs.items()},
        "candidate_note": f"relocation the {len(steps)} paper candidates, localization and "
        f"approx_localization {three}, the correlated R_h and AECD {one}",
    }
    for name, (cands, job) in jobs.items():
        log(f"timing {name} ({len(cands)} candidate{'s' if len(cands) > 1 else ''})")
        out[f"{name}_ms"], out[f"{name}_cpu_ms"], out[f"{name}_timed_calls"] = _timed(job, repeats)
    for name, base in _LANDMARK_BASELINES.items():
        out[f"{name}_ratio"] = out[f"{name}_ms"] / out[f"{base}_ms"]
        out[f"{name}_cpu_ratio"] = out[f"{name}_cpu_ms"] / out[f"{base}_cpu_ms"]
    return out


#: Fine-map figures and the baseline each is printed against.
_FINE_BASELINES = {
    "fine_relocation": "fine_relocation_oracle",
    "fine_relocation_separable": "fine_relocation_oracle",
    "fine_localization_exact_cold": "fine_localization_exact_dense",
    "fine_localization_exact_warm": "fine_localization_exact_dense",
    "fine_localization_polar_cold": "fine_localization_exact_dense",
    "fine_localization_polar_warm": "fine_localization_exact_dense",
}


def _fine_figures(repeats: int, log: Callable[[str], None]) -> dict[str, Any]:
    """The issue's fine setting: a 20 m × 20 m floor plan at 0.05 m (400×400, seed 7), a
    random 20 m waypoint path through its free space (seed 0) at 0.25 m steps (m = 80), the
    paper's noise per metre (Q = 0.05 m²·I per step), 15 paper candidates, one robot.
    Localization is timed cold (a fresh map object: every smoothed-map panel built in the
    call), warm (a second call on the same map object, as a service keeps it), by the
    engine's default rule and by its polar rule only, and by the polar rule with smoothed
    maps off (the baseline); the slow ones once each, relocation as a median
    (wall time) and a minimum (CPU time) of its repeats."""
    from coordinator.voa import gaussian_cost, oracle
    from coordinator.voa.engine import compute_voa
    from robots.model.costmap import CostMap
    from robots.model.mapgen import floorplan_map, free_space_path
    from robots.model.motion import MotionNoise, Plan, belief_covariances, paper_candidates

    values = floorplan_map(7)
    plan = Plan.from_waypoints(
        free_space_path(CostMap(values, 0.05), np.random.default_rng(0), 20.0), 0.25
    )
    noise = MotionNoise.isotropic(0.05)
    steps = paper_candidates(plan.m)

    def fresh() -> CostMap:
        return CostMap(values, resolution=0.05, outside_cost=0.5)

    def localization(cmap: CostMap) -> tuple[float, float]:
        """Wall and CPU time (ms) of one exact localization call."""
        wall, cpu = time.perf_counter(), time.process_time()
        compute_voa(cmap, plan, noise, "localization", steps, method="exact")
        return 1000 * (time.perf_counter() - wall), 1000 * (time.process_time() - cpu)

    out: dict[str, Any] = {
        "setting": f"floorplan:7 (400x400 at 0.05 m), 20 m path (seed 0), step 0.25 m, "
        f"m={plan.m}, Q=0.05 m^2 I per step, 15 candidates"
    }
    cmap = fresh()
    log("timing fine_relocation (the default rule and the separable one)")
    for rule, polar in (("relocation", False), ("relocation_separable", True)):
        with _polar_rule(polar):
            out[f"fine_{rule}_ms"] = _median_ms(
                lambda: compute_voa(cmap, plan, noise, "relocation", steps), repeats
            )
            cpu = []
            for _ in range(repeats):
                t = time.process_time()
                compute_voa(cmap, plan, noise, "relocation", steps)
                cpu.append(1000 * (time.process_time() - t))
        out[f"fine_{rule}_cpu_ms"] = min(cpu)
    sigma = belief_covariances(plan, noise)

    def oracle_at(k: int) -> Callable[[], float]:
        return lambda: oracle.oracle_expected_cost(cmap, plan.points[k], sigma[k])

    per_gaussian = statistics.median(_median_ms(oracle_at(k), 1) for k in (10, 40, 70))
    out["fine_relocation_oracle_ms"] = per_gaussian * sum(2 * (plan.m - l + 1) for l in steps)
    log("timing fine localization (the default rule and the polar rule cold and warm, dense)")
    for rule, polar in (("exact", False), ("polar", True)):
        warm_map = fresh()
        with _polar_rule(polar):
            for name in ("cold", "warm"):
                wall, cpu_ms = localization(warm_map)
                out[f"fine_localization_{rule}_{name}_ms"] = wall
                out[f"fine_localization_{rule}_{name}_cpu_ms"] = cpu_ms
    gaussian_cost.SMOOTHED = False
    try:
        with _polar_rule(True):
            wall, cpu_ms = localization(fresh())
    finally:
        gaussian_cost.SMOOTHED = True
    out["fine_localization_exact_dense_ms"] = wall
    out["fine_localization_exact_dense_cpu_ms"] = cpu_ms
    return out


#: The engine's switches of its Fourier rules for isotropic inputs (localization and
#: relocation); ``_polar_rule`` turns off those the engine has.
_FOURIER_SWITCHES = ("FOURIER_ISOTROPIC", "FOURIER_RELOCATION")


@contextlib.contextmanager
def _polar_rule(on: bool) -> Iterator[None]:
    """With ``on``, the engine without its Fourier rules for the block: exact localization
    by the polar rules of ``localization_quadrature``, relocation by the separable sums of
    ``gaussian_cost`` (what anisotropic beliefs and noise take)."""
    from coordinator.voa import engine

    switches = [name for name in _FOURIER_SWITCHES if on and hasattr(engine, name)]
    previous = {name: getattr(engine, name) for name in switches}
    for name in switches:
        setattr(engine, name, False)
    try:
        yield
    finally:
        for name, value in previous.items():
            setattr(engine, name, value)


def _paper_count(plan: Any, cov_l: np.ndarray, l: int, outer: float) -> int:
    """Gaussians in ``oracle_localization_paper``: m' per lattice cell, the resumed and the
    remaining plan.  In the paper setting's units (1 m cells, steps of 1 m): only the paper
    and small tables use it; the fine table's oracle counts only relocation terms."""
    p = plan.points[l]
    sd = np.sqrt(np.diag(cov_l))
    ix = np.arange(np.floor(p[0] - outer * sd[0]), np.floor(p[0] + outer * sd[0]) + 1)
    iy = np.arange(np.floor(p[1] - outer * sd[1]), np.floor(p[1] + outer * sd[1]) + 1)
    gx, gy = np.meshgrid(ix + 0.5, iy + 0.5)
    m_corr = np.rint(np.hypot(gx - p[0], gy - p[1]))
    return int(m_corr.sum()) + 2 * (plan.m - l)


def _exact_count(plan: Any, cov_l: np.ndarray, l: int, outer: float) -> int:
    """Gaussians in ``oracle_localization_exact`` at its default rule (10 radial nodes per
    annulus, 128 angles): m'(r) + m − l per node, plus the remaining plan.  Annuli of one
    step of 1 m (the paper and small settings' units, where s = 1 and r = 1); not used by
    the fine table."""
    r_max = outer * np.sqrt(np.linalg.eigvalsh(cov_l)[1])
    annuli = int(np.floor(r_max + 0.5)) + 1
    per_node = sum(n + (plan.m - l) for n in range(annuli))
    return 10 * 128 * per_node + (plan.m - l)
