"""dsm_views.tif and completeness over the seen cells: a scene whose views' footprints part.

The analytic scene of test_fuse_synthetic with a larger AOI than the images and two of the
three images moved apart, so the AOI holds cells that three, two, one or no view sees.
Cells fewer than two views see cannot hold a height; the views raster must say so, and the
completeness over the seen cells must stay high where the whole-grid figure falls.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import rasterio
from scipy import ndimage

from satpipe.geometry.crs import GroundTransformer
from satpipe.io.raster import write_raster
from satpipe.io.scene import load_scene, save_scene
from satpipe.pipelines.fuse_dsm import FuseDsmConfig, run_fuse_dsm
from test_fuse_synthetic import make_scene, ray_heights

SIZE = 128  # pixels of 0.5 m: each image sees about 64 m x 64 m
SHIFT_PX = 40  # v1 and v2 moved 20 m to either side
AOI_HALF_M = 40.0
TERRAIN_HALF_RANGE_M = 6.0


@pytest.fixture(scope="module")
def parted(tmp_path_factory):
    """A scene folder whose views v1 and v2 are moved SHIFT_PX pixels apart, with exact height maps."""
    folder, surface = make_scene(tmp_path_factory.mktemp("parted") / "scene", size=SIZE, aoi_half_m=AOI_HALF_M)
    scene = load_scene(folder)
    views = []
    for view in scene.views:
        shift = {"v1": -SHIFT_PX, "v2": SHIFT_PX}.get(view.id, 0)
        rpc = view.rpc_model().cropped(shift, 0)
        h = ray_heights(rpc, surface, SIZE, SIZE).astype(np.float32)
        write_raster(folder / "heights" / f"{view.id}.tif", h, rpc=rpc, nodata=-9999.0)
        views.append(dataclasses.replace(view, rpc=rpc.to_dict()))
    # the terrain spans about h0 +- 5 m here; a scene's range is its terrain's with a margin
    height_range = (surface.h0 - TERRAIN_HALF_RANGE_M, surface.h0 + TERRAIN_HALF_RANGE_M)
    save_scene(dataclasses.replace(scene, views=views, height_range=height_range), folder)
    return folder, surface


def _views_at_truth(dsm_path, folder, surface) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(DSM heights with NaN, views seeing each cell at its true height, views raster)."""
    with rasterio.open(dsm_path) as ds:
        dsm = ds.read(1, masked=True).astype(np.float64).filled(np.nan)
        t = ds.transform
        tr = GroundTransformer(ds.crs.to_wkt())
    with rasterio.open(dsm_path.with_name("dsm_views.tif")) as ds:
        views = ds.read(1)
    rows, cols = np.indices(dsm.shape)
    x = t.c + (cols + 0.5) * t.a
    y = t.f + (rows + 0.5) * t.e
    lon, lat = tr.to_lonlat(x, y, lon_centre=surface.lon0)
    h = surface(lon, lat)
    expected = np.zeros(dsm.shape, np.int64)
    for view in load_scene(folder).views:
        c, r = view.rpc_model().projection(lon, lat, h)
        expected += (c >= -0.5) & (c < SIZE - 0.5) & (r >= -0.5) & (r < SIZE - 0.5)
    return dsm, expected, views


def test_scene_has_cells_seen_by_every_number_of_views(parted, tmp_path):
    folder, surface = parted
    run_fuse_dsm(folder, tmp_path / "out", FuseDsmConfig(resolution=0.5))
    _, expected, _ = _views_at_truth(tmp_path / "out" / "dsm.tif", folder, surface)
    counts = np.bincount(expected.ravel(), minlength=4)
    assert (counts > 200).all(), counts  # none, one, two and three views all hold a good share


def test_views_raster_counts_the_views_that_see_each_cell(parted, tmp_path):
    folder, surface = parted
    manifest = run_fuse_dsm(folder, tmp_path / "out", FuseDsmConfig(resolution=0.5))
    assert manifest["products"]["dsm_views"] == "dsm_views.tif"
    assert "dsm_views" in load_scene(tmp_path / "out").products
    dsm, expected, views = _views_at_truth(tmp_path / "out" / "dsm.tif", folder, surface)
    has = np.isfinite(dsm)
    # cells with a height: counted at the fused height (within a few cm of the truth)
    assert np.mean(views[has] == expected[has]) > 0.995
    # empty cells: counted at any height of the range, never fewer than at the true height
    assert np.all(views[~has] >= expected[~has])
    # a height needs the reference and one agreeing other view: two views see the cell, or
    # (a point near its edge) the cell next to it
    assert np.all(ndimage.binary_dilation(views >= 2, structure=np.ones((3, 3), bool))[has])


