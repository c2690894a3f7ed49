"""``voa reproduce``: the paper's simulated evaluation (Section IV and the supplementary
results, spec voa-model.md §9) in one command, written to ``--out DIR``.

Each map is one job, run in worker processes (spawn start method: no fork after numpy or
zenoh state exists) and written to ``DIR/maps/map_NNN.json`` as it finishes, so an
interrupted run resumes where it stopped when the same command is repeated.  Everything is
seeded: map i draws from ``SeedSequence([seed, i])``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import signal
import sys
import time
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from coordinator.voa.engine import Kind

PAPER = {
    "cordiality": {
        "relocation": {"top1": 0.60, "top2": 0.85, "top3": 0.92, "top1_within_20pct": 0.85}
    },
    "gap_tables": {
        "relocation": {"voa1_voa2_pct": [5.8, 5.9], "voa1_voa3_pct": [12.4, 12.9]},
        "localization": {"voa1_voa2_pct": [2.6, 3.2], "voa1_voa3_pct": [6.6, 7.0]},
    },
    "lab_within_one_sd": 3999 / 4000,
    "maps": 100,
    "runs": {"relocation": 1000, "localization": 5000},
    "published_code_runtime": "on the order of days for the same simulated scenarios",
}
KINDS: tuple[Kind, ...] = ("relocation", "localization")


@dataclass(frozen=True)
class Config:
    maps: int = 100
    runs_relocation: int = 1000
    runs_localization: int = 5000
    seed: int = 0
    sim_delta_sigma: float = 0.2
    delta_sigmas: tuple[float, ...] = (0.15, 0.175, 0.2, 0.225, 0.25)
    #: Maps whose AECD is also run at more runs, to separate model from sampling error.
    scaling_maps: int = 20
    scaling_runs: tuple[int, ...] = (1000, 3000, 10000)
    mismatch_maps: int = 1000
    #: Beyond the paper (coordinator/evaluation/beyond.py, figure1.py): maps of its studies,
    #: runs of their AECD, and the Figure 1 scenario's landmarks file (None: the bundled one).
    beyond_maps: int = 4
    beyond_runs: int = 5000
    landmarks: str | None = None

    def digest(self) -> str:
        return hashlib.sha256(json.dumps(asdict(self), sort_keys=True).encode()).hexdigest()[:12]


QUICK = Config(
    maps=6,
    runs_relocation=400,
    runs_localization=800,
    delta_sigmas=(0.15, 0.2, 0.25),
    scaling_maps=3,
    scaling_runs=(400, 1600),
    mismatch_maps=30,
    beyond_maps=1,
    beyond_runs=2000,
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--out", default="out/reproduce", help="output directory (default out/reproduce)"
    )
    p.add_argument("--maps", type=int, help="number of random maps (default 100)")
    p.add_argument("--runs", type=int, help="paired runs per candidate (default 1000 / 5000)")
    p.add_argument("--seed", type=int, help="seed (default 0)")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="worker processes")
    p.add_argument("--quick", action="store_true", help="a small run for a first look (< 1 min)")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument(
        "--landmarks",
        metavar="FILE",
        help="landmarks of the Figure 1 scenario (default: robots/sim/scenarios/"
        "figure1_landmarks.yaml)",
    )


def config_from_args(args: argparse.Namespace) -> Config:
    base = QUICK if args.quick else Config()
    changes: dict[str, Any] = {}
    if args.maps is not None:
        if args.maps < 1:
            raise ValueError("--maps must be at least 1")
        changes["maps"] = args.maps
        changes["scaling_maps"] = min(base.scaling_maps, args.maps)
    if args.runs is not None:
        if args.runs < 2:
            raise ValueError("--runs must be at least 2")
        changes["runs_relocation"] = args.runs
        changes["runs_localization"] = args.runs
    if args.seed is not None:
        changes["seed"] = args.seed
    if args.workers < 1:
        raise ValueError("--workers must be at least 1")
    if getattr(args, "landmarks", None) is not None:
        from coordinator.evaluation.figure1 import load

        load(args.landmarks)  # a bad file is refused before any work starts
        changes["landmarks"] = str(Path(args.landmarks).resolve())
    return Config(**(asdict(base) | changes)) if changes else base


# --- one map ------------------------------------------------------------------------------


def map_case(config: Config, index: int) -> tuple[Any, Any]:
    """The seeded map and straight paper path of map ``index``."""
    from robots.model.costmap import CostMap
    from robots.model.mapgen import paper_path, paper_random_map
    from robots.model.motion import Plan

    rng = np.random.default_rng(np.random.SeedSequence([config.seed, index]))
    cmap = CostMap(paper_random_map(rng))
    start, end = paper_path(rng)
    return cmap, Plan.from_waypoints([start, end])


def run_map(config: Config, index: int) -> dict[str, Any]:
    """Everything the report needs from one map: VOA per ΔΣ and kind (and the paper's
    localization recipe), AECD with its standard error, and the run-count scaling."""
    from coordinator.voa.aecd import run_aecd
    from coordinator.voa.engine import compute_voa
    from robots.model.motion import MotionNoise, paper_candidates

    t0 = time.perf_counter()
    cmap, plan = map_case(config, index)
    steps = paper_candidates(plan.m)
    out: dict[str, Any] = {
        "map": index,
        "config": config.digest(),
        "m": plan.m,
        "path": plan.waypoints.tolist(),
        "steps": steps,
        "voa": {k: {} for k in KINDS},
        "voa_paper": {},
        "aecd": {},
        "scaling": {},
    }
    for ds in config.delta_sigmas:
        noise = MotionNoise.isotropic(ds)
        for kind in KINDS:
            out["voa"][kind][str(ds)] = compute_voa(cmap, plan, noise, kind, steps).voa.tolist()
    # The paper's recipe is compared with exact at the simulator's ΔΣ only: that is where
    # AECD can tell the two apart.
    sim_ds = config.sim_delta_sigma
    out["voa_paper"][str(sim_ds)] = compute_voa(
        cmap, plan, MotionNoise.isotropic(sim_ds), "localization", steps, method="paper"
    ).voa.tolist()
    sim = MotionNoise.isotropic(config.sim_delta_sigma)
    runs = {"relocation": config.runs_relocation, "localization": config.runs_localization}
    for k_index, kind in enumerate(KINDS):
        seed = [config.seed, index, k_index]
        result = run_aecd(cmap, plan, sim, kind, steps, runs=runs[kind], seed=_seed(seed))
        out["aecd"][kind] = _aecd_dict(result)
        if index < config.scaling_maps:
            out["scaling"][kind] = {
                str(n): _aecd_dict(
                    run_aecd(cmap, plan, sim, kind, steps, runs=n, seed=_seed([*seed, n]))
                )
                for n in config.scaling_runs
            }
    out["seconds"] = time.perf_counter() - t0
    return out


def _seed(parts: list[int]) -> int:
    return int(np.random.SeedSequence(parts).generate_state(1)[0])


def _aecd_dict(result: Any) -> dict[str, Any]:
    return {
        "mean": result.aecd.tolist(),
        "stderr": result.stderr.tolist(),
        "ci99": result.ci99.tolist(),
        "runs": result.runs,
    }


# --- the run ------------------------------------------------------------------------------


def run(args: argparse.Namespace) -> int:
    # A shell that starts a job in the background has it ignore SIGINT, and Python keeps an
    # ignored SIGINT ignored; interrupt-and-resume must work however the run was started.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        config = config_from_args(args)
    except ValueError as exc:
        print(f"voa: error: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    maps_dir = out / "maps"
    try:
        maps_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        print(f"voa: error: cannot create {out}: {exc}", file=sys.stderr)
        return 2
    marker = out / "config.json"
    if marker.exists():
        previous = json.loads(marker.read_text())
        if previous.get("digest") != config.digest():
            print(
                f"voa: error: {out} holds a run with other settings ({previous.get('settings')});"
                " use another --out or delete it",
                file=sys.stderr,
            )
            return 2
    marker.write_text(json.dumps({"digest": config.digest(), "settings": asdict(config)}))
    started = time.perf_counter()
    pending = [i for i in range(config.maps) if not _map_file(maps_dir, i).exists()]
    if len(pending) < config.maps:
        print(
            f"resuming: {config.maps - len(pending)} of {config.maps} maps already done",
            file=sys.stderr,
        )
    try:
        _run_maps(config, pending, maps_dir, args.workers)
    except KeyboardInterrupt:
        print(
            "\ninterrupted: finished maps are saved; rerun the same command to resume",
            file=sys.stderr,
        )
        return 130
    results = [json.loads(_map_file(maps_dir, i).read_text()) for i in range(config.maps)]
    print("model-mismatch study …", file=sys.stderr)
    from coordinator.evaluation.mismatch import markdown, run_mismatch_study

    mismatch = run_mismatch_study(maps=config.mismatch_maps, seed=config.seed)
    example = _example1(config)
    report = build_report(config, results, mismatch.to_dict(), example)
    report["beyond"] = _beyond(config)
    report["wall_seconds"] = time.perf_counter() - started
    report["machine"] = (
        f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}"
    )
    (out / "report.json").write_text(json.dumps(report, indent=2))
    (out / "report.md").write_text(render_markdown(report, markdown(mismatch)))
    if not args.no_figures:
        from coordinator.evaluation.figures import write_figures

        write_figures(out, results, report, example)
    print(summary_line(report))
    print(f"report: {out / 'report.md'}")
    return 0


def _ignore_sigint() -> None:
    """Workers leave Ctrl-C to the parent, which stops them and saves what is finished."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _map_file(maps_dir: Path, index: int) -> Path:
    return maps_dir / f"map_{index:03d}.json"


