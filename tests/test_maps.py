"""Map files (robots.model.mapfiles) and the paper's map generators (robots.model.mapgen)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from scipy.ndimage import gaussian_filter

from robots.model.costmap import CostMap, MapError
from robots.model.mapfiles import example_names, is_named, load_map, map_name, save_map
from robots.model.mapgen import (
    distance_to_polyline,
    example1_reward_map,
    paper_impulses,
    paper_path,
    paper_random_map,
)

# Asymmetric in both axes, so any flip or transpose shows up.
TRINARY = np.array(
    [
        [0.0, 0.0, 1.0, 0.5],
        [1.0, 0.0, 0.0, 0.0],
        [0.5, 0.5, 0.0, 1.0],
    ]
)


def write_ros(tmp_path: Path, pixels: np.ndarray, **overrides: object) -> Path:
    """map.yaml beside map.png (row 0 = top of the map); ``overrides`` edit the YAML keys,
    None drops a key."""
    Image.fromarray(pixels).save(tmp_path / "map.png")
    meta: dict[str, object] = {
        "image": "map.png",
        "resolution": 0.05,
        "origin": [-1.5, 2.0, 0.0],
        "negate": 0,
        "occupied_thresh": 0.65,
        "free_thresh": 0.196,
    }
    meta.update(overrides)
    lines = [f"{k}: {v}" for k, v in meta.items() if v is not None]
    path = tmp_path / "map.yaml"
    path.write_text("\n".join(lines) + "\n")
    return path


# --- round trips -------------------------------------------------------------------------


def test_npy_round_trip(tmp_path: Path) -> None:
    values = np.random.default_rng(1).normal(size=(5, 7))  # negatives = rewards survive
    save_map(CostMap(values), tmp_path / "m.npy")
    cmap = load_map(tmp_path / "m.npy")
    np.testing.assert_array_equal(cmap.values, values)
    assert cmap.resolution == 1.0
    assert cmap.origin == (0.0, 0.0)


def test_csv_round_trip_is_exact(tmp_path: Path) -> None:
    values = np.random.default_rng(2).normal(size=(4, 6)) * 1e3
    save_map(CostMap(values), tmp_path / "m.csv")
    np.testing.assert_array_equal(load_map(tmp_path / "m.csv").values, values)


def test_csv_first_line_is_lowest_row_and_blank_lines_ignored(tmp_path: Path) -> None:
    path = tmp_path / "m.csv"
    path.write_text("1, 2, 3\n\n  \n4,5,6\n\n")
    cmap = load_map(path)
    np.testing.assert_array_equal(cmap.values, [[1, 2, 3], [4, 5, 6]])
    assert cmap.lookup([0.5, 0.5]) == 1.0  # lower-left cell = first line, first column
    assert cmap.lookup([2.5, 1.5]) == 6.0


@pytest.mark.parametrize("name", ["m.yaml", "m.yml"])
def test_ros_pgm_round_trip(tmp_path: Path, name: str) -> None:
    cmap = CostMap(TRINARY, resolution=0.05, origin=(-1.5, 2.0))
    save_map(cmap, tmp_path / name)
    assert (tmp_path / "m.pgm").read_bytes().startswith(b"P5")
    back = load_map(tmp_path / name)
    np.testing.assert_array_equal(back.values, TRINARY)
    assert back.resolution == 0.05
    assert back.origin == (-1.5, 2.0)


def test_ros_saved_image_has_top_row_first(tmp_path: Path) -> None:
    save_map(CostMap(TRINARY), tmp_path / "m.yaml")
    pixels = np.asarray(Image.open(tmp_path / "m.pgm"))
    # Top image row = highest map row TRINARY[2] = [0.5, 0.5, 0, 1]: unknown, unknown, free, occ.
    np.testing.assert_array_equal(pixels[0], [205, 205, 254, 0])
    np.testing.assert_array_equal(pixels[-1], [254, 254, 0, 205])


def test_ros_save_quantises_like_map_saver(tmp_path: Path) -> None:
    save_map(CostMap(np.array([[0.1, 0.3, 0.7]])), tmp_path / "m.yaml")
    np.testing.assert_array_equal(load_map(tmp_path / "m.yaml").values, [[0.0, 0.5, 1.0]])


def test_ros_png_flips_rows_and_follows_map_server(tmp_path: Path) -> None:
    # Image row 0 (top): black, white; row 1 (bottom): grey 205, white.
    pixels = np.array([[0, 255], [205, 254]], dtype=np.uint8)
    cmap = load_map(write_ros(tmp_path, pixels), unknown_cost=0.25)
    np.testing.assert_array_equal(cmap.values, [[0.25, 0.0], [1.0, 0.0]])
    assert cmap.resolution == 0.05
    assert cmap.origin == (-1.5, 2.0)
    assert cmap.lookup([-1.5 + 0.01, 2.0 + 0.06]) == 1.0  # top-left pixel is at high y


def test_ros_negate(tmp_path: Path) -> None:
    pixels = np.array([[0, 255]], dtype=np.uint8)
    cmap = load_map(write_ros(tmp_path, pixels, negate=1))
    np.testing.assert_array_equal(cmap.values, [[0.0, 1.0]])  # black is free when negated


def test_ros_rgb_uses_channel_mean(tmp_path: Path) -> None:
    pixels = np.zeros((1, 2, 3), dtype=np.uint8)
    pixels[0, 1] = (255, 255, 0)  # mean 170 -> p = 1/3: unknown; pure luminance would differ
    cmap = load_map(write_ros(tmp_path, pixels))
    np.testing.assert_array_equal(cmap.values, [[1.0, 0.5]])


@pytest.mark.parametrize("mode", ["Trinary", "TRINARY", "trinary", "Scale", "RAW"])
def test_ros_mode_is_case_insensitive(tmp_path: Path, mode: str) -> None:
    pixels = np.array([[0, 254]], dtype=np.uint8)  # occupied / free in every mode but raw
    cmap = load_map(write_ros(tmp_path, pixels, mode=mode))
    expected = [[0.0, 0.5]] if mode == "RAW" else [[1.0, 0.0]]  # raw: 0 → 0, 254 > 100
    np.testing.assert_array_equal(cmap.values, expected)


def test_ros_trinary_averages_in_alpha(tmp_path: Path) -> None:
    # Grey + alpha: nav2 averages R, G, B (three times the grey) and the alpha (255 opaque).
    # (50, opaque): shade (150 + 255) / 4 / 255 = 0.397 → occ 0.603: unknown (0.804 without).
    # (255, transparent): shade 0.75 → occ 0.25: unknown (free without alpha).
    # (0, opaque): shade 0.25 → occ 0.75: occupied. (255, opaque): free.
    pixels = np.array([[[50, 255], [255, 0], [0, 255], [255, 255]]], dtype=np.uint8)
    cmap = load_map(write_ros(tmp_path, pixels), unknown_cost=0.3)
    np.testing.assert_array_equal(cmap.values, [[0.3, 0.3, 1.0, 0.0]])


def test_ros_trinary_alpha_rgba_and_negate(tmp_path: Path) -> None:
    pixels = np.zeros((1, 2, 4), dtype=np.uint8)
    pixels[0, 0] = (255, 255, 255, 0)  # shade 0.75: negated occ 0.75 → occupied
    pixels[0, 1] = (0, 0, 30, 0)  # shade 7.5/255 → negated occ 0.03 → free
    cmap = load_map(write_ros(tmp_path, pixels, negate=1))
    np.testing.assert_array_equal(cmap.values, [[1.0, 0.0]])
    cmap = load_map(write_ros(tmp_path, pixels, negate=0))  # occ 0.25 unknown, 0.97 occupied
    np.testing.assert_array_equal(cmap.values, [[0.5, 1.0]])


def test_ros_trinary_without_alpha_channel(tmp_path: Path) -> None:
    # The same grey as above without alpha: shade 50/255 → occ 0.804, occupied.
    cmap = load_map(write_ros(tmp_path, np.array([[50, 255]], dtype=np.uint8)))
    np.testing.assert_array_equal(cmap.values, [[1.0, 0.0]])


def test_ros_scale_mode(tmp_path: Path) -> None:
    # Grey + alpha: occupied, free, occ = 153/255 = 0.6 between the thresholds, the same grey
    # with alpha 254 (not fully opaque → unknown), and an opaque black with alpha 0 → unknown.
    pixels = np.array([[[0, 255], [255, 255], [102, 255], [102, 254], [0, 0]]], dtype=np.uint8)
    cmap = load_map(write_ros(tmp_path, pixels, mode="scale"), unknown_cost=0.9)
    between = np.rint((0.6 - 0.196) / (0.65 - 0.196) * 100.0) / 100.0  # nav2's 89 → 0.89
    assert between == 0.89
    np.testing.assert_allclose(cmap.values, [[1.0, 0.0, between, 0.9, 0.9]], rtol=0, atol=0)


def test_ros_scale_mode_without_alpha_and_negate(tmp_path: Path) -> None:
    pixels = np.array([[0, 255, 153]], dtype=np.uint8)  # no alpha channel: all opaque
    cmap = load_map(write_ros(tmp_path, pixels, mode="scale", negate=1))
    # negate: occ = shade: 0 free, 1 occupied, 0.6 between → 89.
    np.testing.assert_array_equal(cmap.values, [[0.0, 1.0, 0.89]])


def test_ros_raw_mode(tmp_path: Path) -> None:
    pixels = np.array([[0, 17], [100, 101]], dtype=np.uint8)
    # The grey value is nav2's occupancy: cost = value / 100; above 100 → unknown.
    expected = [[1.0, 0.5], [0.0, 0.17]]
    np.testing.assert_array_equal(
        load_map(write_ros(tmp_path, pixels, mode="raw")).values, expected
    )
    # raw ignores negate.
    negated = load_map(write_ros(tmp_path, pixels, mode="raw", negate=1)).values
    np.testing.assert_array_equal(negated, expected)


def test_ros_raw_mode_rgb_and_alpha_ignored(tmp_path: Path) -> None:
    pixels = np.zeros((1, 2, 4), dtype=np.uint8)
    pixels[0, 0] = (10, 20, 31, 0)  # mean 20.33 → 20, alpha not averaged in raw
    pixels[0, 1] = (200, 200, 200, 255)
    cmap = load_map(write_ros(tmp_path, pixels, mode="raw"), unknown_cost=0.7)
    np.testing.assert_array_equal(cmap.values, [[0.2, 0.7]])


def test_ros_palette_image_without_transparency_has_no_alpha(tmp_path: Path) -> None:
    path = write_ros(tmp_path, np.array([[50, 255]], dtype=np.uint8))
    Image.open(tmp_path / "map.png").convert("P").save(tmp_path / "map.png")
    np.testing.assert_array_equal(load_map(path).values, [[1.0, 0.0]])


def pixels_of(values: np.ndarray) -> np.ndarray:
    """map_saver's pixels (free 254, occupied 0, unknown 205) for 0 / 1 / 0.5, top row first."""
    pixels = np.select([values == 0.0, values == 1.0], [254, 0], 205).astype(np.uint8)
    return np.ascontiguousarray(np.flipud(pixels))


