"""Statistics of the paper's evaluation (spec voa-model.md §9), as pure functions over the
per-map results of ``voa reproduce``.

Arrays are indexed (map, candidate).  VOA and AECD of one map are compared candidate by
candidate; "rank" means position in descending VOA order (1 = the best VOA).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.stats import norm

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Share:
    """A proportion over maps with its Wilson 95% interval."""

    value: float
    lo: float
    hi: float
    n: int

    def to_dict(self) -> dict[str, object]:
        return {"value": self.value, "ci95": [self.lo, self.hi], "n": self.n}


def wilson(successes: int, n: int, confidence: float = 0.95) -> Share:
    if n == 0:
        return Share(float("nan"), float("nan"), float("nan"), 0)
    z = float(norm.ppf(0.5 + confidence / 2))
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return Share(p, max(0.0, centre - half), min(1.0, centre + half), n)


def rank_of_best_aecd(voa: FloatArray, aecd: FloatArray) -> NDArray[np.int64]:
    """Per map: the VOA rank (1-based) of the candidate with the largest AECD."""
    best = np.argmax(aecd, axis=1)
    order = np.argsort(-voa, axis=1, kind="stable")
    return np.argmax(order == best[:, None], axis=1) + 1


def cordiality(voa: FloatArray, aecd: FloatArray) -> dict[str, Share]:
    """Share of maps whose argmax-AECD candidate is among the top-1/2/3 VOA candidates, and
    the "within 20%" variant: AECD at the top-VOA candidate is within 20% of the best AECD
    (for a negative best AECD, within 20% of its magnitude below it)."""
    n = len(voa)
    ranks = rank_of_best_aecd(voa, aecd)
    chosen = aecd[np.arange(n), np.argmax(voa, axis=1)]
    best = aecd.max(axis=1)
    within = chosen >= best - 0.2 * np.abs(best)
    return {
        "top1": wilson(int((ranks <= 1).sum()), n),
        "top2": wilson(int((ranks <= 2).sum()), n),
        "top3": wilson(int((ranks <= 3).sum()), n),
        "top1_within_20pct": wilson(int(within.sum()), n),
    }


def gap_table(voa: FloatArray) -> dict[str, float]:
    """Supplementary Tables I/II: mean of (VOA₁ − VOA₂)/(VOA₁ − VOA_min) and
    (VOA₁ − VOA₃)/(VOA₁ − VOA_min) in percent, VOA sorted in descending order."""
    s = -np.sort(-voa, axis=1)
    spread = s[:, 0] - s[:, -1]
    ok = spread > 0
    return {
        "voa1_voa2_pct": float(100 * np.mean((s[ok, 0] - s[ok, 1]) / spread[ok])),
        "voa1_voa3_pct": float(100 * np.mean((s[ok, 0] - s[ok, 2]) / spread[ok])),
    }


def agreement_share(voa: FloatArray, aecd: FloatArray, half_width: FloatArray) -> float:
    """Share of (map, candidate) pairs whose VOA lies inside the AECD interval."""
    return float(np.mean(np.abs(voa - aecd) <= half_width))