def _run_maps(config: Config, pending: list[int], maps_dir: Path, workers: int) -> None:
    from tqdm import tqdm

    from coordinator.voa.blas import one_thread_per_child

    bar = tqdm(total=config.maps, initial=config.maps - len(pending), unit="map", file=sys.stderr)
    # One BLAS thread per worker: the workers already fill the cores, and oversubscribed
    # BLAS threads made one map ~2.5× slower on this 2-core machine.
    with one_thread_per_child():
        pool = ProcessPoolExecutor(
            max_workers=workers, mp_context=get_context("spawn"), initializer=_ignore_sigint
        )
        futures: dict[Future[dict[str, Any]], int] = {}
        queue = list(pending)
        try:
            while queue or futures:
                while queue and len(futures) < 2 * workers:
                    i = queue.pop(0)
                    futures[pool.submit(run_map, config, i)] = i
                done, _ = wait(futures, return_when=FIRST_COMPLETED)
                for fut in done:
                    i = futures.pop(fut)
                    path = _map_file(maps_dir, i)
                    tmp = path.with_suffix(".tmp")
                    tmp.write_text(json.dumps(fut.result()))
                    tmp.replace(path)  # atomic: a map file is complete or absent
                    bar.update(1)
        except BaseException:
            # Ctrl-C (or a failed map): drop the maps in flight — they are redone on resume —
            # instead of waiting for them; finished maps are already on disk.
            workers_alive = getattr(pool, "_processes", None) or {}
            for process in list(workers_alive.values()):
                process.terminate()
            pool.shutdown(wait=False, cancel_futures=True)
            raise
        else:
            pool.shutdown(wait=True)
        finally:
            bar.close()


