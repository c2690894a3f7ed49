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
    return paths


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
