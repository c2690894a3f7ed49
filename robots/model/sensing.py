"""Landmark sensing and position fixes (docs/model.md §11–§12), shared by the VOA engine, the
Monte Carlo and the simulated robots so that all three apply one definition.

A map may carry point landmarks. A robot whose *planned* point ``p_k`` lies within its
sensing range of a landmark gets one position fix at step ``k``, ``z = x_k + v`` with
``v ~ N(0, R)``, and updates its belief by the Kalman rule. It then steers from its updated
estimate, so its deviation from the plan at the next step has the updated covariance plus
that step's noise. Because the steps that get a fix are fixed by the plan, the whole
covariance sequence stays deterministic — which is what keeps VOA an exact expectation.

Pure: numpy arrays in, numpy arrays out. Lengths in the map's unit, variances in its square.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import numpy as np
import yaml
from numpy.typing import ArrayLike, NDArray
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from robots.model.costmap import CostMap
from robots.model.motion import FloatArray, ModelError, Plan, check_psd

#: A 2×2 matrix whose determinant is below this share of its squared trace is treated as
#: singular when it is inverted (a fix that says nothing along some axis).
SINGULAR_RTOL = 1e-14


class LandmarkError(ModelError):
    """A landmarks file or sensing model that cannot be used; the message names the problem."""


@dataclass(frozen=True)
class Sensing:
    """What a robot senses: landmarks within ``range`` give a fix with covariance ``cov``."""

    range: float
    cov: FloatArray

    def __post_init__(self) -> None:
        if not (np.isfinite(self.range) and self.range >= 0):
            raise LandmarkError(f"sensing range must be a finite number ≥ 0, got {self.range!r}")
        object.__setattr__(self, "range", float(self.range))
        object.__setattr__(self, "cov", check_psd(self.cov, "sensing covariance R"))

    @classmethod
    def of(cls, range_: float, cov: ArrayLike) -> Sensing:
        """From ``range`` and ``cov`` as a 2×2 matrix or its entries ``[xx, xy, yy]``."""
        return cls(float(range_), as_cov(cov, "sensing covariance R"))


@dataclass(frozen=True)
class Landmarks:
    """Point landmarks (n, 2) in the map's frame and the fleet's default sensing."""

    points: FloatArray
    sensing: Sensing | None = None

    def __post_init__(self) -> None:
        p = np.asarray(self.points, dtype=np.float64).reshape(-1, 2)
        if not np.all(np.isfinite(p)):
            raise LandmarkError("landmark positions must be finite numbers")
        object.__setattr__(self, "points", p)


def as_cov(value: ArrayLike, name: str) -> FloatArray:
    """A covariance from a 2×2 matrix or from its three entries ``[xx, xy, yy]``."""
    a = np.asarray(value, dtype=np.float64)
    if a.shape == (3,):
        a = np.array([[a[0], a[1]], [a[1], a[2]]])
    try:
        return check_psd(a, name)
    except ModelError as exc:
        raise LandmarkError(str(exc)) from None


@dataclass(frozen=True)
class Fixes:
    """Which steps ``k = 0…m`` of one plan get a landmark fix, and its covariance ``R``."""

    steps: NDArray[np.bool_]
    cov: FloatArray

    def any_after(self, step: int) -> bool:
        """Is there a fix at some step ``k > step``?"""
        return bool(self.steps[step + 1 :].any())

    @property
    def indices(self) -> list[int]:
        return [int(k) for k in np.flatnonzero(self.steps)]


def plan_fixes(plan: Plan, landmarks: Landmarks | None, sensing: Sensing | None) -> Fixes | None:
    """The fixes a plan gets: step ``k ≥ 1`` is fixed when ``p_k`` is within ``sensing.range``
    of a landmark (several landmarks in range still give one fix). ``None`` when no step is,
    so that a plan without fixes takes exactly the computations it took without landmarks.

    "Within" is ``(p_k − l)·(p_k − l) ≤ range²`` as numpy evaluates it, pair by pair. The
    steps are found without the (steps × landmarks) array of every distance (1.6 GB for 1000
    steps and 100 000 landmarks): the landmarks near the plan's bounding box go into a k-d
    tree, each planned point's nearest one settles it unless that distance is within a
    relative ``_FIX_BAND`` of the range, and those few points are decided by the exact
    test over the landmarks the tree finds just beyond the range."""
    if landmarks is None or sensing is None or len(landmarks.points) == 0 or sensing.range == 0:
        return None  # range 0 senses nothing, even a landmark on a planned point
    points, r = plan.points, sensing.range
    reach = r * (1.0 + _FIX_BAND)
    lo, hi = points.min(axis=0) - reach, points.max(axis=0) + reach
    marks = landmarks.points
    marks = marks[((marks >= lo) & (marks <= hi)).all(axis=1)]
    if len(marks) == 0:
        return None
    from scipy.spatial import cKDTree

    tree = cKDTree(marks, balanced_tree=False, compact_nodes=False)
    nearest, _ = tree.query(points, k=1, distance_upper_bound=reach)
    steps = nearest < r * (1.0 - _FIX_BAND)
    close = np.flatnonzero(~steps & (nearest <= reach))  # too close to call: exactly
    for k, found in zip(close, tree.query_ball_point(points[close], reach), strict=True):
        d2 = ((points[k] - marks[np.asarray(found, dtype=np.intp)]) ** 2).sum(axis=1)
        steps[k] = bool((d2 <= r**2).any())
    steps[0] = False  # the start is known; no fix there
    if not steps.any():
        return None
    return Fixes(steps, sensing.cov)


#: A planned point whose nearest landmark (by the k-d tree's arithmetic) is within this share
#: of the sensing range of it is decided by the exact test of :func:`plan_fixes`; far wider
#: than the rounding that can tell the two computations apart (a few ulps of the distance).
_FIX_BAND = 1e-9


def pinv2(a: FloatArray) -> FloatArray:
    """Moore–Penrose inverse of symmetric PSD 2×2 matrices (..., 2, 2), in closed form."""
    a = np.asarray(a, dtype=np.float64)
    det = a[..., 0, 0] * a[..., 1, 1] - a[..., 0, 1] * a[..., 1, 0]
    tr = a[..., 0, 0] + a[..., 1, 1]
    full = det > SINGULAR_RTOL * tr**2
    adj = np.empty_like(a)
    adj[..., 0, 0], adj[..., 1, 1] = a[..., 1, 1], a[..., 0, 0]
    adj[..., 0, 1], adj[..., 1, 0] = -a[..., 0, 1], -a[..., 1, 0]
    safe_det = np.where(full, det, 1.0)[..., None, None]
    # Rank one: a = t·v vᵀ with t = trace, so a⁺ = v vᵀ / t = a / t².
    safe_tr2 = np.where(tr > 0, tr**2, 1.0)[..., None, None]
    rank1 = np.where((tr > 0)[..., None, None], a / safe_tr2, 0.0)
    return np.where(full[..., None, None], adj / safe_det, rank1)


def kalman_gain(prior: FloatArray, r: FloatArray) -> FloatArray:
    """``K = P (P + R)⁺`` for priors (..., 2, 2) and fix covariance R (..., 2, 2)."""
    return np.asarray(prior @ pinv2(prior + r), dtype=np.float64)


def updated(prior: FloatArray, r: FloatArray, gain: FloatArray | None = None) -> FloatArray:
    """The covariance after a fix, in Joseph form ``(I−K)P(I−K)ᵀ + K R Kᵀ`` (PSD by
    construction; equal to ``(I−K)P`` for the optimal gain), symmetrised."""
    k = kalman_gain(prior, r) if gain is None else gain
    ik = np.eye(2) - k
    out = ik @ prior @ np.swapaxes(ik, -1, -2) + k @ r @ np.swapaxes(k, -1, -2)
    return np.asarray(0.5 * (out + np.swapaxes(out, -1, -2)), dtype=np.float64)


def predict(
    q: FloatArray, fixes: Fixes | None, start: int, start_cov: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Deviation covariances from a belief ``start_cov`` at step ``start`` (§11):
    ``D_k`` (before step k's fix: the covariance of ``x_k − p_k``, the one step k's cost
    sees) and ``P_k`` (after it: the robot's belief), for k = 0…m, zero before ``start``.

    ``D_k = P_{k−1} + Q_k``; ``P_k`` is ``D_k`` updated by the fix at a fixed step, else
    ``D_k``. ``q`` is ``step_covariances`` (m+1, 2, 2). Without fixes both are the §3 sums
    ``Σ_c + Σ_{j=c+1..k} Q_j``, computed as ``motion.belief_covariances`` does."""
    pre = np.zeros_like(q)
    cum = np.cumsum(q, axis=0)
    if fixes is None or not fixes.any_after(start):
        pre[start:] = start_cov + (cum[start:] - cum[start])
        return pre, pre.copy()
    post = np.zeros_like(q)
    pre[start] = post[start] = start_cov
    for k in range(start + 1, len(q)):
        pre[k] = post[k - 1] + q[k]
        post[k] = updated(pre[k], fixes.cov) if fixes.steps[k] else pre[k]
    return pre, post