def test_ros_rotated_map_is_used_in_its_own_frame(tmp_path: Path) -> None:
    # Origin (1, 2) with yaw 90°: the grid's x axis points along the file frame's +y.
    values = np.array([[0.0, 1.0, 0.0], [0.5, 0.0, 1.0]])
    path = write_ros(tmp_path, pixels_of(values), resolution=1.0, origin=[1.0, 2.0, np.pi / 2])
    cmap = load_map(path)
    assert cmap.yaw == np.pi / 2
    np.testing.assert_array_equal(cmap.values, values)
    # Cell (ix, iy) centre g = (ix + ½, iy + ½) in the grid lies at (1 - gy, 2 + gx) in the
    # file's frame; lookup takes the map's own frame.
    for iy in range(2):
        for ix in range(3):
            file_point = (1.0 - (iy + 0.5), 2.0 + (ix + 0.5))
            assert cmap.lookup(cmap.to_map_frame(file_point)) == values[iy, ix]
    np.testing.assert_allclose(cmap.from_map_frame(cmap.to_map_frame((3.0, -4.0))), (3.0, -4.0))
    np.testing.assert_allclose(cmap.from_map_frame(cmap.origin), (1.0, 2.0), atol=1e-12)
    # Long along the file's x = long across the grid's rows, its y.
    np.testing.assert_allclose(
        cmap.cov_to_map_frame(np.diag([4.0, 1.0])), np.diag([1.0, 4.0]), atol=1e-12
    )
    # Saved and loaded back: same grid, same place.
    save_map(cmap, tmp_path / "back.yaml")
    back = load_map(tmp_path / "back.yaml")
    assert back.yaw == cmap.yaw
    np.testing.assert_allclose(back.origin, cmap.origin, atol=1e-12)
    np.testing.assert_array_equal(back.values, values)
    assert back.version != CostMap(values, origin=cmap.origin).version  # yaw is in the version


