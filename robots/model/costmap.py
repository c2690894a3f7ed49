"""The cost map: a grid of finite values over the plane (spec voa-model.md §1).

Pure data and point lookup; reading and writing map files lives in ``mapfiles.py``,
generating the paper's maps in ``mapgen.py``.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


class MapError(ValueError):
    """A cost map that cannot be used, with the reason in the message."""


@dataclass(frozen=True)
class CostMap:
    """Grid ``values[iy, ix]`` (row-major, x fastest), ``resolution`` metres per cell,
    ``origin`` = world position of the lower-left corner of cell (0, 0), and the constant
    ``outside_cost`` charged anywhere off the grid.

    ``yaw`` (rad, counter-clockwise) is how far this map's own frame is turned from the
    frame its file was drawn in (a ROS map's origin yaw; 0 for every other map). Spec §1
    needs cells aligned with the axes, so a rotated map is used in its own frame: every
    coordinate it takes or gives (``origin``, the edges, ``lookup``, and the paths and
    beliefs used with it) is in that frame, ``p_map = R(-yaw) · p_file``.
    :meth:`to_map_frame` / :meth:`from_map_frame` turn points, and :meth:`cov_to_map_frame`
    covariances, between the two at the edges where file-frame coordinates come in (a
    command-line path, a scenario's waypoints); a rigid motion leaves every VOA unchanged.
    """

    values: FloatArray
    resolution: float = 1.0
    origin: tuple[float, float] = (0.0, 0.0)
    outside_cost: float = 0.0
    version: str = field(default="", compare=False)
    yaw: float = 0.0

    def __post_init__(self) -> None:
        values = np.asarray(self.values)
        if values.ndim != 2:
            raise MapError(f"cost map must be 2-D, got {values.ndim}-D with shape {values.shape}")
        if values.size == 0:
            raise MapError("cost map is empty")
        if not np.issubdtype(values.dtype, np.number) or np.iscomplexobj(values):
            raise MapError(f"cost map values must be real numbers, got dtype {values.dtype}")
        values = values.astype(np.float64)
        bad = ~np.isfinite(values)
        if bad.any():
            iy, ix = np.argwhere(bad)[0]
            raise MapError(
                f"cost map has {int(bad.sum())} non-finite value(s) (NaN/inf), "
                f"first at cell ix={ix}, iy={iy}"
            )
        resolution = float(self.resolution)
        if not np.isfinite(resolution) or resolution <= 0:
            raise MapError(f"resolution must be a positive finite number, got {self.resolution!r}")
        ox, oy = (float(v) for v in self.origin)
        if not (np.isfinite(ox) and np.isfinite(oy)):
            raise MapError(f"origin must be finite, got {self.origin!r}")
        outside = float(self.outside_cost)
        if not np.isfinite(outside):
            raise MapError(f"outside cost must be finite, got {self.outside_cost!r}")
        yaw = float(self.yaw)
        if not np.isfinite(yaw):
            raise MapError(f"yaw must be finite, got {self.yaw!r}")
        values.setflags(write=False)
        # One ring of outside cells lets lookup clip indices instead of masking.
        bordered = np.pad(values, 1, constant_values=outside)
        bordered.setflags(write=False)
        object.__setattr__(self, "_bordered", bordered)
        object.__setattr__(self, "values", values)
        object.__setattr__(self, "resolution", resolution)
        object.__setattr__(self, "origin", (ox, oy))
        object.__setattr__(self, "outside_cost", outside)
        object.__setattr__(self, "yaw", yaw)
        if not self.version:
            digest = hashlib.sha256(values.tobytes())
            digest.update(np.array([resolution, ox, oy, outside]).tobytes())
            if yaw != 0.0:  # unrotated maps keep the versions they always had
                digest.update(np.array([yaw]).tobytes())
            digest.update(str(values.shape).encode())
            object.__setattr__(self, "version", digest.hexdigest()[:16])

    @property
    def shape(self) -> tuple[int, int]:
        ny, nx = self.values.shape
        return ny, nx

    def x_edges(self) -> FloatArray:
        """World x of the nx + 1 cell edges."""
        return self.origin[0] + self.resolution * np.arange(self.shape[1] + 1, dtype=np.float64)

    def y_edges(self) -> FloatArray:
        """World y of the ny + 1 cell edges."""
        return self.origin[1] + self.resolution * np.arange(self.shape[0] + 1, dtype=np.float64)

    def _rotation(self, angle: float) -> FloatArray:
        c, s = np.cos(angle), np.sin(angle)
        return np.array([[c, -s], [s, c]])

    def to_map_frame(self, points: ArrayLike) -> FloatArray:
        """Points (..., 2) in the file's frame (m) → this map's own frame: ``R(-yaw) · p``.
        The identity when ``yaw == 0``."""
        p = np.asarray(points, dtype=np.float64)
        return p if self.yaw == 0.0 else p @ self._rotation(-self.yaw).T

    def from_map_frame(self, points: ArrayLike) -> FloatArray:
        """Points (..., 2) in this map's frame (m) → the file's frame: ``R(yaw) · p``."""
        p = np.asarray(points, dtype=np.float64)
        return p if self.yaw == 0.0 else p @ self._rotation(self.yaw).T

    def cov_to_map_frame(self, cov: ArrayLike) -> FloatArray:
        """Covariances (..., 2, 2) in the file's frame (m²) → this map's: ``R Σ Rᵀ``,
        ``R = R(-yaw)``."""
        c = np.asarray(cov, dtype=np.float64)
        if self.yaw == 0.0:
            return c
        rot = self._rotation(-self.yaw)
        return np.asarray(rot @ c @ rot.T, dtype=np.float64)

    def lookup(self, points: ArrayLike) -> FloatArray:
        """``M(x)`` for points (..., 2): the value of the containing cell, or the outside cost."""
        p = np.asarray(points, dtype=np.float64)
        ny, nx = self.shape
        fx = np.floor((p[..., 0] - self.origin[0]) / self.resolution)
        fy = np.floor((p[..., 1] - self.origin[1]) / self.resolution)
        ix = np.clip(fx, -1, nx).astype(np.intp) + 1
        iy = np.clip(fy, -1, ny).astype(np.intp) + 1
        return self._bordered[iy, ix]  # type: ignore[attr-defined]
