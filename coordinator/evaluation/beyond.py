"""``voa reproduce``'s studies beyond the paper (docs/model.md §11–§12).

* **Sensing by plan or by truth.** §11 decides which steps get a landmark fix by the
  *planned* point, which keeps VOA exact; a real robot senses from where it *is*.  On paper
  maps with landmarks placed beside the path, VOA (planned-point rule) is compared with AECD
  under both rules on the same runs: under the planned-point rule they must agree within the
  intervals; under the true-position rule the gap is the approximation's size.
* **Three kinds as the fix blurs.** Relocation, localization and approx_localization with
  ``R_h = r·I`` for growing ``r`` at the same candidates: how much a blurred fix is worth,
  with one setting checked against AECD.

Each study is a pure function of (maps, seed, runs) returning a JSON-able dict.
"""

from __future__ import annotations

import sys
from typing import Any

import numpy as np

from robots.model.costmap import CostMap
from robots.model.mapgen import distance_to_polyline
from robots.model.motion import MotionNoise, Plan, paper_candidates
from robots.model.sensing import Landmarks, Sensing, plan_fixes

NOISE_DELTA_SIGMA = 0.2
#: Landmarks per map, placed uniformly within LANDMARK_OFFSET m of the path's line.
LANDMARKS_PER_MAP = 3
LANDMARK_OFFSET = 4.0
SENSING = Sensing.of(4.0, [0.1, 0.0, 0.1])
#: Helper fix covariances of the three-kinds study: R_h = r·I, m².
FIX_VARIANCES = (0.0, 0.25, 1.0, 4.0)


def _case(seed: int, index: int) -> tuple[CostMap, Plan, Landmarks]:
    """Map ``index`` of the paper's experiment for ``seed`` (the map and path the paper's part
    of the report uses) and landmarks drawn beside the path, away from its ends."""
    from coordinator.evaluation.reproduce import Config, map_case

    cmap, plan = map_case(Config(seed=seed), index)
    rng = np.random.default_rng([seed, index, 11])
    along = plan.points[-1] - plan.points[0]
    normal = np.array([-along[1], along[0]]) / np.linalg.norm(along)
    t = rng.uniform(0.2, 0.8, LANDMARKS_PER_MAP)
    off = rng.uniform(-LANDMARK_OFFSET, LANDMARK_OFFSET, LANDMARKS_PER_MAP)
    points = plan.points[0] + t[:, None] * along + off[:, None] * normal
    assert np.all(distance_to_polyline(points, plan.waypoints) <= LANDMARK_OFFSET + 1e-9)
    return cmap, plan, Landmarks(points, SENSING)


