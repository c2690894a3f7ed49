"""Generators for the paper's maps and paths (spec voa-model.md §9), building floor plans,
and random waypoint paths inside a map's free space. Pure: no I/O.

Every generator returns a plain ``(ny, nx)`` float64 array indexed ``[iy, ix]``; wrap it in
:class:`robots.model.costmap.CostMap` (resolution 1 m, origin (0, 0) as in the paper; a floor
plan at its own ``resolution``, 0.05 m by default).
Randomness comes from ``rng_or_seed``: an int seed or a ``numpy.random.Generator``
(which is advanced, so successive calls on one Generator give different maps).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.ndimage import distance_transform_edt, gaussian_filter
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components, dijkstra

from robots.model.costmap import CostMap, FloatArray, MapError

Seed = int | np.random.Generator
Point = tuple[float, float]


def _shape2(shape: tuple[int, int]) -> tuple[int, int]:
    ny, nx = (int(n) for n in shape)
    if ny <= 0 or nx <= 0:
        raise ValueError(f"map shape must be two positive sizes, got {shape!r}")
    return ny, nx


def paper_impulses(
    rng_or_seed: Seed, shape: tuple[int, int] = (100, 100), impulses: int = 25
) -> FloatArray:
    """The unblurred map: ``impulses`` unit impulses at uniformly random cells, (ny, nx).

    Cells drawn twice hold 2, and so on, so ``result.sum() == impulses``.
    """
    ny, nx = _shape2(shape)
    if impulses < 1:
        raise ValueError(f"need at least one impulse, got {impulses}")
    rng = np.random.default_rng(rng_or_seed)
    cells = rng.integers(0, ny * nx, size=impulses)
    counts = np.bincount(cells, minlength=ny * nx).astype(np.float64)
    return counts.reshape(ny, nx)


def paper_random_map(
    rng_or_seed: Seed,
    shape: tuple[int, int] = (100, 100),
    impulses: int = 25,
    sigma: float = 6**0.5,
) -> FloatArray:
    """The paper's random risk map, (ny, nx), values in [0, 1] with maximum exactly 1.

    ``paper_impulses`` blurred by a Gaussian of ``sigma`` cells truncated at 4σ (zero
    padding outside the grid, so risk fades towards the edges), then divided by its maximum.
    For the same seed it equals the blur of ``paper_impulses(seed, shape, impulses)``.
    """
    if not sigma > 0:
        raise ValueError(f"sigma must be positive, got {sigma}")
    blurred = gaussian_filter(
        paper_impulses(rng_or_seed, shape, impulses), sigma=sigma, mode="constant", truncate=4.0
    )
    # The blur of a non-negative, non-zero field has a positive peak; x / x is exactly 1.0.
    return np.asarray(blurred / blurred.max(), dtype=np.float64)


def paper_path(rng_or_seed: Seed) -> tuple[Point, Point]:
    """Start and goal (m) of the paper's straight path: (10a, 10b) → (10c, 10d),
    with a, b drawn uniformly from {1, 2} and c, d from {6, 7}."""
    rng = np.random.default_rng(rng_or_seed)
    a, b = rng.integers(1, 3, size=2)
    c, d = rng.integers(6, 8, size=2)
    return (10.0 * a, 10.0 * b), (10.0 * c, 10.0 * d)


def distance_to_polyline(points: ArrayLike, waypoints: ArrayLike) -> FloatArray:
    """Euclidean distance from each of ``points`` (..., 2) to the polyline ``waypoints``
    (N, 2), N ≥ 1 (one waypoint is a single point); result has shape (...)."""
    w = np.asarray(waypoints, dtype=np.float64)
    if w.ndim != 2 or w.shape[0] < 1 or w.shape[1] != 2:
        raise ValueError(f"waypoints must have shape (N, 2) with N >= 1, got {w.shape}")
    p = np.asarray(points, dtype=np.float64)
    flat = p.reshape(-1, 1, 2)
    a, b = (w[:-1], w[1:]) if len(w) > 1 else (w, w)
    ab = b - a
    length2 = np.einsum("sk,sk->s", ab, ab)
    # Zero-length segments (repeated waypoints) reduce to their start point.
    safe = np.where(length2 > 0, length2, 1.0)
    t = np.clip(np.einsum("psk,sk->ps", flat - a, ab) / safe, 0.0, 1.0)
    nearest = a + t[..., None] * ab
    dist = np.linalg.norm(flat - nearest, axis=-1).min(axis=1)
    return dist.reshape(p.shape[:-1])


def example1_reward_map(
    waypoints: ArrayLike,
    rng_or_seed: Seed,
    shape: tuple[int, int] = (100, 100),
    reward: float = 2.0,
    width: float = 3.0,
) -> FloatArray:
    """Supplementary Example 1: random risk plus a reward (negative values) along the path.

    ``M[iy, ix] = risk[iy, ix] - reward * exp(-d² / (2 width²))`` where ``risk`` is
    ``paper_random_map(rng_or_seed, shape)`` and ``d`` (cells = m) is the distance from the
    cell centre ``(ix + 0.5, iy + 0.5)`` to the polyline through ``waypoints`` (N, 2) in
    map coordinates (resolution 1, origin (0, 0)). The distance form rewards the whole path
    evenly, endpoints included. A cell the path crosses has d ≤ √2/2, so with the defaults
    its value is ≤ 1 - 2·exp(-1/36) ≈ -0.95; cells more than ~4·``width`` away keep
    essentially the plain risk (≥ 0). Shape (ny, nx).
    """
    if not reward >= 0:
        raise ValueError(f"reward must be non-negative, got {reward}")
    if not width > 0:
        raise ValueError(f"width must be positive, got {width}")
    ny, nx = _shape2(shape)
    risk = paper_random_map(rng_or_seed, (ny, nx))
    iy, ix = np.mgrid[0:ny, 0:nx]
    centres = np.stack([ix + 0.5, iy + 0.5], axis=-1)
    d = distance_to_polyline(centres, waypoints)
    return risk - reward * np.exp(-(d**2) / (2.0 * width**2))


# --- floor plans -----------------------------------------------------------------------------

#: Cell values of a floor plan: free floor, walls, and unknown space outside the building
#: (the value a ROS map's unknown cells read as, ``mapfiles.load_map``'s ``unknown_cost``).
FLOOR_FREE, FLOOR_WALL, FLOOR_UNKNOWN = 0.0, 1.0, 0.5
FLOORPLAN_RESOLUTION = 0.05
#: Sizes in metres: wall thickness, doorway width, the smallest room side, corridor width.
_WALL_M, _DOOR_M, _ROOM_MIN_M, _CORRIDOR_M = 0.15, 0.9, 2.2, 1.6
#: A region whose long side reaches this gets a corridor along it rather than a plain wall.
_CORRIDOR_FROM_M = 9.0


@dataclass(frozen=True)
class _Box:
    """Cells ``[x0, x1) × [y0, y1)`` of a room's floor (walls excluded)."""

    x0: int
    y0: int
    x1: int
    y1: int
    corridor: bool = False