def _beyond(config: Config) -> dict[str, Any]:
    """The studies beyond the paper: Figure 1 with landmarks, sensing by plan or truth, the
    three kinds as the helper's fix blurs (docs/model.md §11–§12)."""
    from coordinator.evaluation import beyond, figure1

    started = time.perf_counter()
    print("beyond the paper: Figure 1 …", file=sys.stderr)
    fig1 = figure1.run(config.landmarks, runs=config.beyond_runs, seed=config.seed)
    print("beyond the paper: sensing by plan or by truth …", file=sys.stderr)
    gap = beyond.sensing_gap(config.beyond_maps, config.seed, config.beyond_runs)
    print("beyond the paper: three kinds of assistance …", file=sys.stderr)
    kinds = beyond.three_kinds(config.beyond_maps, config.seed, config.beyond_runs)
    return {
        "figure1": fig1,
        "sensing_gap": gap,
        "three_kinds": kinds,
        "seconds": time.perf_counter() - started,
    }


def _example1(config: Config) -> dict[str, Any]:
    """Supplementary Example 1: a map rewarding nearness to the waypoints."""
    from coordinator.voa.aecd import run_aecd
    from coordinator.voa.engine import compute_voa
    from robots.model.costmap import CostMap
    from robots.model.mapgen import example1_reward_map
    from robots.model.motion import MotionNoise, Plan, paper_candidates

    waypoints = [[15.0, 15.0], [40.0, 30.0], [55.0, 60.0], [80.0, 70.0]]
    cmap = CostMap(example1_reward_map(waypoints, config.seed))
    plan = Plan.from_waypoints(waypoints)
    steps = paper_candidates(plan.m)
    noise = MotionNoise.isotropic(config.sim_delta_sigma)
    result: dict[str, Any] = {
        "waypoints": waypoints,
        "steps": steps,
        "m": plan.m,
        "map_seed": config.seed,
    }
    runs_of = {"relocation": config.runs_relocation, "localization": config.runs_localization}
    for kind in KINDS:
        runs = runs_of[kind]
        result[kind] = {
            "voa": compute_voa(cmap, plan, noise, kind, steps).voa.tolist(),
            "aecd": _aecd_dict(
                run_aecd(cmap, plan, noise, kind, steps, runs=runs, seed=config.seed)
            ),
        }
    return result


