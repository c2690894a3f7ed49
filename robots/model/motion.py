"""The motion model (spec voa-model.md §2–3), shared by the live robot simulator, the VOA
engine and the Monte Carlo validator so that all three agree on one definition.

A planned path is discretised into ``m`` equal steps; each step adds the planned displacement
plus Gaussian noise ``ε ~ N(0, Q_dir)``, where ``Q_dir`` is the per-step covariance for the
direction the step drives (fixed in the world frame, or given along/cross-track and rotated
with the heading).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

#: Relative tolerance when deciding that a matrix is symmetric / PSD.
PSD_TOLERANCE = 1e-12


class ModelError(ValueError):
    """A path, noise model or belief that the motion model cannot use."""


def check_psd(matrix: ArrayLike, name: str) -> FloatArray:
    """Return ``matrix`` as a finite symmetric positive semi-definite 2×2 array, or raise."""
    a = np.asarray(matrix, dtype=np.float64)
    if a.shape != (2, 2):
        raise ModelError(f"{name} must be a 2×2 matrix, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ModelError(f"{name} has non-finite entries: {a.tolist()}")
    scale = max(float(np.abs(a).max()), 1e-300)
    if abs(a[0, 1] - a[1, 0]) > PSD_TOLERANCE * scale:
        raise ModelError(f"{name} must be symmetric, got {a.tolist()}")
    a = 0.5 * (a + a.T)
    eig = np.linalg.eigvalsh(a)
    if eig[0] < -PSD_TOLERANCE * scale:
        raise ModelError(f"{name} must be positive semi-definite, got eigenvalues {eig.tolist()}")
    return a


def _rotation(direction: FloatArray) -> FloatArray:
    """Rotation matrices (..., 2, 2) taking the x axis to unit ``direction`` (..., 2)."""
    c, s = direction[..., 0], direction[..., 1]
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


@dataclass(frozen=True)
class MotionNoise:
    """Per-step noise covariance ``q``: in the world frame, or in the path frame
    (``q[0,0]`` along-track, ``q[1,1]`` cross-track) rotated to each step's heading."""

    q: FloatArray
    frame: Literal["world", "path"] = "world"

    def __post_init__(self) -> None:
        if self.frame not in ("world", "path"):
            raise ModelError(f"noise frame must be 'world' or 'path', got {self.frame!r}")
        object.__setattr__(self, "q", check_psd(self.q, "motion noise Q"))

    @classmethod
    def isotropic(cls, delta_sigma: float) -> MotionNoise:
        """The paper's ``Q = ΔΣ·I₂`` (ΔΣ in m² per step)."""
        d = float(delta_sigma)
        if not np.isfinite(d) or d < 0:
            raise ModelError(f"ΔΣ must be a non-negative finite number, got {delta_sigma!r}")
        return cls(d * np.eye(2))

    @classmethod
    def world(cls, qxx: float, qxy: float, qyy: float) -> MotionNoise:
        return cls(np.array([[qxx, qxy], [qxy, qyy]], dtype=np.float64))

    @classmethod
    def path_frame(cls, along: float, cross: float) -> MotionNoise:
        return cls(np.diag([along, cross]).astype(np.float64), frame="path")

    @property
    def is_isotropic(self) -> bool:
        return bool(self.q[0, 1] == 0.0 and self.q[0, 0] == self.q[1, 1])

    def cov(self, direction: ArrayLike) -> FloatArray:
        """``Q_dir`` (..., 2, 2) for unit step directions (..., 2)."""
        d = np.asarray(direction, dtype=np.float64)
        if self.frame == "world" or self.is_isotropic:
            return np.broadcast_to(self.q, (*d.shape[:-1], 2, 2)).copy()
        r = _rotation(d)
        return r @ self.q @ np.swapaxes(r, -1, -2)

    def factor(self, direction: ArrayLike) -> FloatArray:
        """``F`` (..., 2, 2) with ``F Fᵀ = Q_dir``, so ``ε = F z`` for standard normal ``z``."""
        w, v = np.linalg.eigh(self.q)
        root = v * np.sqrt(np.clip(w, 0.0, None))
        d = np.asarray(direction, dtype=np.float64)
        if self.frame == "world" or self.is_isotropic:
            return np.broadcast_to(root, (*d.shape[:-1], 2, 2)).copy()
        return _rotation(d) @ root