def floorplan_map(
    rng_or_seed: Seed,
    size_m: tuple[float, float] = (20.0, 20.0),
    resolution: float = FLOORPLAN_RESOLUTION,
) -> FloatArray:
    """A building floor plan of ``size_m = (W, H)`` metres at ``resolution`` m/cell, (ny, nx)
    with ``nx = round(W / resolution)``, ``ny = round(H / resolution)``.

    Values: ``FLOOR_FREE`` (0) on floors and in doorways, ``FLOOR_WALL`` (1) on walls
    (0.15 m thick), ``FLOOR_UNKNOWN`` (0.5) outside the building, a margin of 0.4–1.2 m on
    each side. The building is cut recursively into rooms (sides ≥ 2.2 m); a region whose
    long side is ≥ 9 m is cut by a 1.6 m corridor instead of a wall. Rooms are joined by
    0.9 m doorways along a random spanning tree of the rooms that share enough wall (so all
    floor is one connected space, 4-connected through the doorways), every room beside a
    corridor gets a door into it, and a few extra doors make loops. Deterministic per seed.
    Raises ValueError for a size below 4 m or above 200 m, or a resolution that does not
    fit a doorway and a wall in a few cells (> 0.15 m).
    """
    width_m, height_m = (float(v) for v in size_m)
    if not (4.0 <= width_m <= 200.0 and 4.0 <= height_m <= 200.0):
        raise ValueError(f"floor plan size must be 4..200 m each way, got {width_m}x{height_m}")
    if not 0.0 < resolution <= _WALL_M:
        raise ValueError(f"floor plan resolution must be in (0, {_WALL_M}] m, got {resolution}")
    rng = np.random.default_rng(rng_or_seed)
    nx, ny = round(width_m / resolution), round(height_m / resolution)

    def cells(metres: float) -> int:
        return max(1, round(metres / resolution))

    wall, door = cells(_WALL_M), cells(_DOOR_M)
    grid = np.full((ny, nx), FLOOR_UNKNOWN)
    margins = [cells(float(rng.uniform(0.4, 1.2))) for _ in range(4)]
    bx0, by0, bx1, by1 = margins[0], margins[1], nx - margins[2], ny - margins[3]
    grid[by0:by1, bx0:bx1] = FLOOR_WALL
    shape = _Layout(rng, wall, cells(_ROOM_MIN_M), cells(_CORRIDOR_M), cells(_CORRIDOR_FROM_M))
    rooms = shape.split(_Box(bx0 + wall, by0 + wall, bx1 - wall, by1 - wall), corridors=2)
    for room in rooms:
        grid[room.y0 : room.y1, room.x0 : room.x1] = FLOOR_FREE
    for y0, y1, x0, x1 in _doors(rng, rooms, wall, door):
        grid[y0:y1, x0:x1] = FLOOR_FREE
    return grid


