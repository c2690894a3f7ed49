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
``floorplan:SEED[:WxH]``
    Not a file: a building floor plan ``W`` × ``H`` metres (default 20x20) at 0.05 m/cell
    (``mapgen.floorplan_map``): floor 0, walls 1, unknown space outside 0.5.
``example:NAME``
    A map file shipped inside the package (``robots/model/maps/NAME.*``, package data), found
    through ``importlib.resources``, so it names the same map from any directory and from an
    installed wheel: ``example:paper_map_seed0`` (the paper's map for seed 0, as ``paper:0``),
    ``example:floorplan_7`` (``floorplan:7`` saved as a ROS map). :func:`example_names`
    lists them.

npy and csv carry no metadata: their resolution is 1 m and origin (0, 0) unless the
caller passes ``resolution`` / ``origin``, which also override a ROS map's own values.
Every failure is a :class:`MapError` whose message starts with the file's path.
"""

from __future__ import annotations

import math
import os
from importlib import resources
from pathlib import Path

import numpy as np
import yaml
from PIL import Image, UnidentifiedImageError

from robots.model.costmap import CostMap, FloatArray, MapError

PathLike = str | os.PathLike[str]

_ROS_EXTS = (".yaml", ".yml")
_SUPPORTED = ".npy, .csv, .yaml, .yml"
_ROS_REQUIRED = ("image", "resolution", "origin", "negate", "occupied_thresh", "free_thresh")
_ROS_MODES = ("trinary", "scale", "raw")
_GENERATED = ("paper:", "floorplan:")
_EXAMPLE = "example:"
# The extensions a bundled map's file may have, in the order a name is looked up (a ROS map's
# image is not a map of its own).
_EXAMPLE_EXTS = (".yaml", ".yml", ".npy", ".csv")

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
    """Read a cost map from ``path`` (.npy, .csv, .yaml/.yml by extension) or from the
    bundled map ``example:NAME``, or generate the paper's map for ``paper:SEED`` or a floor
    plan for ``floorplan:SEED[:WxH]``.

    ``resolution`` (m/cell) and ``origin`` (m, world position of the lower-left corner of
    cell (0, 0), in the file's frame like a ROS map's origin) override the file's metadata;
    ``unknown_cost`` is the cost of unknown cells of a ROS map. A ROS map whose origin has a
    yaw comes back in its own frame (see :class:`CostMap`, ``yaw``). Raises
    :class:`MapError` naming the file and the problem.
    """
    spec = str(path)
    if spec.startswith(_EXAMPLE):
        path = example_path(spec.removeprefix(_EXAMPLE))
    elif is_generated(spec):
        values, generated_res = _generate(spec, unknown_cost)
        return CostMap(
            values,
            resolution=generated_res if resolution is None else resolution,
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
    yaw = 0.0
    if ext == ".npy":
        values = _read_npy(p)
    elif ext == ".csv":
        values = _read_csv(p)
    else:
        values, file_res, file_origin, yaw = _read_ros(p, unknown_cost)
    ox, oy = file_origin if origin is None else origin
    if yaw != 0.0:
        # The corner's place in the map's own frame, where the cells are axis-aligned.
        c, s = math.cos(yaw), math.sin(yaw)
        ox, oy = c * ox + s * oy, -s * ox + c * oy
    try:
        return CostMap(
            values=values,
            resolution=file_res if resolution is None else resolution,
            origin=(ox, oy),
            outside_cost=outside_cost,
            yaw=yaw,
        )
    except MapError as exc:
        raise MapError(f"{p}: {exc}") from exc


def is_generated(spec: PathLike) -> bool:
    """Whether ``spec`` names a generated map (``paper:…``, ``floorplan:…``), not a file."""
    return str(spec).startswith(_GENERATED)


def is_named(spec: PathLike) -> bool:
    """Whether ``spec`` names a map by a spec (generated, or ``example:…``) rather than by a
    path: it means the same from any directory, so it is passed on as it is, never made
    absolute or joined to a scenario file's folder."""
    return is_generated(spec) or str(spec).startswith(_EXAMPLE)


def _examples_dir() -> Path:
    """The folder of the bundled maps (package data of ``robots.model``)."""
    root = resources.files("robots.model") / "maps"
    # A ROS map is two files read by path (the YAML names its image), so the maps must be
    # real files: true of every install pip makes, not of a zip import.
    if not isinstance(root, Path):
        raise MapError(f"bundled maps are not files on disk ({root}); install the package")
    return root


def example_names() -> list[str]:
    """The names ``example:NAME`` accepts, sorted: the stems of the bundled map files."""
    folder = _examples_dir()
    if not folder.is_dir():
        return []
    return sorted({f.stem for f in folder.iterdir() if f.suffix in _EXAMPLE_EXTS})


def example_path(name: str) -> Path:
    """The file of the bundled map ``name`` (``example:NAME`` without the prefix); raises
    :class:`MapError` listing the available names for an unknown one."""
    names = example_names()
    if name not in names:  # also keeps a name like "../x" from leaving the folder
        available = ", ".join(f"{_EXAMPLE}{n}" for n in names) or "none"
        raise MapError(f"map {_EXAMPLE}{name}: no bundled map {name!r} (available: {available})")
    folder = _examples_dir()
    return next(
        folder / f"{name}{ext}" for ext in _EXAMPLE_EXTS if (folder / f"{name}{ext}").is_file()
    )


def map_name(spec: PathLike) -> str:
    """A file name stem for a map spec: ``floorplan:7`` → ``floorplan_7``,
    ``floorplan:7:30x12`` → ``floorplan_7_30x12``, ``paper:0`` → ``paper_0``,
    ``example:NAME`` → ``NAME``, a file → its stem."""
    text = str(spec)
    if text.startswith(_EXAMPLE):
        return text.removeprefix(_EXAMPLE)
    if is_generated(text):
        return text.replace(":", "_")
    return Path(text).stem


def _generate(spec: str, unknown_cost: float) -> tuple[FloatArray, float]:
    """The values and resolution (m/cell) of ``paper:SEED`` or ``floorplan:SEED[:WxH]``
    (a floor plan's unknown space costs ``unknown_cost``, as a ROS map's would)."""
    from robots.model.mapgen import (
        FLOOR_UNKNOWN,
        FLOORPLAN_RESOLUTION,
        floorplan_map,
        paper_random_map,
    )

    kind, _, rest = spec.partition(":")
    parts = rest.split(":")
    usage = "paper:SEED" if kind == "paper" else "floorplan:SEED[:WxH] (W, H in metres)"
    try:
        seed = int(parts[0])
    except ValueError:
        raise MapError(f"map {usage} needs an integer seed, got {spec!r}") from None
    if kind == "paper":
        if len(parts) != 1:
            raise MapError(f"map {usage} takes a seed only, got {spec!r}")
        return paper_random_map(seed), 1.0
    size = (20.0, 20.0)
    if len(parts) == 2:
        try:
            w, h = (float(v) for v in parts[1].lower().split("x"))
        except ValueError:
            raise MapError(f"map {usage}: size must be WxH in metres, got {spec!r}") from None
        size = (w, h)
    elif len(parts) > 2:
        raise MapError(f"map {usage}: too many fields in {spec!r}")
    try:
        plan = floorplan_map(seed, size)
    except ValueError as exc:
        raise MapError(f"map {spec}: {exc}") from None
    return np.where(plan == FLOOR_UNKNOWN, unknown_cost, plan), FLOORPLAN_RESOLUTION


def save_map(cmap: CostMap, path: PathLike, *, mode: str = "trinary") -> None:
    """Write ``cmap`` to ``path`` (.npy, .csv, .yaml/.yml by extension).

    npy/csv store the values only (resolution, origin and outside cost are not kept). A ROS
    map writes the YAML plus ``<stem>.pgm`` beside it; it needs values in [0, 1] and is lossy
    (see ``_write_ros``; ``mode`` ``trinary`` or ``raw``). Raises :class:`MapError` naming
    the file and the problem.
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
            _write_ros(cmap, p, mode)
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


def _read_ros(p: Path, unknown_cost: float) -> tuple[FloatArray, float, tuple[float, float], float]:
    """Read a map_server YAML + image as (values[iy, ix], resolution, (ox, oy), yaw).

    Follows nav2's ``map_io``: the image's top row is the map's highest row (flipped so
    ``values[0]`` is the bottom); a pixel's *shade* is the mean of its red, green and blue
    (a grey pixel counts three times) over 255 — in ``trinary`` mode an image with an alpha
    channel also averages in its alpha (255 = opaque) as a fourth channel; ``occ = 1 - shade``
    (``shade`` if ``negate``). Each mode gives nav2's occupancy value (0..100, or unknown)
    and the cost is that value / 100, ``unknown_cost`` where unknown:

    - ``trinary`` (default): ``occ > occupied_thresh`` → 1, ``occ < free_thresh`` → 0, else
      unknown.
    - ``scale``: any pixel that is not fully opaque → unknown; otherwise as trinary above and
      below the thresholds, and in between ``rint(100 · (occ - free) / (occupied - free))``.
    - ``raw``: ``round(255 · shade)`` itself, ``negate`` ignored, values above 100 unknown.

    ``mode`` is read case-insensitively, as nav2 lowercases it. ``origin`` is ``[x, y, yaw]``
    in the file's frame; the caller turns it into the map's own frame (``CostMap.yaw``).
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
    raw_mode = meta.get("mode", "trinary")
    mode = raw_mode.lower() if isinstance(raw_mode, str) else raw_mode
    if mode not in _ROS_MODES:
        raise MapError(f"{p}: mode must be one of {', '.join(_ROS_MODES)}, got {raw_mode!r}")
    image_name = meta["image"]
    if not isinstance(image_name, str) or not image_name:
        raise MapError(f"{p}: image must be a file name, got {image_name!r}")

    rgb, alpha = _read_image(p, p.parent / image_name)
    channels = [rgb[..., 0], rgb[..., 1], rgb[..., 2]]
    if mode == "trinary" and alpha is not None:
        channels.append(alpha)
    shade = np.mean(channels, axis=0) / 255.0
    occ = shade if negate else 1.0 - shade
    unknown = np.zeros(shade.shape, dtype=bool)
    if mode == "raw":
        value = np.round(shade * 255.0)
        unknown = value > 100.0
    else:
        value = np.where(occ > occ_th, 100.0, 0.0)
        between = (occ >= free_th) & (occ <= occ_th)
        if mode == "trinary":
            unknown = between
        else:
            value = np.where(between, np.rint((occ - free_th) / (occ_th - free_th) * 100.0), value)
            if alpha is not None:
                unknown = alpha < 255.0
    cost = np.where(unknown, unknown_cost, value / 100.0)
    return np.flipud(cost), resolution, (ox, oy), yaw


