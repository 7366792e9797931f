"""Which views see each truth cell: occlusions behind a wall, and the scene's gt/visible_views.tif."""

import math

import numpy as np
import pytest
from pyproj import Transformer

from satpipe.geometry.rpc_fit import fit_rpc_to_camera
from satpipe.io.raster import read_band, read_nodata_masked
from satpipe.io.scene import load_scene
from satpipe.pipelines.synth import run_synth
from satpipe.synth.camera import make_camera, orbit_through
from satpipe.synth.render import HeightGrid
from satpipe.synth.scene import SceneConfig
from satpipe.synth.visibility import visible_view_count

WALL_TOP, GROUND, ZENITH = 140.0, 100.0, 35.0


@pytest.fixture(scope="module")
def wall_views():
    """Flat ground at 100 m, a north-south wall 40 m high and 3 cells thick; a nadir and an
    oblique view (35 degrees zenith, satellite in the east), 1 m cells and pixels."""
    cell, n = 1.0, 240
    lon, lat, epsg = 6.0, 45.0, 32632
    e_c, n_c = Transformer.from_crs("EPSG:4326", f"EPSG:{epsg}", always_xy=True).transform(lon, lat)
    heights = np.full((n, n), GROUND)
    heights[:, n // 2 - 1:n // 2 + 2] = WALL_TOP
    grid = HeightGrid(heights, cell, epsg, e_c - (n // 2) * cell, n_c + (n // 2) * cell)
    views = {}
    for name, zenith in (("nadir", 0.5), ("oblique", ZENITH)):
        orbit = orbit_through(lon, lat, GROUND, zenith, 90.0, altitude=600e3, heading=190.0)
        cam = make_camera(orbit, 0.0, lon, lat, GROUND, width=128, height=128, gsd=1.0)
        rpc, _ = fit_rpc_to_camera(cam.projection, cam.localization, 128, 128, 90.0, 150.0)
        views[name] = (rpc, 128, 128)
    return grid, views


def _centre_row(grid, views, names):
    n = grid.heights.shape[0]
    window = (n // 2 - 2, n // 2 - 50, 5, 101)  # 5 rows through the centre, 50 cells each side
    count = visible_view_count(grid, window, [views[k] for k in names], height_range=(90.0, 150.0))
    return count, n // 2 - window[1]  # the wall's centre column inside the window


def test_the_ground_behind_a_wall_is_hidden_for_the_length_of_its_shadow(wall_views):
    grid, views = wall_views
    count, wall = _centre_row(grid, views, ["oblique"])
    west_face = wall - 1  # first wall column
    hidden = np.flatnonzero(count[2] == 0)
    expected = (WALL_TOP - GROUND) * math.tan(math.radians(ZENITH))  # 28 m of ground behind it
    assert hidden.size == pytest.approx(expected, abs=2)
    np.testing.assert_array_equal(hidden, np.arange(west_face - hidden.size, west_face))  # up to its foot
    assert np.all(count[:, :west_face - 31] == 1)  # farther west: seen again
    assert np.all(count[:, west_face:] == 1)  # the wall's top (its edges too) and the ground east of it


def test_a_nadir_view_sees_the_ground_on_both_sides_and_the_wall_top(wall_views):
    grid, views = wall_views
    count, _ = _centre_row(grid, views, ["nadir"])
    assert np.all(count == 1)


def test_counts_add_up_over_views(wall_views):
    grid, views = wall_views
    both, _ = _centre_row(grid, views, ["nadir", "oblique"])
    oblique, _ = _centre_row(grid, views, ["oblique"])
    nadir, _ = _centre_row(grid, views, ["nadir"])
    np.testing.assert_array_equal(both, nadir + oblique)
    assert both.dtype == np.uint8 and set(np.unique(both)) <= {0, 1, 2}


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