class _Layout:
    """The recursive cut of a building into rooms and corridors (cells)."""

    def __init__(
        self, rng: np.random.Generator, wall: int, room_min: int, corridor: int, corridor_from: int
    ) -> None:
        self.rng, self.wall, self.room_min = rng, wall, room_min
        self.corridor, self.corridor_from = corridor, corridor_from

    def split(self, box: _Box, corridors: int) -> list[_Box]:
        w, h = box.x1 - box.x0, box.y1 - box.y0
        vertical = w > h if w != h else bool(self.rng.integers(2))  # cut across the long side
        long, short = (w, h) if vertical else (h, w)
        if corridors > 0 and long >= self.corridor_from:
            # A corridor along the long side, off-centre, with rooms on both sides of it.
            need = 2 * self.room_min + 2 * self.wall + self.corridor
            if short >= need:
                lo = self.room_min
                hi = short - self.room_min - 2 * self.wall - self.corridor
                at = int(self.rng.integers(lo + (hi - lo) // 4, hi - (hi - lo) // 4 + 1))
                return self._corridor(box, not vertical, at, corridors - 1)
        if long < 2 * self.room_min + self.wall:
            return [box]
        # Big regions always split; smaller ones stop with a chance that grows as they shrink.
        area_m_ish = (w * h) / (self.room_min * self.room_min)
        if area_m_ish < 4.0 and self.rng.random() < 0.5:
            return [box]
        at = int(self.rng.integers(self.room_min, long - self.room_min - self.wall + 1))
        first, second = self._cut(box, vertical, at, self.wall)
        return self.split(first, corridors) + self.split(second, corridors)

    def _cut(self, box: _Box, vertical: bool, at: int, gap: int) -> tuple[_Box, _Box]:
        """The two sides of a cut ``gap`` cells wide, ``at`` cells from the low edge;
        ``vertical``: the cut is a vertical line (x = const)."""
        if vertical:
            s = box.x0 + at
            return _Box(box.x0, box.y0, s, box.y1), _Box(s + gap, box.y0, box.x1, box.y1)
        s = box.y0 + at
        return _Box(box.x0, box.y0, box.x1, s), _Box(box.x0, s + gap, box.x1, box.y1)

    def _corridor(self, box: _Box, vertical: bool, at: int, corridors: int) -> list[_Box]:
        first, rest = self._cut(box, vertical, at, self.wall)
        w = self.corridor
        if vertical:
            hall = _Box(rest.x0, rest.y0, rest.x0 + w, rest.y1, corridor=True)
            second = _Box(rest.x0 + w + self.wall, rest.y0, rest.x1, rest.y1)
        else:
            hall = _Box(rest.x0, rest.y0, rest.x1, rest.y0 + w, corridor=True)
            second = _Box(rest.x0, rest.y0 + w + self.wall, rest.x1, rest.y1)
        return [*self.split(first, corridors), hall, *self.split(second, corridors)]


def _doors(
    rng: np.random.Generator, rooms: list[_Box], wall: int, door: int
) -> list[tuple[int, int, int, int]]:
    """Doorways ``(y0, y1, x0, x1)`` through the walls between rooms: a random spanning tree
    of the rooms that share at least a doorway plus a wall's width of wall (then the door
    opens into both floors, clear of the walls meeting it), every room beside a corridor,
    and about one extra door per five rooms."""
    pairs: list[tuple[int, int, tuple[int, int, int, int]]] = []
    for i, a in enumerate(rooms):
        for j, b in enumerate(rooms):
            if j <= i:
                continue
            opening = _opening(a, b, wall, door, rng) or _opening(b, a, wall, door, rng)
            if opening is not None:
                pairs.append((i, j, opening))
    parent = list(range(len(rooms)))

    def root(k: int) -> int:
        while parent[k] != k:
            parent[k] = parent[parent[k]]
            k = parent[k]
        return k

    chosen: list[tuple[int, int, int, int]] = []
    spare: list[tuple[int, int, int, int]] = []
    for index in rng.permutation(len(pairs)):
        i, j, opening = pairs[int(index)]
        ri, rj = root(i), root(j)
        if ri != rj:
            parent[ri] = rj
            chosen.append(opening)
        elif rooms[i].corridor or rooms[j].corridor:
            chosen.append(opening)
        else:
            spare.append(opening)
    if len({root(k) for k in range(len(rooms))}) != 1:
        # Cuts always leave a full-length wall between the two sides, so this means a cut
        # left no pair of rooms a doorway's width of shared wall; say so rather than hide it.
        raise ValueError("floor plan: some rooms share no wall wide enough for a door")
    extra = len(rooms) // 5
    return chosen + spare[:extra]


def _opening(
    a: _Box, b: _Box, wall: int, door: int, rng: np.random.Generator
) -> tuple[int, int, int, int] | None:
    """The doorway through the wall with ``a`` below or left of ``b``, if they share one."""
    if a.x1 + wall == b.x0:  # a left of b: a vertical wall
        lo, hi = max(a.y0, b.y0), min(a.y1, b.y1)
        if hi - lo >= door + 2 * wall:
            y = int(rng.integers(lo + wall, hi - wall - door + 1))
            return y, y + door, a.x1, b.x0
    if a.y1 + wall == b.y0:  # a below b: a horizontal wall
        lo, hi = max(a.x0, b.x0), min(a.x1, b.x1)
        if hi - lo >= door + 2 * wall:
            x = int(rng.integers(lo + wall, hi - wall - door + 1))
            return a.y1, b.y0, x, x + door
    return None


# --- paths inside free space -------------------------------------------------------------------


@dataclass(frozen=True)
class FreeSpace:
    """The cells of a map a robot may drive through, and the 8-connected graph over them.

    ``safe[iy, ix]``: the cell and its 8 neighbours have cost ≤ ``free_max`` and its centre
    is at least ``clearance_m`` from the centre of any other cell (or the grid's edge).
    Build it once per map with :meth:`of` and draw any number of paths from it.
    """

    cmap: CostMap
    safe: NDArray[np.bool_]
    graph: csr_matrix
    nodes: NDArray[np.intp]  # flat cell index of each graph node
    component: NDArray[np.intp]  # connected component of each graph node
    largest: int  # the component with the most nodes

    @classmethod
    def of(cls, cmap: CostMap, clearance_m: float = 0.3, free_max: float = 0.25) -> FreeSpace:
        """Free space of ``cmap``: cells of cost ≤ ``free_max`` (a floor plan's floor, a
        map_server map's free cells; the bar map_saver uses to save a cell as free), shrunk
        by ``clearance_m`` metres. Raises MapError when nothing is left."""
        if not clearance_m >= 0:
            raise MapError(f"clearance must be non-negative, got {clearance_m}")
        free = cmap.values <= free_max
        # Distance (cells) from each free cell's centre to the nearest non-free one, the grid's
        # outside counting as non-free; ≥ 1.5 puts all 8 neighbours in free space too.
        dist = distance_transform_edt(np.pad(free, 1, constant_values=False))[1:-1, 1:-1]
        safe = dist >= max(clearance_m / cmap.resolution, 1.5)
        if not safe.any():
            raise MapError(
                f"no free space for a path (cost <= {free_max}, clearance {clearance_m} m)"
            )
        ny, nx = safe.shape
        index = np.full(safe.shape, -1, dtype=np.intp)
        nodes = np.flatnonzero(safe)
        index.flat[nodes] = np.arange(nodes.size)
        rows: list[NDArray[np.intp]] = []
        cols: list[NDArray[np.intp]] = []
        weights: list[FloatArray] = []
        r = cmap.resolution
        for dy, dx in ((0, 1), (1, 0), (1, 1), (1, -1)):
            # Cell (y, x) and its neighbour (y + dy, x + dx), for every pair on the grid.
            x0, x1 = max(0, -dx), nx - max(0, dx)
            src = index[0 : ny - dy, x0:x1]
            dst = index[dy:ny, x0 + dx : x1 + dx]
            ok = (src >= 0) & (dst >= 0)
            if dx and dy:
                # No corner cutting: a diagonal step needs both cells it passes between.
                ok &= (index[0 : ny - dy, x0 + dx : x1 + dx] >= 0) & (index[dy:ny, x0:x1] >= 0)
            rows.append(src[ok])
            cols.append(dst[ok])
            weights.append(np.full(int(ok.sum()), r * float(np.hypot(dx, dy))))
        row, col, w = np.concatenate(rows), np.concatenate(cols), np.concatenate(weights)
        graph = csr_matrix(
            (np.concatenate([w, w]), (np.concatenate([row, col]), np.concatenate([col, row]))),
            shape=(nodes.size, nodes.size),
        )
        _, component = connected_components(graph, directed=False)
        largest = int(np.bincount(component).argmax())
        return cls(cmap, safe, graph, nodes, component.astype(np.intp), largest)

    def centres(self, nodes: NDArray[np.intp]) -> FloatArray:
        """Map-frame centres (m) of graph ``nodes``, (n, 2)."""
        nx = self.safe.shape[1]
        iy, ix = np.divmod(self.nodes[nodes], nx)
        r, (ox, oy) = self.cmap.resolution, self.cmap.origin
        return np.stack([ox + (ix + 0.5) * r, oy + (iy + 0.5) * r], axis=-1)

    def clear(self, a: FloatArray, b: FloatArray) -> bool:
        """Whether the segment ``a → b`` (m) stays in safe cells, checked every r/8: every
        point of it is then within r/16 of a safe cell, so inside that cell's free
        neighbourhood."""
        r = self.cmap.resolution
        n = max(2, int(np.ceil(np.hypot(*(b - a)) / (r / 8))) + 1)
        points = a + np.linspace(0.0, 1.0, n)[:, None] * (b - a)
        ix = np.floor((points[:, 0] - self.cmap.origin[0]) / r).astype(np.intp)
        iy = np.floor((points[:, 1] - self.cmap.origin[1]) / r).astype(np.intp)
        ny, nx = self.safe.shape
        inside = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
        return bool(inside.all() and self.safe[iy, ix].all())

    def path(self, rng: np.random.Generator, length_m: float) -> FloatArray:
        """Waypoints (N, 2), map frame, metres, of a path ``length_m`` long: from a random
        cell of the largest connected free region, shortest routes (through doorways) to
        random goals in it, one after another, pulled straight where the segment stays in
        free space, cut at exactly ``length_m``."""
        if not length_m > 0:
            raise MapError(f"path length must be positive, got {length_m}")
        members = np.flatnonzero(self.component == self.largest)
        if members.size < 2:
            raise MapError("free space is a single cell: no room for a path")
        current = int(members[rng.integers(members.size)])
        points = [self.centres(np.array([current]))[0]]
        total = 0.0
        while total < length_m:
            _, pred = dijkstra(self.graph, indices=current, return_predecessors=True)
            goal = current
            while goal == current:
                goal = int(members[rng.integers(members.size)])
            route = [goal]
            while route[-1] != current:
                route.append(int(pred[route[-1]]))
            leg = self._pulled(self.centres(np.array(route[::-1])))
            for p in leg[1:]:
                step = float(np.hypot(*(p - points[-1])))
                if total + step >= length_m:
                    points.append(points[-1] + (p - points[-1]) * ((length_m - total) / step))
                    total = length_m
                    break
                points.append(p)
                total += step
            current = goal
        return np.array(points, dtype=np.float64)

    def _pulled(self, route: FloatArray) -> FloatArray:
        """The route's corners only: from each kept point, the farthest later route point
        still in straight sight."""
        kept = [0]
        while kept[-1] < len(route) - 1:
            anchor, best = kept[-1], kept[-1] + 1
            for j in range(best + 1, len(route)):
                if self.clear(route[anchor], route[j]):
                    best = j
                else:
                    break
            kept.append(best)
        return route[kept]


def free_space_path(
    cmap: CostMap,
    rng: np.random.Generator,
    length_m: float,
    *,
    clearance_m: float = 0.3,
    free_max: float = 0.25,
) -> FloatArray:
    """A random waypoint path (N, 2), metres in the map's frame, ``length_m`` long, whose
    every segment stays in free cells (cost ≤ ``free_max``) at least ``clearance_m`` from
    anything else (see :class:`FreeSpace`; build that once to draw many paths on one map).
    Deterministic given ``rng``'s state; raises MapError when the map has no free space."""
    return FreeSpace.of(cmap, clearance_m, free_max).path(rng, length_m)


def figure1_map() -> FloatArray:
    """The cost map of the paper's Figure 1 as a scenario (``example:figure1``, 100 × 60
    cells of 1 m): free floor (0) and two obstacles of cost 1 beside two straight corridors,
    robot 1's 3 m above its path ``y = 30`` and robot 2's 4 m above its path ``y = 10``, both
    over ``x ∈ [58, 80)``; robot 1's is the one that carries a landmark on its lower border
    (robots/sim/scenarios/figure1_landmarks.yaml)."""
    grid = np.zeros((60, 100))
    grid[33:40, 58:80] = 1.0
    grid[14:20, 58:80] = 1.0
    return grid