@dataclass(frozen=True)
class Plan:
    """A planned polyline cut into ``m`` steps: ``points[k] = p_k`` at arc length ``k·L/m``."""

    waypoints: FloatArray
    step_length: float
    points: FloatArray
    length: float

    @classmethod
    def from_waypoints(cls, waypoints: ArrayLike, step_length: float = 1.0) -> Plan:
        w = np.asarray(waypoints, dtype=np.float64)
        if w.ndim != 2 or w.shape[1] != 2:
            raise ModelError(f"waypoints must be a list of (x, y) pairs, got shape {w.shape}")
        if not np.all(np.isfinite(w)):
            raise ModelError("waypoints must be finite numbers")
        s = float(step_length)
        if not np.isfinite(s) or s <= 0:
            raise ModelError(f"step length must be a positive number, got {step_length!r}")
        seg = np.linalg.norm(np.diff(w, axis=0), axis=1) if len(w) > 1 else np.zeros(0)
        length = float(seg.sum())
        if len(w) < 2 or length <= 0:
            raise ModelError("a path needs at least two distinct waypoints")
        m = max(1, round(length / s))
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        arc = np.linspace(0.0, length, m + 1)
        points = np.stack([np.interp(arc, cum, w[:, 0]), np.interp(arc, cum, w[:, 1])], axis=1)
        points[0], points[-1] = w[0], w[-1]
        return cls(w, s, points, length)

    @property
    def m(self) -> int:
        return len(self.points) - 1

    def tau(self, steps: ArrayLike) -> FloatArray:
        return np.asarray(steps, dtype=np.float64) / self.m

    def displacements(self) -> FloatArray:
        """Planned step displacements ``p_k − p_{k-1}`` for k = 1…m, shape (m, 2)."""
        return np.diff(self.points, axis=0)

    def step_directions(self) -> FloatArray:
        """Unit headings of the m steps (the direction each step drives)."""
        d = self.displacements()
        n = np.linalg.norm(d, axis=1, keepdims=True)
        return np.divide(d, n, out=np.tile([1.0, 0.0], (len(d), 1)), where=n > 0)


def step_covariances(plan: Plan, noise: MotionNoise) -> FloatArray:
    """``Q_k`` for k = 1…m as an array (m + 1, 2, 2) with a zero entry at k = 0."""
    q = np.zeros((plan.m + 1, 2, 2))
    q[1:] = noise.cov(plan.step_directions())
    return q


def belief_covariances(
    plan: Plan, noise: MotionNoise, start_step: int = 0, start_cov: ArrayLike | None = None
) -> FloatArray:
    """``Σ_k = Σ_c + Σ_{j=c+1..k} Q_j`` for k = 0…m (entries before c are zero), §3."""
    c = check_step(plan, start_step, "start step", lo=0, hi=plan.m)
    s0 = np.zeros((2, 2)) if start_cov is None else check_psd(start_cov, "start covariance Σ_c")
    q = step_covariances(plan, noise)
    cum = np.cumsum(q, axis=0)
    out = np.zeros_like(cum)
    out[c:] = s0 + (cum[c:] - cum[c])
    return out


def check_step(plan: Plan, step: int, name: str, lo: int, hi: int) -> int:
    if isinstance(step, bool) or int(step) != step:
        raise ModelError(f"{name} must be an integer, got {step!r}")
    k = int(step)
    if not lo <= k <= hi:
        raise ModelError(f"{name} {k} is out of range {lo}…{hi} for a path of m = {plan.m} steps")
    return k


def paper_candidates(m: int) -> list[int]:
    """Up to 15 distinct candidate steps ``0 < l < m`` for a plan of ``m`` steps, spread over
    the plan like the paper's (§9).

    The paper's own steps ``l_i = (i+3)·round(m/22)``, i = 0…14, wherever they are all
    interior (``round(m/22) ≥ 1`` and ``17·round(m/22) < m``: m = 18…32 and every m ≥ 35),
    so the paper's reproduction is unchanged. Elsewhere (m ≤ 17, m = 33, 34) the same
    fractions of the plan, ``l_i = ⌊(i+3)·m/22 + ½⌋`` clipped to ``1 … m-1``, with repeats
    dropped. That gives 15 steps for every m ≥ 18, fewer below, l = 1 alone for m = 2, and
    none for m = 1.
    (``round`` is Python's, half to even, as in the paper's formula.)
    """
    stride = round(m / 22)
    if stride >= 1 and 17 * stride < m:
        return [(i + 3) * stride for i in range(15)]
    spread = [min(max(math.floor((i + 3) * m / 22 + 0.5), 1), m - 1) for i in range(15)]
    return list(dict.fromkeys(s for s in spread if 0 < s < m))


def resolve_candidates(plan: Plan, spec: str | Sequence[int], start_step: int = 0) -> list[int]:
    """Candidate steps from ``"paper"``, ``"all"`` or explicit steps; each must satisfy
    ``start_step < l < m``."""
    if isinstance(spec, str):
        if spec == "paper":
            steps = paper_candidates(plan.m)
        elif spec == "all":
            steps = list(range(start_step + 1, plan.m))
        else:
            raise ModelError(f"unknown candidate set {spec!r} (use paper, all or a list of steps)")
    else:
        steps = [check_step(plan, s, "candidate step", lo=-(10**9), hi=10**9) for s in spec]
    if not steps:
        raise ModelError(f"no candidate steps strictly between {start_step} and m = {plan.m}")
    bad = [s for s in steps if not start_step < s < plan.m]
    if bad:
        raise ModelError(
            f"candidate step(s) {bad} out of range: need {start_step} < l < m = {plan.m}"
        )
    return steps
