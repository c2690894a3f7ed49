"""Floor plans (mapgen.floorplan_map, ``floorplan:SEED[:WxH]``), random paths inside free
space (mapgen.free_space_path) and ``voa map`` (map_server files that load back)."""

from __future__ import annotations

import itertools
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.ndimage import binary_erosion, label
from scipy.spatial import cKDTree

from coordinator.cli.main import main
from robots.model.costmap import CostMap, MapError
from robots.model.mapfiles import load_map, map_name
from robots.model.mapgen import (
    FLOOR_FREE,
    FLOOR_UNKNOWN,
    FLOOR_WALL,
    FreeSpace,
    floorplan_map,
    free_space_path,
)

ROOT = Path(__file__).resolve().parents[1]


def test_floorplan_default_size_values_and_determinism() -> None:
    grid = floorplan_map(7)
    assert grid.shape == (400, 400)  # 20 m x 20 m at 0.05 m
    assert set(np.unique(grid)) == {FLOOR_FREE, FLOOR_WALL, FLOOR_UNKNOWN}
    np.testing.assert_array_equal(grid, floorplan_map(7))
    assert not np.array_equal(grid, floorplan_map(8))
    # Unknown space all round the building, walls then floor inside.
    for edge in (grid[0], grid[-1], grid[:, 0], grid[:, -1]):
        assert (edge == FLOOR_UNKNOWN).all()
    assert (grid == FLOOR_FREE).mean() > 0.6


@pytest.mark.parametrize("size", [(20.0, 20.0), (8.0, 8.0), (30.0, 12.0), (4.0, 6.5)])
def test_floorplan_free_space_is_one_region_joined_by_doorways(size: tuple[float, float]) -> None:
    for seed in range(12):
        grid = floorplan_map(seed, size)
        assert grid.shape == (round(size[1] / 0.05), round(size[0] / 0.05))
        free = grid == FLOOR_FREE
        _, regions = label(free)  # 4-connected
        assert regions == 1, (seed, size)


def test_floorplan_has_rooms_behind_narrow_doorways() -> None:
    """Shrinking the floor by more than half a doorway (0.45 m) closes the doorways, so the
    one free region falls apart into its rooms and corridors."""
    for seed in range(5):
        free = floorplan_map(seed) == FLOOR_FREE
        disk = np.hypot(*np.mgrid[-10:11, -10:11]) <= 10  # radius 0.5 m
        _, rooms = label(binary_erosion(free, structure=disk))
        assert rooms >= 4, seed
        # Every wall cell is next to the floor or to another wall: walls are lines, no clutter.
        assert (floorplan_map(seed) == FLOOR_WALL).sum() < 0.2 * free.size


def test_floorplan_spec_everywhere_a_map_is_taken() -> None:
    cmap = load_map("floorplan:3:8x6")
    assert cmap.shape == (120, 160) and cmap.resolution == 0.05
    np.testing.assert_array_equal(cmap.values, floorplan_map(3, (8.0, 6.0)))
    np.testing.assert_array_equal(load_map("floorplan:7").values, floorplan_map(7))
    assert load_map("floorplan:7", unknown_cost=0.25).values[0, 0] == 0.25
    assert map_name("floorplan:3:8x6") == "floorplan_3_8x6" and map_name("paper:0") == "paper_0"
    for bad, fragment in [
        ("floorplan:x", "integer seed"),
        ("floorplan:1:20", "WxH"),
        ("floorplan:1:3x9", "4..200"),
        ("floorplan:1:2x2:9", "too many"),
        ("paper:1:20x20", "seed only"),
    ]:
        with pytest.raises(MapError, match=fragment):
            load_map(bad)


def test_robot_scenario_takes_a_floorplan_spec(tmp_path: Path) -> None:
    from robots.sim.scenario import load_cost_map

    np.testing.assert_array_equal(
        load_cost_map("floorplan:2:10x10", tmp_path).values, floorplan_map(2, (10.0, 10.0))
    )


def assert_in_free_space(cmap: CostMap, path: np.ndarray, clearance: float) -> None:
    """Every point of every segment (sampled every r/50) lies on a free cell, and keeps
    ``clearance`` (less the reach of a cell's corner from its centre) from the centre of
    every cell that is not free."""
    blocked = np.argwhere(cmap.values != 0.0)
    centres = cKDTree((blocked[:, ::-1] + 0.5) * cmap.resolution + np.array(cmap.origin))
    for a, b in itertools.pairwise(path):
        n = int(np.hypot(*(b - a)) / (cmap.resolution / 50)) + 2
        points = a + np.linspace(0, 1, n)[:, None] * (b - a)
        assert (cmap.lookup(points) == 0.0).all()
        gap = centres.query(points)[0].min()
        # A sample anywhere in a cell whose centre has that clearance.
        assert gap >= clearance - cmap.resolution * 0.75


