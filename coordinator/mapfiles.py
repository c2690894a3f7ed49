"""Reading and writing cost-map files (spec voa-model.md §1).

Formats, chosen by extension:

``.npy``
    One 2-D numeric array, stored as ``values[iy, ix]``.
``.csv``
    Comma-separated numbers, one grid row per line. **Line order is iy order: the first
    data line is iy = 0, the lowest row of the map** (the same order as ``values`` and as
    ``.npy``), so a CSV read top to bottom shows the map upside down. Blank lines are
    ignored; anything else that is not a number (a header, an empty field, text) is an
    error naming its line and column.
``.yaml`` / ``.yml``
    A ROS ``map_server`` map: YAML metadata plus a PGM or PNG image (see ``_read_ros``
    for the pixel-to-cost mapping and ``_write_ros`` for the reverse).

``paper:SEED``
    Not a file: the paper's random map for that seed (``mapgen.paper_random_map``), so every
    command and process that takes a map takes a generated one the same way.

npy and csv carry no metadata: their resolution is 1 m and origin (0, 0) unless the
caller passes ``resolution`` / ``origin``, which also override a ROS map's own values.
Every failure is a :class:`MapError` whose message starts with the file's path.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import yaml
from PIL import Image, UnidentifiedImageError

from coordinator.costmap import CostMap, FloatArray, MapError

PathLike = str | os.PathLike[str]

_ROS_EXTS = (".yaml", ".yml")
_SUPPORTED = ".npy, .csv, .yaml, .yml"
_ROS_REQUIRED = ("image", "resolution", "origin", "negate", "occupied_thresh", "free_thresh")
_ROS_MODES = ("trinary", "scale", "raw")

# The pixel values and thresholds ROS map_saver writes: 205 reads back as
# p = 50/255 = 0.19608, just above free_thresh 0.196, hence unknown.
_PIX_FREE, _PIX_OCCUPIED, _PIX_UNKNOWN = 254, 0, 205
_SAVE_FREE_THRESH, _SAVE_OCCUPIED_THRESH = 0.196, 0.65
# Saving quantises costs like map_saver quantises occupancy (free <= 25 %, occupied >= 65 %).
_SAVE_FREE_MAX, _SAVE_OCCUPIED_MIN = 0.25, 0.65


def load_map(
    path: PathLike,
    *,
    resolution: float | None = None,
    origin: tuple[float, float] | None = None,
    outside_cost: float = 0.0,
    unknown_cost: float = 0.5,
) -> CostMap:
    """Read a cost map from ``path`` (.npy, .csv, .yaml/.yml by extension), or generate
    the paper's map for ``paper:SEED``.

    ``resolution`` (m/cell) and ``origin`` (m, world position of the lower-left corner of
    cell (0, 0)) override the file's metadata; ``unknown_cost`` is the cost of unknown
    cells of a ROS map. Raises :class:`MapError` naming the file and the problem.
    """
    spec = str(path)
    if spec.startswith("paper:"):
        from coordinator.mapgen import paper_random_map

        try:
            seed = int(spec.split(":", 1)[1])
        except ValueError:
            raise MapError(f"map paper:SEED needs an integer seed, got {spec!r}") from None
        return CostMap(
            paper_random_map(seed),
            resolution=1.0 if resolution is None else resolution,
            origin=(0.0, 0.0) if origin is None else origin,
            outside_cost=outside_cost,
        )
    p = Path(path)
    ext = p.suffix.lower()
    if ext not in (".npy", ".csv", *_ROS_EXTS):
        raise MapError(f"{p}: unknown map file extension {p.suffix!r} (supported: {_SUPPORTED})")
    if not p.is_file():
        raise MapError(f"{p}: map file not found")
    file_res: float = 1.0
    file_origin: tuple[float, float] = (0.0, 0.0)
    if ext == ".npy":
        values = _read_npy(p)
    elif ext == ".csv":
        values = _read_csv(p)
    else:
        values, file_res, file_origin = _read_ros(p, unknown_cost)
    try:
        return CostMap(
            values=values,
            resolution=file_res if resolution is None else resolution,
            origin=file_origin if origin is None else origin,
            outside_cost=outside_cost,
        )
    except MapError as exc:
        raise MapError(f"{p}: {exc}") from exc


def save_map(cmap: CostMap, path: PathLike) -> None:
    """Write ``cmap`` to ``path`` (.npy, .csv, .yaml/.yml by extension).

    npy/csv store the values only (resolution, origin and outside cost are not kept). A ROS
    map writes the YAML plus ``<stem>.pgm`` beside it; it needs values in [0, 1] and is lossy
    (see ``_write_ros``). Raises :class:`MapError` naming the file and the problem.
    """
    p = Path(path)
    ext = p.suffix.lower()
    try:
        if ext == ".npy":
            # Through a file object: np.save(path) would append ".npy" to odd suffixes like ".NPY".
            with p.open("wb") as fh:
                np.save(fh, cmap.values, allow_pickle=False)
        elif ext == ".csv":
            # %.17g round-trips every float64 exactly.
            np.savetxt(p, cmap.values, fmt="%.17g", delimiter=",")
        elif ext in _ROS_EXTS:
            _write_ros(cmap, p)
        else:
            raise MapError(
                f"{p}: unknown map file extension {p.suffix!r} (supported: {_SUPPORTED})"
            )
    except OSError as exc:
        raise MapError(f"{p}: cannot write map file: {exc}") from exc


def _read_npy(p: Path) -> np.ndarray:
    try:
        arr = np.load(p, allow_pickle=False)
    except (OSError, ValueError, EOFError) as exc:
        raise MapError(f"{p}: cannot read .npy file: {exc}") from exc
    if not isinstance(arr, np.ndarray):  # an .npz archive renamed to .npy
        raise MapError(f"{p}: not a single .npy array (an .npz archive?)")
    return arr


def _read_csv(p: Path) -> FloatArray:
    try:
        text = p.read_text(encoding="utf-8-sig")  # -sig: spreadsheets often prepend a BOM
    except (OSError, UnicodeDecodeError) as exc:
        raise MapError(f"{p}: cannot read CSV file: {exc}") from exc
    rows: list[list[float]] = []
    first_line = 0
    for lineno, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        row: list[float] = []
        for col, token in enumerate(line.split(","), start=1):
            try:
                value = float(token)
            except ValueError:
                raise MapError(
                    f"{p}: line {lineno}, column {col}: not a number: {token.strip()!r}"
                ) from None
            # float() accepts "nan"/"inf"; reject them here where the position is still known.
            if not math.isfinite(value):
                raise MapError(f"{p}: line {lineno}, column {col}: non-finite value (NaN/inf)")
            row.append(value)
        if rows and len(row) != len(rows[0]):
            raise MapError(
                f"{p}: line {lineno} has {len(row)} values, line {first_line} has {len(rows[0])}"
            )
        if not rows:
            first_line = lineno
        rows.append(row)
    if not rows:
        raise MapError(f"{p}: CSV map is empty (no data lines)")
    return np.array(rows, dtype=np.float64)


def _ros_number(p: Path, key: str, value: object) -> float:
    # PyYAML reads "5e-2" (no dot) as a string, while ROS's yaml-cpp reads it as a number.
    if isinstance(value, str):
        try:
            value = float(value)
        except ValueError:
            pass
    # bool is an int subclass; "resolution: true" is a typo, not 1.0.
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise MapError(f"{p}: {key} must be a number, got {value!r}")
    if not math.isfinite(value):
        raise MapError(f"{p}: {key} must be finite, got {value!r}")
    return float(value)


def _read_ros(p: Path, unknown_cost: float) -> tuple[FloatArray, float, tuple[float, float]]:
    """Read a map_server YAML + image as (values[iy, ix], resolution, (ox, oy)).

    Follows map_server: a pixel's colour is the mean of its colour channels (0..255),
    ``p = (255 - colour) / 255`` (``colour / 255`` if ``negate``), and the image's top
    row is the map's highest row (flipped so ``values[0]`` is the bottom). Costs:

    - ``trinary`` (default): ``p > occupied_thresh`` → 1.0, ``p < free_thresh`` → 0.0,
      otherwise ``unknown_cost``. Alpha is ignored.
    - ``scale``: as trinary above and below the thresholds; between them the cost is ``p``
      itself, or ``unknown_cost`` for a fully transparent pixel (alpha 0).
      (map_server rescales the band to 1..99; a cost map wants the plain probability.)
    - ``raw``: the colour value itself (0..255, after ``negate`` as map_server does).
    """
    try:
        meta = yaml.safe_load(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
        raise MapError(f"{p}: cannot read map YAML: {exc}") from exc
    if not isinstance(meta, dict):
        raise MapError(f"{p}: map YAML must be a mapping of keys, got {type(meta).__name__}")
    for key in _ROS_REQUIRED:
        if key not in meta:
            raise MapError(f"{p}: map YAML is missing required key {key!r}")

    resolution = _ros_number(p, "resolution", meta["resolution"])
    origin = meta["origin"]
    if not isinstance(origin, list) or len(origin) != 3:
        raise MapError(f"{p}: origin must be a list [x, y, yaw], got {origin!r}")
    ox, oy, yaw = (_ros_number(p, "origin", v) for v in origin)
    if yaw != 0.0:
        # A rotated grid breaks the axis-aligned cell geometry of spec §1.
        raise MapError(f"{p}: origin yaw must be 0 (rotated maps are not supported), got {yaw}")
    occ_th = _ros_number(p, "occupied_thresh", meta["occupied_thresh"])
    free_th = _ros_number(p, "free_thresh", meta["free_thresh"])
    if not 0.0 <= free_th < occ_th <= 1.0:
        raise MapError(
            f"{p}: bad thresholds: need 0 <= free_thresh < occupied_thresh <= 1, "
            f"got free_thresh={free_th}, occupied_thresh={occ_th}"
        )
    negate = meta["negate"]
    if negate not in (0, 1):  # also admits True/False
        raise MapError(f"{p}: negate must be 0 or 1, got {negate!r}")
    mode = meta.get("mode", "trinary")
    if mode not in _ROS_MODES:
        raise MapError(f"{p}: mode must be one of {', '.join(_ROS_MODES)}, got {mode!r}")
    image_name = meta["image"]
    if not isinstance(image_name, str) or not image_name:
        raise MapError(f"{p}: image must be a file name, got {image_name!r}")

    colour, alpha = _read_image(p, p.parent / image_name)
    if negate:
        colour = 255.0 - colour
    if mode == "raw":
        cost = colour
    else:
        prob = (255.0 - colour) / 255.0
        middle = np.full_like(prob, unknown_cost)
        if mode == "scale":
            middle = np.where(alpha == 0, unknown_cost, prob)
        cost = np.where(prob > occ_th, 1.0, np.where(prob < free_th, 0.0, middle))
    return np.flipud(cost), resolution, (ox, oy)


def _read_image(yaml_path: Path, img_path: Path) -> tuple[FloatArray, FloatArray]:
    """Colour (mean of colour channels) and alpha (255 if none) of an 8-bit image, (h, w)."""
    if not img_path.is_file():
        raise MapError(f"{yaml_path}: image file not found: {img_path}")
    try:
        with Image.open(img_path) as opened:
            img: Image.Image = opened
            img.load()
            if img.mode == "1":
                img = img.convert("L")
            elif img.mode in ("P", "PA"):
                img = img.convert("RGBA")
            if img.mode not in ("L", "LA", "RGB", "RGBA"):
                # 16-bit / float images: map_server reads 8-bit greyscale or colour only.
                raise MapError(
                    f"{yaml_path}: image {img_path} has unsupported mode {img.mode!r} "
                    "(need 8-bit greyscale or colour)"
                )
            bands = img.getbands()
            pixels = np.asarray(img, dtype=np.float64)
    except (OSError, UnidentifiedImageError, Image.DecompressionBombError) as exc:
        raise MapError(f"{yaml_path}: cannot read image {img_path}: {exc}") from exc
    if pixels.ndim == 2:
        return pixels, np.full_like(pixels, 255.0)
    if bands[-1] == "A":
        return pixels[..., :-1].mean(axis=-1), pixels[..., -1]
    return pixels.mean(axis=-1), np.full(pixels.shape[:2], 255.0)


def _write_ros(cmap: CostMap, p: Path) -> None:
    """Write ``p`` (YAML) and ``<stem>.pgm`` in trinary form, as ROS map_saver would.

    Cost ≤ 0.25 → free (pixel 254), cost ≥ 0.65 → occupied (pixel 0), else unknown
    (pixel 205), with ``free_thresh`` 0.196 and ``occupied_thresh`` 0.65 in the YAML, so
    0.0 / 1.0 / ``unknown_cost`` read back exactly and other costs are quantised. The
    outside cost is not stored. Values outside [0, 1] are refused.
    """
    values = cmap.values
    lo, hi = float(values.min()), float(values.max())
    if lo < 0.0 or hi > 1.0:
        raise MapError(f"{p}: ROS maps need costs in [0, 1], got range [{lo}, {hi}]")
    pixels = np.full(values.shape, _PIX_UNKNOWN, dtype=np.uint8)
    pixels[values <= _SAVE_FREE_MAX] = _PIX_FREE
    pixels[values >= _SAVE_OCCUPIED_MIN] = _PIX_OCCUPIED
    image_path = p.with_suffix(".pgm")
    # Image row 0 is the top of the map.
    Image.fromarray(np.ascontiguousarray(np.flipud(pixels))).save(image_path)
    meta = {
        "image": image_path.name,
        "resolution": cmap.resolution,
        "origin": [cmap.origin[0], cmap.origin[1], 0.0],
        "negate": 0,
        "occupied_thresh": _SAVE_OCCUPIED_THRESH,
        "free_thresh": _SAVE_FREE_THRESH,
        "mode": "trinary",
    }
    p.write_text(yaml.safe_dump(meta, sort_keys=False), encoding="utf-8")