def test_unrotated_map_has_identity_frames() -> None:
    cmap = CostMap(TRINARY, origin=(-1.5, 2.0))
    assert cmap.yaw == 0.0
    p = np.array([[0.3, -7.0]])
    assert cmap.to_map_frame(p) is not None
    np.testing.assert_array_equal(cmap.to_map_frame(p), p)
    np.testing.assert_array_equal(cmap.cov_to_map_frame(np.eye(2) * 3), np.eye(2) * 3)
    with pytest.raises(MapError, match="yaw"):
        CostMap(TRINARY, yaw=float("nan"))


def test_rotated_map_gives_the_voa_of_the_same_geometry_unrotated(tmp_path: Path) -> None:
    """``voa compute``'s inputs on a rotated map, path and world-frame Q in the file's frame,
    give the VOA of the unrotated grid with path and Q in grid axes (a rigid motion)."""
    import argparse

    from coordinator.cli.commands import add_compute_arguments, load_inputs
    from coordinator.voa.engine import compute_voa

    values = np.where(np.random.default_rng(4).random((12, 16)) < 0.3, 1.0, 0.0)
    yaw, corner = 0.7, [0.4, -2.0]
    rotated = tmp_path / "rot" / "map.yaml"
    flat = tmp_path / "flat" / "map.yaml"
    for folder, origin in ((rotated, [*corner, yaw]), (flat, [-1.0, 3.0, 0.0])):
        folder.parent.mkdir()
        write_ros(folder.parent, pixels_of(values), resolution=0.5, origin=origin)
    rot = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    grid_path = np.array([[0.7, 0.9], [6.1, 4.8]])  # metres from the grid's corner, grid axes
    q_grid = np.array([[0.03, 0.01], [0.01, 0.02]])

    def voa(map_file: Path, path: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, float]:
        parser = argparse.ArgumentParser()
        add_compute_arguments(parser)
        text_path = ";".join(f"{float(x)!r},{float(y)!r}" for x, y in path)
        text_q = ",".join(repr(float(v)) for v in (q[0, 0], q[0, 1], q[1, 1]))
        words = f"--map {map_file} --step-length 0.5 --kind relocation --candidates 3,5,9"
        args = parser.parse_args([*words.split(), f"--path={text_path}", f"--q={text_q}"])
        cmap, plan, noise, candidates = load_inputs(args)
        result = compute_voa(cmap, plan, noise, "relocation", candidates)
        return result.voa, result.expected_cost

    a, cost_a = voa(rotated, np.array(corner) + grid_path @ rot.T, rot @ q_grid @ rot.T)
    b, cost_b = voa(flat, grid_path + np.array([-1.0, 3.0]), q_grid)
    assert np.abs(a).max() > 1e-3  # the map matters on this path
    np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12)
    assert cost_a == pytest.approx(cost_b, rel=1e-9)


