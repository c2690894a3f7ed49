"""``voa compute`` and ``voa aecd``: VOA and its Monte Carlo check for one path on one map;
``voa map``: write any map the project takes as ROS map_server files.

Bad arguments exit with status 2 and a one-line reason. ``--map paper:SEED`` generates the
paper's random map for that seed, ``--map floorplan:SEED[:WxH]`` a floor plan, instead of
reading a file.

``--landmarks FILE`` gives the path landmark fixes (docs/model.md §11) by the file's own
sensing model; ``--kind approx_localization`` (§12) needs the helper's fix covariance
``--fix-cov RXX,RXY,RYY`` (in the map file's frame, like ``--q``) and the exact method.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from robots.model.costmap import CostMap, MapError
from robots.model.motion import ModelError, MotionNoise, Plan

if TYPE_CHECKING:
    from robots.model.sensing import Fixes

#: The kinds of assistance ``compute`` and ``aecd`` take.
KINDS = ("relocation", "localization", "approx_localization")


class UsageError(ValueError):
    """An argument that parses but makes no sense; reported in one line."""


def _floats(text: str, count: int | None, what: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise UsageError(f"{what} must be comma-separated numbers, got {text!r}") from None
    if count is not None and len(values) != count:
        raise UsageError(f"{what} needs {count} numbers, got {len(values)} in {text!r}")
    if not all(np.isfinite(values)):
        raise UsageError(f"{what} must be finite, got {text!r}")
    return values


def parse_path(text: str) -> np.ndarray:
    """``"X0,Y0;X1,Y1;..."`` → waypoints (T+1, 2)."""
    points = [p for p in text.replace(" ", "").split(";") if p]
    return np.array([_floats(p, 2, f"waypoint {p!r}") for p in points], dtype=np.float64)


def parse_candidates(text: str) -> str | list[int]:
    if text in ("paper", "all"):
        return text
    try:
        return [int(v) for v in text.split(",")]
    except ValueError:
        raise UsageError(
            f"--candidates must be paper, all or comma-separated steps, got {text!r}"
        ) from None


def add_model_arguments(p: argparse.ArgumentParser) -> None:
    """The inputs shared by ``compute`` and ``aecd`` (and ``reproduce``-style tools)."""
    p.add_argument(
        "--map",
        required=True,
        help="cost map: .npy, .csv, ROS .yaml, paper:SEED or floorplan:SEED[:WxH] (metres)",
    )
    p.add_argument("--resolution", type=float, help="metres per cell (default: the file's, or 1)")
    p.add_argument("--origin", type=float, nargs=2, metavar=("OX", "OY"), help="lower-left corner")
    p.add_argument("--outside-cost", type=float, default=0.0, help="cost off the grid (default 0)")
    p.add_argument(
        "--path",
        required=True,
        help='waypoints "X0,Y0;X1,Y1;..." in metres (a leading minus sign is fine)',
    )
    p.add_argument("--step-length", type=float, default=1.0, help="metres per step (default 1)")
    add_noise_arguments(p, required=True)
    p.add_argument("--kind", required=True, choices=KINDS)
    p.add_argument(
        "--method",
        default="exact",
        choices=["exact", "paper"],
        help="localization (approx_localization: exact only)",
    )
    p.add_argument(
        "--landmarks",
        metavar="FILE",
        help="landmarks file (YAML or JSON: landmarks [{x, y}] and sensing {range, cov}, in "
        "the map file's frame): steps whose planned point is within range get a fix (§11)",
    )
    p.add_argument(
        "--fix-cov",
        metavar="RXX,RXY,RYY",
        help="the helper's fix covariance R_h (m², map file's frame) of approx_localization "
        "(§12; required for that kind, refused for the others)",
    )
    p.add_argument(
        "--candidates",
        default="paper",
        help="paper (default): the paper's 15 steps (i+3)*round(m/22), i = 0..14, where all are "
        "inside 0 < l < m, else the same fractions of the plan, floor((i+3)*m/22 + 1/2) kept "
        "within 1..m-1, repeats dropped (up to 15 steps); all; or L1,L2,...",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")


def add_noise_arguments(p: argparse.ArgumentParser, *, required: bool) -> None:
    """The per-step noise flags (one of three), shared with ``voa load-bench``."""
    noise = p.add_mutually_exclusive_group(required=required)
    noise.add_argument("--delta-sigma", type=float, help="isotropic per-step variance ΔΣ (m²)")
    noise.add_argument("--q", help="world-frame per-step covariance QXX,QXY,QYY (m²)")
    noise.add_argument("--q-path", help="path-frame per-step variances ALONG,CROSS (m²)")


def noise_of(args: argparse.Namespace, cmap: CostMap) -> MotionNoise | None:
    """The noise the flags of :func:`add_noise_arguments` give (None when none was given);
    a world-frame ``--q`` is in the map file's frame and is turned into the map's own.
    Raises UsageError or ModelError."""
    if args.delta_sigma is not None:
        return MotionNoise.isotropic(args.delta_sigma)
    if args.q is not None:
        qxx, qxy, qyy = _floats(args.q, 3, "--q")
        q = cmap.cov_to_map_frame([[qxx, qxy], [qxy, qyy]])
        return MotionNoise.world(float(q[0, 0]), float(q[0, 1]), float(q[1, 1]))
    if args.q_path is not None:
        return MotionNoise.path_frame(*_floats(args.q_path, 2, "--q-path"))
    return None


def add_compute_arguments(p: argparse.ArgumentParser) -> None:
    add_model_arguments(p)


def add_aecd_arguments(p: argparse.ArgumentParser) -> None:
    add_model_arguments(p)
    p.add_argument("--runs", type=int, required=True, help="paired runs per candidate")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")


def add_map_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("spec", metavar="SPEC", help="floorplan:SEED[:WxH], paper:SEED or a map file")
    p.add_argument("--out", required=True, help="folder for <name>.yaml and <name>.pgm")
    p.add_argument("--name", help="file name stem (default from SPEC: floorplan_7, paper_0, …)")


def run_map(args: argparse.Namespace) -> int:
    """Write ``DIR/<name>.yaml`` + ``DIR/<name>.pgm``: trinary (map_saver's pixels) when every
    cost is 0, 0.5 or 1 — a floor plan reads back exactly — else raw (occupancy = 100·cost,
    read back to within 0.005)."""
    from pathlib import Path

    from robots.model.mapfiles import load_map, map_name, save_map

    try:
        cmap = load_map(args.spec)
        name = args.name or map_name(args.spec)
        if not name or "/" in name or name.startswith("."):
            raise UsageError(f"--name must be a plain file name stem, got {name!r}")
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        exact = bool(np.isin(cmap.values, (0.0, 0.5, 1.0)).all())
        target = out / f"{name}.yaml"
        save_map(cmap, target, mode="trinary" if exact else "raw")
    except (MapError, UsageError, OSError) as exc:
        return _fail(str(exc))
    ny, nx = cmap.shape
    print(
        f"{target} + {target.with_suffix('.pgm').name}: {nx}x{ny} cells at {cmap.resolution} m"
        + ("" if exact else " (raw mode: costs rounded to 0.01)")
    )
    return 0


@dataclass(frozen=True)
class Inputs:
    """What ``compute`` and ``aecd`` run on, every value in the map's own frame."""

    cmap: CostMap
    plan: Plan
    noise: MotionNoise
    candidates: str | list[int]
    #: The plan's landmark fixes (None: no landmarks, or no step near one).
    fixes: Fixes | None = None
    #: R_h of approx_localization (None for the other kinds).
    fix_cov: np.ndarray | None = None


def load_inputs(args: argparse.Namespace) -> tuple[CostMap, Plan, MotionNoise, str | list[int]]:
    """The map, plan, noise and candidates of ``args`` (:func:`inputs_of` has the rest)."""
    i = inputs_of(args)
    return i.cmap, i.plan, i.noise, i.candidates


def inputs_of(args: argparse.Namespace) -> Inputs:
    """The map, plan, noise, candidates, fixes and fix covariance of ``args``.  Raises
    UsageError, MapError, ModelError (LandmarkError) or OSError."""
    from robots.model.mapfiles import load_map

    if args.kind == "approx_localization" and args.method == "paper":
        raise UsageError(
            "--kind approx_localization has no paper recipe (docs/model.md §12): use --method exact"
        )
    if args.kind == "approx_localization" and args.fix_cov is None:
        raise UsageError(
            "--kind approx_localization needs the helper's fix covariance --fix-cov RXX,RXY,RYY"
        )
    if args.kind != "approx_localization" and args.fix_cov is not None:
        raise UsageError(f"--fix-cov is for --kind approx_localization, not {args.kind}")
    origin = (args.origin[0], args.origin[1]) if args.origin else None
    cmap = load_map(
        args.map, resolution=args.resolution, origin=origin, outside_cost=args.outside_cost
    )
    # A rotated ROS map is used in its own frame; the path and a world-frame Q come in the
    # file's frame (what RViz shows) and are turned into it (identity for unrotated maps).
    plan = Plan.from_waypoints(cmap.to_map_frame(parse_path(args.path)), args.step_length)
    noise = noise_of(args, cmap)
    assert noise is not None, "argparse requires one noise flag"
    fixes = landmark_fixes(args.landmarks, cmap, plan) if args.landmarks else None
    fix_cov = None
    if args.fix_cov is not None:
        from robots.model.sensing import as_cov

        rxx, rxy, ryy = _floats(args.fix_cov, 3, "--fix-cov")
        fix_cov = cmap.cov_to_map_frame(as_cov([rxx, rxy, ryy], "--fix-cov"))
    return Inputs(cmap, plan, noise, parse_candidates(args.candidates), fixes, fix_cov)


def landmark_fixes(path: str, cmap: CostMap, plan: Plan) -> Fixes | None:
    """The fixes of ``plan`` near the landmarks of file ``path``, by the file's sensing
    (UsageError when it has none: there is no robot here to declare one)."""
    from robots.model.sensing import load_landmarks, plan_fixes

    landmarks = load_landmarks(path, cmap)
    if landmarks.sensing is None:
        raise UsageError(
            f"--landmarks {path}: the file has no sensing model (sensing: {{range, cov}}), "
            "so no step would get a fix"
        )
    return plan_fixes(plan, landmarks, landmarks.sensing)


def _fail(message: str) -> int:
    print(f"voa: error: {message}", file=sys.stderr)
    return 2


def run_compute(args: argparse.Namespace) -> int:
    from coordinator.voa.engine import compute_voa

    try:
        i = inputs_of(args)
        plan = i.plan
        result = compute_voa(
            i.cmap,
            plan,
            i.noise,
            args.kind,
            i.candidates,
            method=args.method,
            fixes=i.fixes,
            fix_cov=i.fix_cov,
        )
    except (MapError, ModelError, UsageError, ValueError, OSError) as exc:
        return _fail(str(exc))
    rows = [
        {"step": int(s), "tau": float(t), "voa": float(v)}
        for s, t, v in zip(result.steps, result.tau, result.voa, strict=True)
    ]
    doc = _header(plan, args, result.expected_cost) | {"candidates": rows}
    _emit(doc, args.json, ["step", "tau", "voa"])
    return 0


def run_aecd(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from coordinator.voa.aecd import run_aecd as aecd

    try:
        i = inputs_of(args)
        plan = i.plan
        with tqdm(total=args.runs, unit="run", file=sys.stderr, disable=None, leave=False) as bar:
            result = aecd(
                i.cmap,
                plan,
                i.noise,
                args.kind,
                i.candidates,
                runs=args.runs,
                seed=args.seed,
                progress=lambda done, _total: bar.update(done - bar.n),
                fixes=i.fixes,
                fix_cov=i.fix_cov,
            )
    except (MapError, ModelError, UsageError, ValueError, OSError) as exc:
        return _fail(str(exc))
    rows = [
        {
            "step": int(s),
            "tau": float(t),
            "aecd": float(a),
            "stderr": float(e),
            "ci99": [float(ci[0]), float(ci[1])],
        }
        for s, t, a, e, ci in zip(
            result.steps, result.tau, result.aecd, result.stderr, result.ci99, strict=True
        )
    ]
    doc = _header(plan, args, result.expected_cost) | {
        "runs": result.runs,
        "seed": args.seed,
        "candidates": rows,
    }
    _emit(doc, args.json, ["step", "tau", "aecd", "stderr", "ci99"])
    return 0


def _header(plan: Plan, args: argparse.Namespace, expected_cost: float) -> dict[str, Any]:
    return {
        "m": plan.m,
        "kind": args.kind,
        "method": args.method,
        "expected_cost": float(expected_cost),
    }


def _emit(doc: dict[str, Any], as_json: bool, columns: list[str]) -> None:
    if as_json:
        print(json.dumps(doc))
        return
    print(
        f"kind={doc['kind']} method={doc['method']} m={doc['m']} "
        f"expected unassisted cost={doc['expected_cost']:.6f}"
        + (f" runs={doc['runs']} seed={doc['seed']}" if "runs" in doc else "")
    )
    print("  ".join(f"{c:>22}" if c == "ci99" else f"{c:>10}" for c in columns))
    for row in doc["candidates"]:
        cells = []
        for c in columns:
            v = row[c]
            if c == "step":
                cells.append(f"{v:>10d}")
            elif c == "ci99":
                cells.append(f"[{v[0]:>9.5f}, {v[1]:>9.5f}]")
            else:
                cells.append(f"{v:>10.5f}")
        print("  ".join(cells))