def _read_image(yaml_path: Path, img_path: Path) -> tuple[FloatArray, FloatArray | None]:
    """Red, green, blue (h, w, 3; a grey image repeats its value) and alpha (h, w; 255 =
    opaque), or None when the image has no alpha channel, of an 8-bit image."""
    if not img_path.is_file():
        raise MapError(f"{yaml_path}: image file not found: {img_path}")
    try:
        with Image.open(img_path) as opened:
            img: Image.Image = opened
            img.load()
            if img.mode not in ("1", "L", "LA", "P", "PA", "RGB", "RGBA"):
                # 16-bit / float images: map_server reads 8-bit greyscale or colour only.
                raise MapError(
                    f"{yaml_path}: image {img_path} has unsupported mode {img.mode!r} "
                    "(need 8-bit greyscale or colour)"
                )
            # A transparent palette or grey value (PNG tRNS) is an alpha channel too.
            has_alpha = "A" in img.getbands() or "transparency" in img.info
            img = img.convert("RGBA" if has_alpha else "RGB")
            pixels = np.asarray(img, dtype=np.float64)
    except (OSError, UnidentifiedImageError, Image.DecompressionBombError) as exc:
        raise MapError(f"{yaml_path}: cannot read image {img_path}: {exc}") from exc
    return pixels[..., :3], (pixels[..., 3] if has_alpha else None)