def test_overrides_beat_file_metadata(tmp_path: Path) -> None:
    save_map(CostMap(TRINARY, resolution=0.05, origin=(-1.5, 2.0)), tmp_path / "m.yaml")
    cmap = load_map(tmp_path / "m.yaml", resolution=2.0, origin=(10.0, -3.0), outside_cost=7.0)
    assert (cmap.resolution, cmap.origin, cmap.outside_cost) == (2.0, (10.0, -3.0), 7.0)
    np.save(tmp_path / "m.npy", TRINARY)
    cmap = load_map(tmp_path / "m.npy", resolution=0.5, origin=(1.0, 1.0))
    assert (cmap.resolution, cmap.origin) == (0.5, (1.0, 1.0))
    assert cmap.lookup([1.6, 1.1]) == TRINARY[0, 1]


def test_uppercase_extension(tmp_path: Path) -> None:
    np.save(tmp_path / "m.npy", TRINARY)
    (tmp_path / "m.npy").rename(tmp_path / "M.NPY")
    np.testing.assert_array_equal(load_map(tmp_path / "M.NPY").values, TRINARY)


# --- bad input ---------------------------------------------------------------------------


def assert_map_error(path: Path, *fragments: str, **kwargs: object) -> None:
    with pytest.raises(MapError) as info:
        load_map(path, **kwargs)  # type: ignore[arg-type]
    message = str(info.value)
    assert path.name in message
    for fragment in fragments:
        assert fragment.lower() in message.lower(), message