def test_cells_fewer_than_two_views_see_stay_empty(parted, tmp_path):
    folder, surface = parted
    run_fuse_dsm(folder, tmp_path / "out", FuseDsmConfig(resolution=0.5))
    dsm, expected, _ = _views_at_truth(tmp_path / "out" / "dsm.tif", folder, surface)
    has = np.isfinite(dsm)
    assert np.mean(has[expected < 2]) < 0.01
    assert np.mean(has[expected >= 2]) > 0.98


def test_completeness_over_the_seen_cells(parted, tmp_path):
    folder, surface = parted
    manifest = run_fuse_dsm(folder, tmp_path / "out", FuseDsmConfig(resolution=0.5))
    dsm, expected, views = _views_at_truth(tmp_path / "out" / "dsm.tif", folder, surface)
    assert manifest["completeness"] < 0.85  # the whole grid holds cells no two views see
    assert manifest["completeness_seen"] > 0.95
    # a lower bound: empty cells are counted at the height most views see them at
    assert manifest["completeness_seen"] <= np.isfinite(dsm)[expected >= 2].mean()
    assert manifest["seen_cells"] == int((views >= 2).sum())
    assert manifest["seen_cells"] >= int((expected >= 2).sum())
    assert load_scene(tmp_path / "out").info["fuse_dsm"]["completeness_seen"] == manifest["completeness_seen"]


def test_without_the_check_one_view_suffices(parted, tmp_path):
    folder, _ = parted
    manifest = run_fuse_dsm(folder, tmp_path / "out", FuseDsmConfig(resolution=0.5, min_views=0))
    with rasterio.open(tmp_path / "out" / "dsm_views.tif") as ds:
        views = ds.read(1)
    assert manifest["seen_cells"] == int((views >= 1).sum())


def test_tiling_does_not_change_the_views(parted, tmp_path):
    folder, _ = parted
    m1 = run_fuse_dsm(folder, tmp_path / "one", FuseDsmConfig(resolution=0.5, tile_size=512))
    m2 = run_fuse_dsm(folder, tmp_path / "many", FuseDsmConfig(resolution=0.5, tile_size=16))
    assert m1["tiles"] == 1 and m2["tiles"] > 20
    with rasterio.open(tmp_path / "one" / "dsm_views.tif") as a, rasterio.open(tmp_path / "many" / "dsm_views.tif") as b:
        np.testing.assert_array_equal(a.read(1), b.read(1))
    assert m1["seen_cells"] == m2["seen_cells"] and m1["completeness_seen"] == m2["completeness_seen"]


@pytest.mark.parametrize("segment, meets", [
    ((-10.0, 5.0, -2.0, 5.0), False),  # left of the image
    ((-10.0, 5.0, 3.0, 5.0), True),  # enters it
    ((2.0, 2.0, 3.0, 3.0), True),  # inside
    ((-5.0, -5.0, 20.0, 20.0), True),  # crosses it corner to corner
    ((-5.0, 3.0, 3.0, -5.0), False),  # passes beside the top-left corner (the image is 10 x 10)
    ((4.0, -3.0, 4.0, -1.0), False),  # vertical, above
    ((4.0, -3.0, 4.0, 1.0), True),  # vertical, entering
    ((float("nan"), 0.0, 1.0, 1.0), False),  # a failed projection
])
def test_segment_on_image(segment, meets):
    from satpipe.fusion.coverage import _segment_on_image

    c0, r0, c1, r1 = (np.array([v]) for v in segment)
    t_lo, t_hi = _segment_on_image(c0, r0, c1, r1, 10, 10)
    assert bool(t_lo[0] <= t_hi[0]) is meets


def test_segment_on_image_gives_the_part_inside():
    from satpipe.fusion.coverage import _segment_on_image

    # from column -10.5 to 19.5 on row 5: on the image (columns -0.5 .. 9.5) for t in [1/3, 2/3]
    t_lo, t_hi = _segment_on_image(np.array([-10.5]), np.array([5.0]), np.array([19.5]), np.array([5.0]), 10, 10)
    np.testing.assert_allclose([t_lo[0], t_hi[0]], [1 / 3, 2 / 3])


def test_views_are_counted_at_one_height():
    from satpipe.fusion.coverage import _most_at_one_height

    # three views, two cells: in the first, views 0 and 1 see the cell at different heights
    # only, and view 2 never; in the second, all three share t = 0.5
    t_lo = np.array([[0.0, 0.0], [0.6, 0.4], [np.inf, 0.5]])
    t_hi = np.array([[0.5, 1.0], [1.0, 0.9], [-np.inf, 0.6]])
    np.testing.assert_array_equal(_most_at_one_height(t_lo, t_hi), [1, 3])