# --- the report ---------------------------------------------------------------------------


def build_report(
    config: Config, results: list[dict[str, Any]], mismatch: dict[str, Any], example: dict[str, Any]
) -> dict[str, Any]:
    from coordinator.evaluation.statistics import agreement_share, cordiality, gap_table

    report: dict[str, Any] = {
        "maps": len(results),
        "runs": {"relocation": config.runs_relocation, "localization": config.runs_localization},
        "seed": config.seed,
        "sim_delta_sigma": config.sim_delta_sigma,
        "delta_sigmas": list(config.delta_sigmas),
        "cordiality": {},
        "cordiality_ci95": {},
        "gap_tables": {},
        "agreement": {},
        "paper_method": {},
        "scaling": {},
        "mismatch": mismatch,
        "example1": example,
        "paper": PAPER,
    }
    for kind in KINDS:
        aecd = np.array([r["aecd"][kind]["mean"] for r in results])
        stderr = np.array([r["aecd"][kind]["stderr"] for r in results])
        half = np.array([np.diff(r["aecd"][kind]["ci99"], axis=1)[:, 0] / 2 for r in results])
        report["cordiality"][kind] = {}
        report["cordiality_ci95"][kind] = {}
        report["gap_tables"][kind] = {}
        for ds in config.delta_sigmas:
            voa = np.array([r["voa"][kind][str(ds)] for r in results])
            shares = cordiality(voa, aecd)
            report["cordiality"][kind][str(ds)] = {k: s.value for k, s in shares.items()}
            report["cordiality_ci95"][kind][str(ds)] = {k: [s.lo, s.hi] for k, s in shares.items()}
            report["gap_tables"][kind][str(ds)] = gap_table(voa)
        sim = str(config.sim_delta_sigma)
        exact = np.array([r["voa"][kind][sim] for r in results])
        report["agreement"][kind] = agreement_share(exact, aecd, half)
        if kind == "localization":
            paper = np.array([r["voa_paper"][sim] for r in results])
            shares = cordiality(paper, aecd)
            report["paper_method"] = {
                "agreement": agreement_share(paper, aecd, half),
                "mean_abs_diff_from_exact": float(np.mean(np.abs(paper - exact))),
                "max_abs_diff_from_exact": float(np.max(np.abs(paper - exact))),
                "mean_abs_z": float(np.mean(np.abs(paper - aecd) / stderr)),
                "exact_mean_abs_z": float(np.mean(np.abs(exact - aecd) / stderr)),
                "cordiality": {k: s.value for k, s in shares.items()},
            }
        scaled = [r for r in results if kind in r["scaling"]]
        if scaled:
            report["scaling"][kind] = {}
            for n in config.scaling_runs:
                a = np.array([r["scaling"][kind][str(n)]["mean"] for r in scaled])
                v = np.array([r["voa"][kind][sim] for r in scaled])
                report["scaling"][kind][str(n)] = {
                    "maps": len(scaled),
                    **{k: s.value for k, s in cordiality(v, a).items()},
                }
    return report


def summary_line(report: dict[str, Any]) -> str:
    c = report["cordiality"]["relocation"][str(report["sim_delta_sigma"])]
    lc = report["cordiality"]["localization"][str(report["sim_delta_sigma"])]
    return (
        f"{report['maps']} maps in {report['wall_seconds']:.0f} s: relocation top-1/2/3 "
        f"{c['top1']:.0%}/{c['top2']:.0%}/{c['top3']:.0%} (paper 60/85/92%), within 20% "
        f"{c['top1_within_20pct']:.0%}; localization top-1/2/3 {lc['top1']:.0%}/{lc['top2']:.0%}/"
        f"{lc['top3']:.0%}; agreement reloc {report['agreement']['relocation']:.1%}, "
        f"loc {report['agreement']['localization']:.1%}; mismatch within 1 sd "
        f"{report['mismatch']['within_sd_share']:.1%} (paper 3999/4000)" + _figure1_summary(report)
    )