def _write_ros(cmap: CostMap, p: Path, mode: str = "trinary") -> None:
    """Write ``p`` (YAML) and ``<stem>.pgm``, as ROS map_saver would.

    ``trinary``: cost ≤ 0.25 → free (pixel 254), cost ≥ 0.65 → occupied (pixel 0), else
    unknown (pixel 205), with ``free_thresh`` 0.196 and ``occupied_thresh`` 0.65 in the YAML,
    so 0.0 / 1.0 / ``unknown_cost`` (0.5) read back exactly and other costs are quantised.
    ``raw``: the pixel is nav2's occupancy ``rint(100 · cost)``, so any cost in [0, 1] reads
    back to within 0.005 (exactly for multiples of 0.01). The outside cost is not stored.
    Values outside [0, 1] are refused. A rotated map writes its origin back in the file's
    frame with its yaw, so it loads back as it was.
    """
    if mode not in ("trinary", "raw"):
        raise MapError(f"{p}: ROS maps are saved in trinary or raw mode, not {mode!r}")
    values = cmap.values
    lo, hi = float(values.min()), float(values.max())
    if lo < 0.0 or hi > 1.0:
        raise MapError(f"{p}: ROS maps need costs in [0, 1], got range [{lo}, {hi}]")
    if mode == "raw":
        pixels = np.rint(100.0 * values).astype(np.uint8)
    else:
        pixels = np.full(values.shape, _PIX_UNKNOWN, dtype=np.uint8)
        pixels[values <= _SAVE_FREE_MAX] = _PIX_FREE
        pixels[values >= _SAVE_OCCUPIED_MIN] = _PIX_OCCUPIED
    image_path = p.with_suffix(".pgm")
    # Image row 0 is the top of the map.
    Image.fromarray(np.ascontiguousarray(np.flipud(pixels))).save(image_path)
    ox, oy = cmap.from_map_frame(cmap.origin)
    meta = {
        "image": image_path.name,
        "resolution": cmap.resolution,
        "origin": [float(ox), float(oy), cmap.yaw],
        "negate": 0,
        "occupied_thresh": _SAVE_OCCUPIED_THRESH,
        "free_thresh": _SAVE_FREE_THRESH,
        "mode": mode,
    }
    p.write_text(yaml.safe_dump(meta, sort_keys=False), encoding="utf-8")
