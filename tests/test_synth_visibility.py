"""Which views see each truth cell: occlusions behind a wall, and the scene's gt/visible_views.tif."""

import math

import numpy as np
import pytest
from pyproj import Transformer

from satpipe.errors import GeometryError
from satpipe.geometry.rpc_fit import fit_rpc_to_camera
from satpipe.io.raster import read_band, read_nodata_masked
from satpipe.io.scene import load_scene
from satpipe.pipelines.synth import run_synth
from satpipe.synth.camera import make_camera, orbit_through
from satpipe.synth.render import HeightGrid
from satpipe.synth.scene import SceneConfig
from satpipe.synth.visibility import visible_view_count

WALL_TOP, GROUND, ZENITH, CELL = 140.0, 100.0, 35.0, 2.0


@pytest.fixture(scope="module")
def wall_views():
    """Flat ground at 100 m, a north-south wall 40 m high and 3 cells thick; a nadir and an
    oblique view (35 degrees zenith, satellite in the east), 2 m cells and pixels, 64 px."""
    n = 120
    lon, lat, epsg = 6.0, 45.0, 32632
    e_c, n_c = Transformer.from_crs("EPSG:4326", f"EPSG:{epsg}", always_xy=True).transform(lon, lat)
    heights = np.full((n, n), GROUND)
    heights[:, n // 2 - 1:n // 2 + 2] = WALL_TOP
    grid = HeightGrid(heights, CELL, epsg, e_c - (n // 2) * CELL, n_c + (n // 2) * CELL)
    views = {}
    for name, zenith in (("nadir", 0.5), ("oblique", ZENITH)):
        orbit = orbit_through(lon, lat, GROUND, zenith, 90.0, altitude=600e3, heading=190.0)
        cam = make_camera(orbit, 0.0, lon, lat, GROUND, width=64, height=64, gsd=CELL)
        rpc, _ = fit_rpc_to_camera(cam.projection, cam.localization, 64, 64, 90.0, 150.0)
        views[name] = (rpc, 64, 64)
    return grid, views


def _centre_rows(grid, views, names, half_width=25):
    """Counts on 5 rows through the centre, half_width cells each side of the wall's centre column."""
    n = grid.heights.shape[0]
    window = (n // 2 - 2, n // 2 - half_width, 5, 2 * half_width + 1)
    count = visible_view_count(grid, window, [views[k] for k in names], height_range=(90.0, 150.0))
    return count, half_width  # the wall's centre column inside the window


def test_the_ground_behind_a_wall_is_hidden_for_the_length_of_its_shadow(wall_views):
    grid, views = wall_views
    count, wall = _centre_rows(grid, views, ["oblique"])
    west_face = wall - 1  # first wall column
    hidden = np.flatnonzero(count[2] == 0)
    expected = (WALL_TOP - GROUND) * math.tan(math.radians(ZENITH)) / CELL  # 28 m of ground: 14 cells
    assert hidden.size == pytest.approx(expected, abs=1.5)  # the last cell's ray grazes the wall's edge
    np.testing.assert_array_equal(hidden, np.arange(west_face - hidden.size, west_face))  # up to its foot
    assert np.all(count[:, :west_face - 16] == 1)  # farther west: seen again
    assert np.all(count[:, west_face:] == 1)  # the wall's top (its edges too) and the ground east of it


def test_a_nadir_view_sees_the_ground_on_both_sides_and_the_wall_top(wall_views):
    grid, views = wall_views
    count, _ = _centre_rows(grid, views, ["nadir"])
    assert np.all(count == 1)
    both, _ = _centre_rows(grid, views, ["nadir", "oblique"])
    assert both.dtype == np.uint8 and both.max() == 2 and both.min() == 1


def test_ground_outside_the_image_is_seen_by_no_view(wall_views):
    grid, views = wall_views
    count, wall = _centre_rows(grid, views, ["nadir"], half_width=50)  # 200 m of ground, a 128 m image
    seen = np.flatnonzero(count[2] == 1)
    assert 60 <= seen.size <= 68  # the 64 pixels' width, in 2 m cells
    assert seen.min() > 10 and seen.max() < 2 * 50 - 10
    assert np.all(count[:, :5] == 0) and np.all(count[:, -5:] == 0)


def test_a_window_beyond_the_grid_is_refused(wall_views):
    grid, views = wall_views
    with pytest.raises(GeometryError, match="beyond"):
        visible_view_count(grid, (100, 0, 40, 10), [views["nadir"]])
    assert visible_view_count(grid, (0, 0, 0, 10), [views["nadir"]]).shape == (0, 10)


def test_a_scene_folder_holds_the_views_seeing_each_truth_cell(tmp_path):
    out = tmp_path / "valley"
    run_synth(None, out, SceneConfig(preset="valley", seed=3, size=96, views=3))
    scene = load_scene(out)
    visible = read_band(scene.product_path("gt_visible_views"))
    dsm = read_nodata_masked(scene.product_path("gt_dsm"))
    assert visible.shape == dsm.shape and visible.dtype == np.uint8
    assert visible.max() == 3
    # every view sees most of its footprint; the gorge hides some cells from the tilted ones
    assert 0.5 < np.mean(visible == 3) < 1.0
    assert np.mean(visible >= 2) > np.mean(visible == 3)