def _figure1_summary(report: dict[str, Any]) -> str:
    if "beyond" not in report:
        return ""
    decided = report["beyond"]["figure1"]["settings"]
    return (
        f"; Figure 1 localizes {decided['without_sensing']['decision']} without sensing, "
        f"{decided['with_sensing']['decision']} with it"
    )


def render_markdown(report: dict[str, Any], mismatch_md: str) -> str:
    lines = [
        "# Reproduction of the paper's evaluation",
        "",
        f"{report['maps']} random maps, runs per candidate {report['runs']}, simulator ΔΣ = "
        f"{report['sim_delta_sigma']}, seed {report['seed']}; wall time "
        f"{report['wall_seconds']:.0f} s on {report['machine']}.",
        "",
        "## Cordiality (share of maps whose best-AECD candidate is among the top-k VOA)",
        "",
        "| kind | ΔΣ | top-1 | top-2 | top-3 | top-1 within 20% |",
        "|---|---|---|---|---|---|",
    ]
    for kind in KINDS:
        for ds, row in report["cordiality"][kind].items():
            ci = report["cordiality_ci95"][kind][ds]
            cells = [
                f"{row[k]:.0%} [{ci[k][0]:.0%}, {ci[k][1]:.0%}]"
                for k in ("top1", "top2", "top3", "top1_within_20pct")
            ]
            lines.append(f"| {kind} | {ds} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "Paper (relocation, averaged over ΔΣ): 60% / 85% / 92%; within 20%: about 85%.",
        "Brackets: Wilson 95% intervals over maps.",
        "",
        "## Gaps between the best VOA candidates (supplementary Tables I and II)",
        "",
        "| kind | ΔΣ | (VOA₁−VOA₂)/(VOA₁−VOA_min) | (VOA₁−VOA₃)/(VOA₁−VOA_min) |",
        "|---|---|---|---|",
    ]
    for kind in KINDS:
        for ds, row in report["gap_tables"][kind].items():
            lines.append(
                f"| {kind} | {ds} | {row['voa1_voa2_pct']:.1f}% | {row['voa1_voa3_pct']:.1f}% |"
            )
    pm = report["paper_method"]
    lines += [
        "",
        "Paper: relocation 5.8–5.9% and 12.4–12.9%; localization 2.6–3.2% and 6.6–7.0%.",
        "",
        "## Agreement: VOA (ΔΣ = simulator's) inside the AECD 99% interval",
        "",
        f"relocation {report['agreement']['relocation']:.1%}, localization (exact) "
        f"{report['agreement']['localization']:.1%} of (map, candidate) pairs (99% expected).",
        "",
        "## The paper's localization recipe against the exact computation",
        "",
        f"inside the AECD 99% interval: {pm['agreement']:.1%} (exact: "
        f"{report['agreement']['localization']:.1%}); mean |paper − exact| "
        f"{pm['mean_abs_diff_from_exact']:.4f}, max {pm['max_abs_diff_from_exact']:.4f}; mean "
        f"|VOA − AECD|/stderr {pm['mean_abs_z']:.2f} (exact {pm['exact_mean_abs_z']:.2f}); "
        f"cordiality top-1 {pm['cordiality']['top1']:.0%}.",
        "",
        "## Model error or sampling error? Cordiality as the runs grow",
        "",
        "| kind | runs | maps | top-1 | top-2 | top-3 |",
        "|---|---|---|---|---|---|",
    ]
    for kind, rows in report["scaling"].items():
        for n, row in rows.items():
            lines.append(
                f"| {kind} | {n} | {row['maps']} | "
                f"{row['top1']:.0%} | {row['top2']:.0%} | {row['top3']:.0%} |"
            )
    lines += [
        "",
        "With paired runs AECD's noise falls as 1/√N; if top-1 keeps rising with N, the paper's",
        "figure was limited by sampling, not by the model.",
        "",
        "## Model mismatch: a differential-drive robot",
        "",
        mismatch_md,
        "",
    ]
    if "beyond" in report:
        from coordinator.evaluation import beyond, figure1

        b = report["beyond"]
        lines += figure1.markdown(b["figure1"])
        lines += beyond.markdown(b["sensing_gap"], b["three_kinds"])
        lines += [f"The studies beyond the paper took {b['seconds']:.0f} s of the wall time.", ""]
    return "\n".join(lines)
