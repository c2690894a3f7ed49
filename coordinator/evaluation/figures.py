"""PNG figures of ``voa reproduce``, in the style of the paper's: VOA and AECD (with its 99%
interval) against progress τ, cordiality bars per ΔΣ, and the Example-1 reward map."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # files only; no display on a server
import matplotlib.pyplot as plt
import numpy as np

KIND_LABEL = {"relocation": "Relocation", "localization": "Localization"}


def write_figures(
    out: Path, results: list[dict[str, Any]], report: dict[str, Any], example: dict[str, Any]
) -> list[Path]:
    paths = [
        _voa_vs_tau(out / f"voa_aecd_{kind}.png", results[:3], kind)
        for kind in ("relocation", "localization")
    ]
    paths.append(_cordiality(out / "cordiality.png", report))
    paths.append(_example1(out / "example1.png", example))
    if "beyond" in report:
        paths.append(_figure1(out / "figure1.png", report["beyond"]["figure1"]))
        paths.append(_three_kinds(out / "three_kinds.png", report["beyond"]["three_kinds"]))
    return paths


def _figure1(path: Path, fig1: dict[str, Any]) -> Path:
    """The paper's Figure 1 with numbers: both corridors, each robot's 1-sd belief circle at
    its waypoints, the landmark and its range, in both settings; the decision marked."""
    from matplotlib.patches import Circle

    from coordinator.evaluation.figure1 import load

    cmap, _, _ = load()
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.2), sharey=True)
    extent = (
        cmap.origin[0],
        cmap.origin[0] + cmap.values.shape[1] * cmap.resolution,
        cmap.origin[1],
        cmap.origin[1] + cmap.values.shape[0] * cmap.resolution,
    )
    colours = ("tab:blue", "tab:orange", "tab:green", "tab:red")
    for ax, (setting, row) in zip(axes, fig1["settings"].items(), strict=True):
        ax.imshow(cmap.values, origin="lower", extent=extent, cmap="Greys", vmin=0, vmax=1.5)
        for (rid, info), colour in zip(fig1["robots"].items(), colours, strict=False):
            w = np.array(info["waypoints"])
            sd = row["robots"][rid]["sd"]
            cum = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(w, axis=0), axis=1))]
            step_of = np.rint(cum / cum[-1] * (len(sd) - 1)).astype(int)  # w_i's plan step
            ax.plot(w[:, 0], w[:, 1], "-o", color=colour, ms=3, lw=1)
            for (x, y), k in zip(w, step_of, strict=True):
                ax.add_patch(Circle((x, y), sd[k], fill=False, ls="--", color=colour, lw=0.8))
            r = row["robots"][rid]
            label = f"{rid}: VOA {r['voa']:.3f}"
            if row["decision"] == rid:
                label += " (chosen)"
                x3, y3 = w[fig1["waypoint"]]
                ax.plot([x3], [y3], marker="*", ms=16, color=colour, mec="k")
            ax.plot([], [], color=colour, label=label)
        if setting == "with_sensing":
            for x, y in fig1["landmarks"]:
                ax.plot([x], [y], "^", color="gold", mec="k", ms=10)
                reach = fig1["sensing"]["range"] if fig1["sensing"] else 0.0
                ax.add_patch(Circle((x, y), reach, fill=False, color="goldenrod", lw=1))
        ax.set_title(f"{setting.replace('_', ' ')}: the helper localizes {row['decision']}")
        ax.set_xlim(extent[0], extent[1])
        ax.set_ylim(extent[2], extent[3])
        ax.set_aspect("equal")
        ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _three_kinds(path: Path, kinds: dict[str, Any]) -> Path:
    fig, ax = plt.subplots(figsize=(6, 3.5))
    names = list(kinds["mean_voa"])
    ax.bar(range(len(names)), [kinds["mean_voa"][n] for n in names], color="tab:gray")
    ax.set_xticks(range(len(names)), names, rotation=20, fontsize=8)
    ax.set_ylabel("mean VOA over (map, candidate)")
    ax.set_title("Three kinds of assistance as the helper's fix blurs (R_h = r·I)")
    ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _voa_vs_tau(path: Path, results: list[dict[str, Any]], kind: str) -> Path:
    fig, axes = plt.subplots(1, len(results), figsize=(5 * len(results), 3.8), squeeze=False)
    for ax, r in zip(axes[0], results, strict=True):
        tau = np.array(r["steps"]) / r["m"]
        a = r["aecd"][kind]
        mean, ci = np.array(a["mean"]), np.array(a["ci99"])
        ax.errorbar(
            tau,
            mean,
            yerr=[mean - ci[:, 0], ci[:, 1] - mean],
            fmt="o",
            color="k",
            ms=3,
            capsize=2,
            label=f"AECD ± 99% CI ({a['runs']} runs)",
        )
        for ds, voa in r["voa"][kind].items():
            ax.plot(tau, voa, "-", lw=1.2, label=f"VOA, ΔΣ={ds}")
        ax.set_title(f"{KIND_LABEL[kind]}, map {r['map']}")
        ax.set_xlabel("τ (progress)")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("cost reduction")
    axes[0][-1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _cordiality(path: Path, report: dict[str, Any]) -> Path:
    kinds = list(report["cordiality"])
    fig, axes = plt.subplots(1, len(kinds), figsize=(6 * len(kinds), 3.8), squeeze=False)
    for ax, kind in zip(axes[0], kinds, strict=True):
        rows = report["cordiality"][kind]
        x = np.arange(len(rows))
        for j, key in enumerate(("top1", "top2", "top3")):
            ax.bar(x + (j - 1) * 0.27, [rows[ds][key] for ds in rows], 0.27, label=key)
        if kind == "relocation":
            for level in (0.60, 0.85, 0.92):
                ax.axhline(level, color="grey", ls=":", lw=1)
        ax.set_xticks(x, [f"ΔΣ={ds}" for ds in rows])
        ax.set_ylim(0, 1)
        ax.set_title(f"{KIND_LABEL[kind]}: best-AECD waypoint among top-k VOA")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _example1(path: Path, example: dict[str, Any]) -> Path:
    from robots.model.mapgen import example1_reward_map

    values = example1_reward_map(example["waypoints"], example["map_seed"])
    w = np.array(example["waypoints"])
    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 4))
    scale = float(np.abs(values).max())
    im = left.imshow(values, origin="lower", cmap="RdBu_r", vmin=-scale, vmax=scale)
    left.plot(w[:, 0], w[:, 1], "k.-")
    left.set_title("Example 1: reward near the waypoints, risk elsewhere")
    fig.colorbar(im, ax=left, fraction=0.046)
    tau = np.array(example["steps"]) / example["m"]
    for kind, marker in (("relocation", "o"), ("localization", "s")):
        a = example[kind]["aecd"]
        ci = np.array(a["ci99"])
        right.fill_between(tau, ci[:, 0], ci[:, 1], alpha=0.25)
        right.plot(tau, example[kind]["voa"], marker + "-", ms=3, label=f"VOA {kind}")
    right.set_xlabel("τ (progress)")
    right.set_title("VOA and AECD 99% band")
    right.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