@pytest.mark.parametrize(
    ("text", "fragments"),
    [
        ("1,2\n3,nan\n", ["line 2", "column 2", "NaN"]),
        ("1,2\n\n3,inf\n", ["line 3", "column 2", "inf"]),
        ("x,y\n1,2\n", ["line 1", "column 1", "'x'"]),
        ("1,2\n3,abc\n", ["line 2", "column 2", "'abc'"]),
        ("1,2,\n", ["line 1", "column 3", "not a number"]),
        ("1,2\n3\n", ["line 2", "1 values", "2"]),
        ("\n  \n", ["empty"]),
        ("", ["empty"]),
    ],
)
def test_bad_csv(tmp_path: Path, text: str, fragments: list[str]) -> None:
    path = tmp_path / "bad.csv"
    path.write_text(text)
    assert_map_error(path, *fragments)


@pytest.mark.parametrize(
    ("array", "fragment"),
    [
        (np.zeros((2, 3, 4)), "3-D"),
        (np.zeros(5), "1-D"),
        (np.zeros((0, 4)), "empty"),
        (np.array([[1.0, np.nan]]), "NaN"),
        (np.array([["a", "b"]]), "dtype"),
    ],
)
def test_bad_npy(tmp_path: Path, array: np.ndarray, fragment: str) -> None:
    path = tmp_path / "bad.npy"
    np.save(path, array)
    assert_map_error(path, fragment)


def test_corrupt_npy(tmp_path: Path) -> None:
    path = tmp_path / "bad.npy"
    path.write_bytes(b"not numpy")
    assert_map_error(path, "cannot read")


def test_missing_file_and_unknown_extension(tmp_path: Path) -> None:
    assert_map_error(tmp_path / "nowhere.npy", "not found")
    (tmp_path / "map.txt").write_text("1,2\n")
    assert_map_error(tmp_path / "map.txt", "unknown", ".txt")
    with pytest.raises(MapError, match=r"unknown.*\.txt"):
        save_map(CostMap(TRINARY), tmp_path / "out.txt")


def test_bad_override_resolution(tmp_path: Path) -> None:
    np.save(tmp_path / "m.npy", TRINARY)
    assert_map_error(tmp_path / "m.npy", "resolution", resolution=0.0)
    assert_map_error(tmp_path / "m.npy", "resolution", resolution=-1.0)


PIX = np.array([[0, 255], [205, 254]], dtype=np.uint8)


@pytest.mark.parametrize(
    ("overrides", "fragments"),
    [
        ({"origin": [0.0, 0.0, "north"]}, ["origin", "number"]),
        ({"origin": [0.0, 0.0]}, ["origin"]),
        ({"free_thresh": 0.7}, ["bad thresholds"]),
        ({"occupied_thresh": 1.5}, ["bad thresholds"]),
        ({"free_thresh": -0.1}, ["bad thresholds"]),
        ({"resolution": 0.0}, ["resolution"]),
        ({"resolution": -0.05}, ["resolution"]),
        ({"resolution": "fine"}, ["resolution", "number"]),
        ({"negate": 2}, ["negate"]),
        ({"mode": "fancy"}, ["mode", "fancy"]),
        ({"image": "absent.png"}, ["image file not found", "absent.png"]),
        ({"free_thresh": None}, ["missing", "free_thresh"]),
        ({"image": None}, ["missing", "image"]),
        ({"negate": None}, ["missing", "negate"]),
    ],
)
def test_bad_ros_yaml(tmp_path: Path, overrides: dict[str, object], fragments: list[str]) -> None:
    assert_map_error(write_ros(tmp_path, PIX, **overrides), *fragments)


