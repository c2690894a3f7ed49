"""The paper's Figure 1 as a scenario: whom should a helper localize, with and without
landmark sensing (docs/model.md §11)?

Two robots drive parallel corridors past an obstacle each (robots/sim/scenarios/figure1.yaml,
map ``example:figure1``); one helper can localize one of them once, at its waypoint ``w_3``.
Robot 1's obstacle carries a landmark (figure1_landmarks.yaml). The paper argues that robot 1
needs help more when the robots cannot sense the landmark and less when they can. Here the
exact model says so with numbers: VOA of localization at ``w_3`` for each robot in both
settings, the decision the coordinator's own policy code makes from them (§10: the
``path_length`` normalisation, threshold 0, ties to the lower robot id), and AECD at the same
step as the check that the numbers are what the simulator does.

Pure computation apart from reading the bundled files; ``voa reproduce`` writes the result
into its report and draws it (``figures.py``).
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any, Final

import numpy as np

from coordinator.decide.normalise import Scored, choose, normalise
from robots.model.costmap import CostMap
from robots.model.motion import MotionNoise, Plan, step_covariances
from robots.model.sensing import Fixes, Landmarks, load_landmarks, plan_fixes, predict
from robots.sim.scenario import load_cost_map, load_scenario, sensing_of

#: The waypoint the helper can serve (the paper's ``w_3``).
WAYPOINT = 3
SETTINGS = ("without_sensing", "with_sensing")
NORMALISATION: Final = "path_length"


def bundled(name: str) -> Path:
    """A file of robots/sim/scenarios (installed with the package)."""
    return Path(str(resources.files("robots.sim") / "scenarios" / name))


@dataclass(frozen=True)
class Robot:
    robot_id: str
    plan: Plan
    noise: MotionNoise
    #: The step at the waypoint ``w_3`` (the planned point nearest it).
    step: int
    fixes: Fixes | None


def load(landmarks_file: str | Path | None = None) -> tuple[CostMap, Landmarks, list[Robot]]:
    """The scenario's map, its landmarks (the bundled file unless another is given) and its
    robots with the fixes they take when they sense."""
    scenario, base = load_scenario(bundled("figure1.yaml"))
    cmap = load_cost_map(scenario.map or "example:figure1", base)
    landmarks = load_landmarks(landmarks_file or bundled("figure1_landmarks.yaml"), cmap)
    robots = []
    for spec in scenario.robots:
        plan = Plan.from_waypoints(cmap.to_map_frame(spec.waypoints), spec.step_length)
        w3 = cmap.to_map_frame(np.asarray(spec.waypoints[WAYPOINT], dtype=np.float64))
        step = int(np.argmin(np.linalg.norm(plan.points - w3, axis=1)))
        fixes = plan_fixes(plan, landmarks, sensing_of(spec, cmap, landmarks))
        robots.append(Robot(spec.id, plan, spec.noise.model(), step, fixes))
    return cmap, landmarks, robots


def run(
    landmarks_file: str | Path | None = None, runs: int = 5000, seed: int = 0
) -> dict[str, Any]:
    """VOA, AECD, scores and the decision in both settings, as a JSON-able dict."""
    from coordinator.voa.aecd import run_aecd
    from coordinator.voa.engine import compute_voa

    cmap, landmarks, robots = load(landmarks_file)
    out: dict[str, Any] = {
        "waypoint": WAYPOINT,
        "normalisation": NORMALISATION,
        "landmarks": landmarks.points.tolist(),
        "sensing": None
        if landmarks.sensing is None
        else {"range": landmarks.sensing.range, "cov": landmarks.sensing.cov.tolist()},
        "runs": runs,
        "robots": {
            r.robot_id: {"waypoints": r.plan.waypoints.tolist(), "step": r.step} for r in robots
        },
        "paper_expects": {
            "without_sensing": robots[0].robot_id,
            "with_sensing": robots[1].robot_id,
        },
        "settings": {},
    }
    for setting in SETTINGS:
        rows: dict[str, Any] = {}
        scored = []
        for r in robots:
            fixes = r.fixes if setting == "with_sensing" else None
            voa = compute_voa(cmap, r.plan, r.noise, "localization", [r.step], fixes=fixes)
            reloc = compute_voa(cmap, r.plan, r.noise, "relocation", [r.step], fixes=fixes)
            aecd = run_aecd(
                cmap, r.plan, r.noise, "localization", [r.step], runs=runs, seed=seed, fixes=fixes
            )
            q = step_covariances(r.plan, r.noise)
            pre = predict(q, fixes, 0, np.zeros((2, 2)))[0]
            (score,) = normalise(
                NORMALISATION,
                [float(voa.voa[0])],
                path_length=r.plan.length,
                remaining_cost=voa.expected_cost,
                flight_s=[1.0],
            )
            scored.append(Scored(r.robot_id, "localization", r.step, float(voa.voa[0]), score))
            rows[r.robot_id] = {
                "voa": float(voa.voa[0]),
                "score": score,
                "relocation_voa": float(reloc.voa[0]),
                "aecd": float(aecd.aecd[0]),
                "aecd_ci99": aecd.ci99[0].tolist(),
                "expected_cost": voa.expected_cost,
                "fixed_steps": [] if fixes is None else fixes.indices,
                # 1-sd radius of the position belief at each step (the paper's circles).
                "sd": np.sqrt(np.clip(np.linalg.eigvalsh(pre)[:, 1], 0.0, None)).tolist(),
            }
        choice = choose(scored, threshold=0.0)
        out["settings"][setting] = {
            "robots": rows,
            "decision": None if choice is None else choice.robot_id,
        }
    return out


def markdown(result: dict[str, Any]) -> list[str]:
    """The report's section on Figure 1."""
    lines = [
        "## Beyond the paper: Figure 1 — whom to localize, with and without landmarks",
        "",
        f"Two robots, one helper, one landmark; localization at each robot's w{result['waypoint']}"
        f" (step {', '.join(str(r['step']) for r in result['robots'].values())}); scores "
        f"normalised by {result['normalisation']}; AECD over {result['runs']} runs.",
        "",
        "| setting | robot | VOA | score | AECD [99% CI] | fixed steps | decision |",
        "|---|---|---|---|---|---|---|",
    ]
    for setting, row in result["settings"].items():
        for rid, r in row["robots"].items():
            fixed = r["fixed_steps"]
            span = f"{fixed[0]}–{fixed[-1]}" if fixed else "none"
            lo, hi = r["aecd_ci99"]
            mark = "**chosen**" if row["decision"] == rid else ""
            lines.append(
                f"| {setting.replace('_', ' ')} | {rid} | {r['voa']:.4f} | {r['score']:.5f} | "
                f"{r['aecd']:.4f} [{lo:.4f}, {hi:.4f}] | {span} | {mark} |"
            )
    expects = result["paper_expects"]
    got = {s: row["decision"] for s, row in result["settings"].items()}
    verdict = "as the paper expects" if got == expects else "unlike the paper's expectation"
    lines += [
        "",
        f"The exact model decides {got['without_sensing']} without sensing and "
        f"{got['with_sensing']} with it — {verdict} ({expects['without_sensing']} / "
        f"{expects['with_sensing']}).",
        "",
    ]
    return lines