def _progress(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def sensing_gap(maps: int, seed: int, runs: int) -> dict[str, Any]:
    """VOA against AECD with fixes decided by the planned point and by the true position."""
    from coordinator.voa.aecd import TruthSensing, run_aecd
    from coordinator.voa.engine import compute_voa

    noise = MotionNoise.isotropic(NOISE_DELTA_SIGMA)
    z_plan: list[float] = []
    z_truth: list[float] = []
    gap: list[float] = []
    inside_plan = inside_truth = total = 0
    per_kind: dict[str, dict[str, float]] = {}
    for kind in ("relocation", "localization"):
        zp: list[float] = []
        zt: list[float] = []
        rel: list[float] = []
        for i in range(maps):
            _progress(f"  sensing gap: {kind}, map {i + 1}/{maps}")
            cmap, plan, landmarks = _case(seed, i)
            fixes = plan_fixes(plan, landmarks, SENSING)
            steps = paper_candidates(plan.m)
            if kind == "localization":
                steps = steps[::3]  # the general rule takes ~1 s a candidate with fixes
            voa = compute_voa(cmap, plan, noise, kind, steps, fixes=fixes).voa
            by_plan = run_aecd(
                cmap, plan, noise, kind, steps, runs=runs, seed=seed + i, fixes=fixes
            )
            truth = TruthSensing(landmarks.points, SENSING)
            by_truth = run_aecd(
                cmap, plan, noise, kind, steps, runs=runs, seed=seed + i, truth=truth
            )
            half_p = np.diff(by_plan.ci99, axis=1)[:, 0] / 2
            half_t = np.diff(by_truth.ci99, axis=1)[:, 0] / 2
            zp += list(np.abs(voa - by_plan.aecd) / by_plan.stderr)
            zt += list(np.abs(voa - by_truth.aecd) / by_truth.stderr)
            inside_plan += int((np.abs(voa - by_plan.aecd) <= half_p).sum())
            inside_truth += int((np.abs(voa - by_truth.aecd) <= half_t).sum())
            total += len(steps)
            span = max(float(np.ptp(voa)), 1e-12)
            rel += list((by_truth.aecd - voa) / span)
        per_kind[kind] = {
            "mean_abs_z_plan": float(np.mean(zp)),
            "mean_abs_z_truth": float(np.mean(zt)),
            "mean_gap_truth_share_of_range": float(np.mean(rel)),
            "max_abs_gap_truth_share_of_range": float(np.max(np.abs(rel))),
        }
        z_plan += zp
        z_truth += zt
        gap += rel
    return {
        "maps": maps,
        "runs": runs,
        "landmarks_per_map": LANDMARKS_PER_MAP,
        "sensing": {"range": SENSING.range, "cov": SENSING.cov.tolist()},
        "inside_plan": inside_plan / total,
        "inside_truth": inside_truth / total,
        "mean_abs_z_plan": float(np.mean(z_plan)),
        "mean_abs_z_truth": float(np.mean(z_truth)),
        "kinds": per_kind,
    }


def three_kinds(maps: int, seed: int, runs: int) -> dict[str, Any]:
    """Relocation, localization and approx_localization (R_h = r·I) at the same candidates
    (every third of the paper's) on paper maps with landmarks; one ``r`` checked by AECD."""
    from coordinator.voa.aecd import agreement, run_aecd
    from coordinator.voa.engine import compute_voa

    noise = MotionNoise.isotropic(NOISE_DELTA_SIGMA)
    values: dict[str, list[float]] = {"relocation": [], "localization": []}
    for r in FIX_VARIANCES[1:]:
        values[f"approx r={r}"] = []
    checked = FIX_VARIANCES[2]
    inside = total = 0
    for i in range(maps):
        _progress(f"  three kinds: map {i + 1}/{maps}")
        cmap, plan, landmarks = _case(seed, i)
        fixes = plan_fixes(plan, landmarks, SENSING)
        steps = paper_candidates(plan.m)[::3]
        values["relocation"] += list(
            compute_voa(cmap, plan, noise, "relocation", steps, fixes=fixes).voa
        )
        values["localization"] += list(
            compute_voa(cmap, plan, noise, "localization", steps, fixes=fixes).voa
        )
        for r in FIX_VARIANCES[1:]:
            v = compute_voa(
                cmap, plan, noise, "approx_localization", steps, fixes=fixes, fix_cov=r * np.eye(2)
            ).voa
            values[f"approx r={r}"] += list(v)
            if r == checked:
                a = run_aecd(
                    cmap, plan, noise, "approx_localization", steps, runs=runs, seed=seed + i,
                    fixes=fixes, fix_cov=r * np.eye(2),
                )  # fmt: skip
                inside += int(agreement(v, a).inside.sum())
                total += len(steps)
    arr = {k: np.asarray(v) for k, v in values.items()}
    best = np.argmax(np.stack(list(arr.values())), axis=0)
    names = list(arr)
    loc = arr["localization"]
    return {
        "maps": maps,
        "candidates": len(loc),
        "fix_variances": list(FIX_VARIANCES),
        "mean_voa": {k: float(v.mean()) for k, v in arr.items()},
        "share_of_localization": {
            k: float(np.sum(v) / np.sum(loc)) if np.sum(loc) != 0 else None for k, v in arr.items()
        },
        "best_kind_share": {k: float(np.mean(best == j)) for j, k in enumerate(names)},
        "aecd_checked_r": checked,
        "aecd_inside_bonferroni": inside / total if total else None,
    }


def markdown(gap: dict[str, Any], kinds: dict[str, Any]) -> list[str]:
    lines = [
        "## Beyond the paper: sensing decided by the plan or by the truth (§11)",
        "",
        f"{gap['maps']} paper maps, {gap['landmarks_per_map']} landmarks beside each path, range "
        f"{gap['sensing']['range']} m, R = {gap['sensing']['cov'][0][0]} m²·I; {gap['runs']} runs. "
        "VOA uses the planned-point rule; AECD simulates each rule on the same runs.",
        "",
        "| kind | mean abs z, plan rule | mean abs z, truth rule "
        "| mean (AECD_truth − VOA) / VOA range | max abs |",
        "|---|---|---|---|---|",
    ]
    for kind, row in gap["kinds"].items():
        lines.append(
            f"| {kind} | {row['mean_abs_z_plan']:.2f} | {row['mean_abs_z_truth']:.2f} | "
            f"{row['mean_gap_truth_share_of_range']:+.1%} | "
            f"{row['max_abs_gap_truth_share_of_range']:.1%} |"
        )
    lines += [
        "",
        f"Inside the 99% interval: {gap['inside_plan']:.1%} under the plan rule (99% expected), "
        f"{gap['inside_truth']:.1%} under the truth rule.",
        "",
        "## Beyond the paper: three kinds of assistance as the helper's fix blurs (§12)",
        "",
        f"{kinds['maps']} paper maps with landmarks, {kinds['candidates']} (map, candidate) "
        "pairs; approx_localization with R_h = r·I m².",
        "",
        "| kind | mean VOA | share of localization's | best kind share |",
        "|---|---|---|---|",
    ]
    for k, v in kinds["mean_voa"].items():
        share = kinds["share_of_localization"][k]
        lines.append(
            f"| {k} | {v:.4f} | {'' if share is None else f'{share:.1%}'} | "
            f"{kinds['best_kind_share'][k]:.0%} |"
        )
    if kinds["aecd_inside_bonferroni"] is not None:
        lines += [
            "",
            f"approx_localization at r = {kinds['aecd_checked_r']}: "
            f"{kinds['aecd_inside_bonferroni']:.0%} of candidates inside the Bonferroni-corrected"
            " AECD intervals.",
        ]
    lines.append("")
    return lines