def test_ros_yaml_not_a_mapping_or_invalid(tmp_path: Path) -> None:
    path = tmp_path / "m.yaml"
    path.write_text("- just\n- a list\n")
    assert_map_error(path, "mapping")
    path.write_text("image: [unclosed\n")
    assert_map_error(path, "cannot read map yaml")


def test_unreadable_image(tmp_path: Path) -> None:
    path = write_ros(tmp_path, PIX)
    (tmp_path / "map.png").write_bytes(b"\x89PNG but not really")
    assert_map_error(path, "cannot read image", "map.png")


def test_sixteen_bit_image_refused(tmp_path: Path) -> None:
    path = write_ros(tmp_path, PIX)
    Image.fromarray(np.array([[0, 65535]], dtype=np.uint16)).save(tmp_path / "map.png")
    assert_map_error(path, "unsupported mode")


def test_ros_save_refuses_costs_outside_unit_interval(tmp_path: Path) -> None:
    with pytest.raises(MapError, match=r"m\.yaml.*\[0, 1\]"):
        save_map(CostMap(np.array([[0.0, -0.5]])), tmp_path / "m.yaml")
    assert not (tmp_path / "m.pgm").exists()


# --- generators --------------------------------------------------------------------------


def test_paper_map_shape_range_and_peak() -> None:
    m = paper_random_map(0)
    assert m.shape == (100, 100)
    assert m.dtype == np.float64
    assert m.max() == 1.0
    assert m.min() >= 0.0
    assert paper_random_map(3, shape=(20, 30)).shape == (20, 30)


def test_paper_map_deterministic_and_seed_dependent() -> None:
    np.testing.assert_array_equal(paper_random_map(42), paper_random_map(42))
    np.testing.assert_array_equal(paper_random_map(np.random.default_rng(42)), paper_random_map(42))
    assert not np.array_equal(paper_random_map(42), paper_random_map(43))
    rng = np.random.default_rng(5)
    assert not np.array_equal(paper_random_map(rng), paper_random_map(rng))


def test_paper_map_is_blur_of_impulses() -> None:
    impulses = paper_impulses(7)
    assert impulses.sum() == 25
    assert np.all(impulses == np.round(impulses))
    expected = gaussian_filter(impulses, sigma=6**0.5, mode="constant", truncate=4.0)
    np.testing.assert_allclose(paper_random_map(7), expected / expected.max(), rtol=1e-12)
    # A blurred single impulse spreads to exactly 4σ, rounded to int(4σ + 0.5) = 10 cells.
    single = paper_random_map(0, shape=(41, 41), impulses=1)
    iy, ix = np.argwhere(single == 1.0)[0]
    assert np.count_nonzero(single[iy]) == min(ix + 11, 41) - max(ix - 10, 0)


def test_repeated_impulses_add_up() -> None:
    np.testing.assert_array_equal(paper_impulses(0, shape=(1, 1), impulses=25), [[25.0]])
    counts = paper_impulses(1, shape=(2, 2), impulses=1000)
    assert counts.sum() == 1000
    assert counts.min() > 150  # uniform over 4 cells: ~250 each


def test_paper_path_endpoints() -> None:
    starts, goals = set(), set()
    for seed in range(200):
        start, goal = paper_path(seed)
        assert start[0] in (10.0, 20.0) and start[1] in (10.0, 20.0)
        assert goal[0] in (60.0, 70.0) and goal[1] in (60.0, 70.0)
        starts.add(start)
        goals.add(goal)
    assert len(starts) == 4 and len(goals) == 4  # every combination is drawn
    assert paper_path(9) == paper_path(9)


def test_distance_to_polyline() -> None:
    w = [(0.0, 0.0), (10.0, 0.0), (10.0, 10.0)]
    d = distance_to_polyline([(5.0, 3.0), (-4.0, 3.0), (12.0, 5.0), (10.0, 10.0)], w)
    np.testing.assert_allclose(d, [3.0, 5.0, 2.0, 0.0])
    assert distance_to_polyline((3.0, 4.0), [(0.0, 0.0)]) == 5.0