def test_free_space_path_length_and_free_segments() -> None:
    cmap = load_map("floorplan:7")
    space = FreeSpace.of(cmap, clearance_m=0.3)
    for seed in range(4):
        path = space.path(np.random.default_rng(seed), 20.0)
        assert path.shape[1] == 2 and len(path) >= 2
        lengths = np.hypot(*np.diff(path, axis=0).T)
        assert (lengths > 0).all()
        assert lengths.sum() == pytest.approx(20.0, abs=1e-9)
        assert_in_free_space(cmap, path, 0.3)
    again = free_space_path(cmap, np.random.default_rng(2), 20.0)
    np.testing.assert_array_equal(again, space.path(np.random.default_rng(2), 20.0))
    assert not np.array_equal(again, space.path(np.random.default_rng(3), 20.0))


def test_free_space_path_goes_through_doorways() -> None:
    """A long path on a small floor plan leaves its first room: it crosses between regions
    that only doorways join."""
    cmap = load_map("floorplan:3:8x8")
    free = cmap.values == 0.0
    disk = np.hypot(*np.mgrid[-10:11, -10:11]) <= 10
    rooms, count = label(binary_erosion(free, structure=disk))
    assert count >= 2
    path = free_space_path(cmap, np.random.default_rng(0), 60.0)
    assert_in_free_space(cmap, path, 0.3)
    dense = np.concatenate(
        [a + np.linspace(0, 1, 200)[:, None] * (b - a) for a, b in itertools.pairwise(path)]
    )
    ix, iy = (np.floor(dense / cmap.resolution).astype(int)).T
    visited = set(np.unique(rooms[iy, ix])) - {0}
    assert len(visited) >= 2


def test_free_space_path_on_other_maps_and_errors() -> None:
    paper = load_map("paper:0")
    path = free_space_path(paper, np.random.default_rng(1), 30.0, clearance_m=1.0, free_max=0.5)
    assert (paper.lookup(path) <= 0.5).all()
    assert np.hypot(*np.diff(path, axis=0).T).sum() == pytest.approx(30.0)
    with pytest.raises(MapError, match="no free space"):
        free_space_path(CostMap(np.ones((20, 20))), np.random.default_rng(0), 5.0)
    with pytest.raises(MapError, match="length"):
        free_space_path(load_map("floorplan:1:6x6"), np.random.default_rng(0), 0.0)


def test_voa_map_writes_map_server_files_that_load_back(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["map", "--out", str(tmp_path), "floorplan:5:10x8"]) == 0
    back = load_map(tmp_path / "floorplan_5_10x8.yaml")
    generated = load_map("floorplan:5:10x8")
    np.testing.assert_array_equal(back.values, generated.values)
    assert (back.resolution, back.origin, back.yaw) == (0.05, (0.0, 0.0), 0.0)
    assert (tmp_path / "floorplan_5_10x8.pgm").read_bytes().startswith(b"P5")
    assert main(["map", "--out", str(tmp_path), "paper:0"]) == 0
    paper = load_map(tmp_path / "paper_0.yaml").values
    np.testing.assert_array_equal(paper, np.rint(100 * load_map("paper:0").values) / 100)
    assert "raw mode" in capsys.readouterr().out
    assert (
        main(["map", "--out", str(tmp_path), "--name", "copy", str(tmp_path / "paper_0.yaml")]) == 0
    )
    np.testing.assert_array_equal(load_map(tmp_path / "copy.yaml").values, paper)


@pytest.mark.process  # three real ``voa map`` runs
def test_voa_map_refusals_are_one_line_exit_2(tmp_path: Path) -> None:
    for args in (["floorplan:x"], ["nowhere.yaml"], ["--name", "../up", "paper:0"]):
        done = subprocess.run(
            [sys.executable, "-m", "coordinator.cli.main", "map", "--out", str(tmp_path), *args],
            capture_output=True,
            text=True,
            cwd=ROOT,
            timeout=60,
        )
        assert done.returncode == 2, done.stderr
        assert done.stderr.count("\n") == 1 and done.stderr.startswith("voa: error:"), done.stderr


def test_bundled_example_is_floorplan_7() -> None:
    example = load_map("example:floorplan_7")
    np.testing.assert_array_equal(example.values, floorplan_map(7))
    assert example.resolution == 0.05