def predict_from_many(
    q: FloatArray, fixes: Fixes, starts: NDArray[np.int64], start_covs: FloatArray
) -> FloatArray:
    """``D_k`` (as :func:`predict`) for many starts at once: (L, m+1, 2, 2), row ``i``
    started at step ``starts[i]`` from ``start_covs[i]`` and zero before it."""
    n, m1 = len(starts), len(q)
    pre = np.zeros((n, m1, 2, 2))
    if n == 0:
        return pre
    post = np.zeros((n, 2, 2))
    r = np.broadcast_to(fixes.cov, (n, 2, 2))
    for k in range(int(starts.min()), m1):
        at = starts == k
        post[at] = start_covs[at]
        live = starts < k
        if not live.any():
            continue
        d = post + q[k]
        pre[live, k] = d[live]
        post = np.where(live[:, None, None], updated(d, r) if fixes.steps[k] else d, post)
    return pre


# --- the landmarks file ----------------------------------------------------------------------


class _LandmarkSpec(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    x: Annotated[float, Field(allow_inf_nan=False)]
    y: Annotated[float, Field(allow_inf_nan=False)]


class SensingSpec(BaseModel):
    """``{range, cov: [xx, xy, yy]}`` as a file or a scenario holds it."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    range: Annotated[float, Field(ge=0, allow_inf_nan=False)]
    cov: Annotated[
        list[Annotated[float, Field(allow_inf_nan=False)]], Field(min_length=3, max_length=3)
    ]

    @field_validator("cov")
    @classmethod
    def _psd(cls, v: list[float]) -> list[float]:
        as_cov(v, "sensing cov")
        return v

    def model(self) -> Sensing:
        return Sensing.of(self.range, self.cov)


class LandmarksFile(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    landmarks: Annotated[list[_LandmarkSpec], Field(max_length=100_000)]
    sensing: SensingSpec | None = None


def load_landmarks(path: str | Path, cmap: CostMap | None = None) -> Landmarks:
    """Read a landmarks file (YAML or JSON)::

        landmarks: [{x: 12.0, y: 30.5}, …]      # in the map file's frame
        sensing: {range: 3.0, cov: [0.01, 0.0, 0.01]}   # the fleet's; optional

    With ``cmap``, positions and ``R`` are turned into a rotated map's own frame (as a
    scenario's waypoints are); errors name the file and the field."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
        doc = json.loads(text) if p.suffix.lower() == ".json" else yaml.safe_load(text)
        spec = LandmarksFile.model_validate(doc)
    except (OSError, ValueError, yaml.YAMLError) as exc:
        first = exc.errors()[0] if isinstance(exc, ValidationError) else None
        detail = f"{'.'.join(map(str, first['loc']))}: {first['msg']}" if first else str(exc)
        raise LandmarkError(f"{p}: {detail}") from None
    points = np.array([[lm.x, lm.y] for lm in spec.landmarks], dtype=np.float64).reshape(-1, 2)
    sensing = spec.sensing.model() if spec.sensing else None
    if cmap is not None and cmap.yaw != 0.0:
        points = np.asarray(cmap.to_map_frame(points), dtype=np.float64).reshape(-1, 2)
        if sensing is not None:
            sensing = Sensing(sensing.range, cmap.cov_to_map_frame(sensing.cov))
    return Landmarks(points, sensing)