def test_example1_rewards_path_and_keeps_risk_elsewhere() -> None:
    (x0, y0), (x1, y1) = paper_path(4)
    waypoints = np.linspace([x0, y0], [x1, y1], 6)
    m = example1_reward_map(waypoints, 4)
    risk = paper_random_map(4)
    assert m.shape == (100, 100)
    # Every cell the path passes through is negative (a reward), endpoints included.
    ts = np.linspace(0.0, 1.0, 500)
    ix = np.floor(x0 + ts * (x1 - x0)).astype(int)
    iy = np.floor(y0 + ts * (y1 - y0)).astype(int)
    assert np.all(m[iy, ix] < 0.0)
    # Far from the path the map is the plain risk, and positive where risk is.
    yy, xx = np.mgrid[0:100, 0:100]
    far = distance_to_polyline(np.stack([xx + 0.5, yy + 0.5], -1), waypoints) > 30
    np.testing.assert_allclose(m[far], risk[far], atol=1e-12)
    assert np.any(m[far] > 0.1)
    assert np.all(m <= risk)


def test_example1_reward_scale() -> None:
    w = [(50.0, 50.0), (50.0, 50.0)]  # degenerate: a single rewarded point
    m = example1_reward_map(w, 0, reward=0.0)
    np.testing.assert_array_equal(m, paper_random_map(0))
    deep = example1_reward_map(w, 0, reward=5.0)
    assert deep.min() < -3.0


def test_generators_reject_bad_arguments() -> None:
    with pytest.raises(ValueError, match="impulse"):
        paper_impulses(0, impulses=0)
    with pytest.raises(ValueError, match="shape"):
        paper_random_map(0, shape=(0, 5))
    with pytest.raises(ValueError, match="sigma"):
        paper_random_map(0, sigma=0.0)
    with pytest.raises(ValueError, match="width"):
        example1_reward_map([(1.0, 1.0)], 0, width=0.0)
    with pytest.raises(ValueError, match="waypoints"):
        example1_reward_map(np.zeros((3, 3)), 0)


def test_paper_spec_generates_the_papers_map() -> None:
    cmap = load_map("paper:3", outside_cost=0.5, resolution=0.5)
    np.testing.assert_array_equal(cmap.values, paper_random_map(3))
    assert (cmap.resolution, cmap.origin, cmap.outside_cost) == (0.5, (0.0, 0.0), 0.5)
    with pytest.raises(MapError, match="integer seed"):
        load_map("paper:x")


def test_example_spec_loads_the_bundled_maps_from_any_directory(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)  # nothing relative to the repository
    assert {"paper_map_seed0", "floorplan_7"} <= set(example_names())
    paper = load_map("example:paper_map_seed0")
    # Saved from paper:0 (float64 .npy): the same map up to the last bits of the blur.
    np.testing.assert_allclose(paper.values, paper_random_map(0), rtol=0, atol=1e-12)
    assert (paper.resolution, paper.origin) == (1.0, (0.0, 0.0))
    floor = load_map("example:floorplan_7", resolution=0.1, outside_cost=0.5)
    assert floor.values.shape == (400, 400)
    assert (floor.resolution, floor.outside_cost) == (0.1, 0.5)  # overrides as for a file
    assert is_named("example:floorplan_7") and is_named("paper:1") and is_named("floorplan:2")
    assert not is_named("maps/floorplan_7.yaml")
    assert map_name("example:floorplan_7") == "floorplan_7"
    # A scenario file's map: a spec, not joined to the file's folder as a relative path is.
    from robots.sim.scenario import load_cost_map

    np.testing.assert_array_equal(
        load_cost_map("example:paper_map_seed0", base=tmp_path).values, paper.values
    )


@pytest.mark.parametrize("name", ["nope", "", "floorplan_7.yaml", "../model/maps/floorplan_7"])
def test_unknown_example_names_the_available_ones(name: str) -> None:
    with pytest.raises(MapError) as err:
        load_map(f"example:{name}")
    message = str(err.value)
    assert message.startswith(f"map example:{name}: no bundled map")
    assert "example:floorplan_7" in message and "example:paper_map_seed0" in message
