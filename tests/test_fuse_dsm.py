"""`satpipe fuse-dsm` end to end on synthetic scenes with exact height maps."""

import json
import logging
import shutil

import laspy
import numpy as np
import pytest
import rasterio

from satpipe.cli import main
from satpipe.fusion.assemble import NODATA
from satpipe.geometry.crs import GroundTransformer
from satpipe.io.pointcloud import read_las_crs
from satpipe.io.raster import read_nodata_masked, write_raster
from satpipe.io.scene import load_scene, save_scene
from satpipe.pipelines.fuse_dsm import FuseDsmConfig, run_fuse_dsm
from test_fuse_synthetic import VIEWS, make_scene


@pytest.fixture(scope="module")
def marseille(tmp_path_factory):
    return make_scene(tmp_path_factory.mktemp("marseille") / "scene")


def _truth(dsm_path, surface, aoi_half_m=20.0):
    """(dsm heights with NaN, true heights at the cell centres, cells inside the AOI)."""
    with rasterio.open(dsm_path) as ds:
        a = ds.read(1).astype(np.float64)
        t = ds.transform
        tr = GroundTransformer(ds.crs.to_wkt())
    a[a == NODATA] = np.nan
    rows, cols = np.indices(a.shape)
    x = t.c + (cols + 0.5) * t.a
    y = t.f + (rows + 0.5) * t.e
    lon, lat = tr.to_lonlat(x, y, lon_centre=surface.lon0)
    e, n = surface.local(lon, lat)
    in_aoi = (np.abs(e) < aoi_half_m) & (np.abs(n) < aoi_half_m)
    return a, surface(lon, lat), in_aoi


def _check_accuracy(dsm_path, surface):
    dsm, gt, in_aoi = _truth(dsm_path, surface)
    valid = np.isfinite(dsm)
    mae = np.abs(dsm[valid] - gt[valid]).mean()
    completeness = valid[in_aoi].mean()
    assert mae < 0.1, mae
    assert completeness >= 0.98, completeness
    return mae, completeness


def _cli(*args):
    try:
        main(list(map(str, args)))
    except SystemExit as exc:
        return exc.code
    return 0


def test_exact_height_maps_give_an_accurate_complete_dsm(marseille, tmp_path):
    folder, surface = marseille
    manifest = run_fuse_dsm(folder, tmp_path / "out", FuseDsmConfig(points="las"))
    _check_accuracy(tmp_path / "out" / "dsm.tif", surface)
    assert manifest["crs"] == "EPSG:32631" and manifest["resolution"] == 0.5
    assert manifest["n_points"] == manifest["stats"]["kept_points"]
    with rasterio.open(tmp_path / "out" / "dsm.tif") as ds:
        assert manifest["completeness"] == (ds.read(1) != NODATA).mean()
    stats = manifest["stats"]
    assert stats["kept_points"] > 0.99 * stats["valid_pixels"]  # exact maps pass the consistency check
    assert stats["kept_points"] + stats["removed_consistency"] == stats["valid_pixels"]
    scene = load_scene(tmp_path / "out")
    assert set(scene.products) >= {"heights", "dsm", "dsm_count", "dsm_std", "points"}
    assert scene.product_path("dsm").samefile(tmp_path / "out" / "dsm.tif")
    assert scene.product_path("heights", "v0").samefile(folder / "heights" / "v0.tif")
    assert scene.info["fuse_dsm"]["stats"] == stats
    assert "aggregate" in (tmp_path / "out" / "config.toml").read_text()
    assert not list((tmp_path / "out").glob(".*"))  # no staging or tile files left
    with rasterio.open(tmp_path / "out" / "dsm_count.tif") as ds:
        assert ds.read(1).sum() == stats["kept_points"]


def test_products_are_cloud_optimized_geotiffs(marseille, tmp_path):
    folder, _ = marseille
    out = tmp_path / "out"
    assert _cli("fuse-dsm", folder, "--out", out, "--fill-holes", "3", "--resolution", "0.3") == 0
    for name in ("dsm", "dsm_count", "dsm_std", "dsm_filled_mask"):
        with rasterio.open(out / f"{name}.tif") as ds:
            assert ds.crs.to_epsg() == 32631
            assert ds.tags(ns="IMAGE_STRUCTURE")["LAYOUT"] == "COG"
            assert ds.profile["tiled"] and ds.compression is not None
            assert ds.overviews(1), name
            assert ds.transform.a == 0.3 and ds.transform.e == -0.3
            assert abs(ds.transform.c / 0.3 - round(ds.transform.c / 0.3)) < 1e-6
    with rasterio.open(out / "dsm.tif") as ds:
        assert ds.nodata == NODATA and ds.dtypes[0] == "float32"
        assert ds.units == ("metre",) and ds.tags()["VERTICAL_DATUM"] == "WGS84 ellipsoid"
        dsm = ds.read(1)
    with rasterio.open(out / "dsm_count.tif") as ds:
        count = ds.read(1)
    with rasterio.open(out / "dsm_filled_mask.tif") as ds:
        filled = ds.read(1).astype(bool)
    with rasterio.open(out / "dsm_std.tif") as ds:
        std = ds.read(1)
    # at 0.3 m cells some hold no point: those inside the data were filled, and recorded
    assert filled.any()
    assert (count[filled] == 0).all() and (dsm[filled] != NODATA).all()
    assert ((dsm != NODATA) == ((count > 0) | filled)).all()
    assert ((std != NODATA) == (count > 0)).all()
    assert "dsm_filled_mask" in load_scene(out).products


@pytest.mark.parametrize("fmt", ["las", "laz", "ply"])
def test_point_cloud_files(marseille, tmp_path, fmt):
    folder, surface = marseille
    manifest = run_fuse_dsm(folder, tmp_path / "out", FuseDsmConfig(points=fmt))
    path = tmp_path / "out" / f"points.{fmt}"
    assert manifest["products"]["points"] == path.name
    if fmt == "ply":
        import open3d as o3d

        cloud = o3d.t.io.read_point_cloud(str(path))
        xyz = cloud.point.positions.numpy()
        view = cloud.point["view"].numpy().ravel()
        np.testing.assert_allclose(cloud.point["height"].numpy().ravel(), xyz[:, 2])
    else:
        assert read_las_crs(path).to_epsg() == 32631
        las = laspy.read(path)
        xyz = np.stack([las.x, las.y, las.z], axis=1)
        view = np.asarray(las.view)
        assert (np.asarray(las.point_source_id) == view).all()
    assert len(xyz) == manifest["stats"]["kept_points"]
    assert set(np.unique(view)) == {0, 1, 2}
    lon, lat = GroundTransformer(32631).to_lonlat(xyz[:, 0], xyz[:, 1])
    assert np.abs(surface(lon, lat) - xyz[:, 2]).max() < 0.01  # the points lie on the surface


@pytest.mark.parametrize("lon0, lat0, epsg", [
    (179.9, 20.0, 32660),  # near the antimeridian
    (179.99985, -12.0, 32760),  # the footprints cross it
    (10.0, 85.0, 32661),  # UPS North
    (9.0, 0.00005, 32632),  # across the equator
])
def test_scenes_at_the_edges_of_the_map(tmp_path, lon0, lat0, epsg):
    folder, surface = make_scene(tmp_path / "scene", lon0, lat0, size=112)
    manifest = run_fuse_dsm(folder, tmp_path / "out", FuseDsmConfig())
    assert manifest["crs"] == f"EPSG:{epsg}"
    with rasterio.open(tmp_path / "out" / "dsm.tif") as ds:
        assert ds.crs.to_epsg() == epsg
    _check_accuracy(tmp_path / "out" / "dsm.tif", surface)


def test_tiling_does_not_change_the_result(marseille, tmp_path):
    folder, _ = marseille
    common = dict(resolution=0.3, aggregate="gaussian", fill_holes=2, points="las")
    m1 = run_fuse_dsm(folder, tmp_path / "one", FuseDsmConfig(tile_size=512, **common))
    m2 = run_fuse_dsm(folder, tmp_path / "many", FuseDsmConfig(tile_size=16, **common))
    assert m1["tiles"] == 1 and m2["tiles"] > 20
    assert m1["stats"] == m2["stats"]
    for name in ("dsm", "dsm_count", "dsm_std", "dsm_filled_mask"):
        with rasterio.open(tmp_path / "one" / f"{name}.tif") as a, rasterio.open(tmp_path / "many" / f"{name}.tif") as b:
            np.testing.assert_array_equal(a.read(1), b.read(1), err_msg=name)
    pa = laspy.read(tmp_path / "one" / "points.las")
    pb = laspy.read(tmp_path / "many" / "points.las")
    key = lambda p: np.lexsort((np.asarray(p.Z), np.asarray(p.Y), np.asarray(p.X)))  # noqa: E731
    np.testing.assert_array_equal(np.asarray(pa.X)[key(pa)], np.asarray(pb.X)[key(pb)])


def _copy_heights(folder, dest):
    dest.mkdir(parents=True)
    for p in (folder / "heights").glob("*.tif"):
        shutil.copy(p, dest / p.name)
    return dest


def test_consistency_removes_wrong_heights(marseille, tmp_path):
    folder, surface = marseille
    hdir = _copy_heights(folder, tmp_path / "h")
    h = read_nodata_masked(hdir / "v1.tif")
    h[40:90, 40:90] += 6.0  # a wrong patch in one view
    rpc = load_scene(folder).view("v1").rpc_model()
    write_raster(hdir / "v1.tif", h, rpc=rpc, nodata=NODATA)
    checked = run_fuse_dsm(folder, tmp_path / "checked", FuseDsmConfig(heights_dir=str(hdir), min_view_share=0.0))
    unchecked = run_fuse_dsm(folder, tmp_path / "unchecked", FuseDsmConfig(heights_dir=str(hdir), min_views=0))
    assert checked["stats"]["removed_consistency"] >= 0.9 * 2500 * 0.5  # most of the patch (half lands in the AOI)
    assert unchecked["stats"]["removed_consistency"] == 0
    err_checked = _check_accuracy(tmp_path / "checked" / "dsm.tif", surface)[0]
    dsm, gt, _ = _truth(tmp_path / "unchecked" / "dsm.tif", surface)
    assert np.nanmax(np.abs(dsm - gt)) > 5.0 > err_checked
    # by default the view that is wrong there vetoes the others' heights too: a hole, no error
    strict = run_fuse_dsm(folder, tmp_path / "strict", FuseDsmConfig(heights_dir=str(hdir)))
    dsm, gt, in_aoi = _truth(tmp_path / "strict" / "dsm.tif", surface)
    valid = np.isfinite(dsm)
    assert np.abs(dsm - gt)[valid].max() < 1.0
    assert strict["stats"]["removed_consistency"] > 2 * checked["stats"]["removed_consistency"]
    assert 0.5 < valid[in_aoi].mean() < 0.9
    # the same from the command line; a share outside [0, 1] is refused
    assert _cli("fuse-dsm", folder, "--heights", hdir, "--out", tmp_path / "cli", "--min-view-share", "0") == 0
    assert "min_view_share = 0.0" in (tmp_path / "cli" / "config.toml").read_text()
    assert (tmp_path / "cli" / "dsm.tif").read_bytes() == (tmp_path / "checked" / "dsm.tif").read_bytes()
    assert _cli("fuse-dsm", folder, "--out", tmp_path / "bad", "--min-view-share", "1.5") == 2
    assert not (tmp_path / "bad" / "dsm.tif").exists()


def test_confidence_threshold(marseille, tmp_path):
    folder, surface = marseille
    scene = load_scene(folder)
    for v in scene.views:
        conf = np.ones((v.height, v.width), np.float32)
        conf[:, :64] = 0.2
        write_raster(tmp_path / "conf" / f"{v.id}.tif", conf, nodata=-1.0)
    m = run_fuse_dsm(folder, tmp_path / "out", FuseDsmConfig(confidence_dir=str(tmp_path / "conf"), min_confidence=0.5))
    s = m["stats"]
    assert s["removed_confidence"] > 0.3 * s["valid_pixels"]
    assert s["kept_points"] == (s["valid_pixels"] - s["removed_confidence"] - s["removed_consistency"]
                                - s["removed_outliers"])
    assert _cli("fuse-dsm", folder, "--out", tmp_path / "o2", "--config", _toml(tmp_path, "min_confidence = 0.5")) == 1


def _toml(tmp_path, text):
    path = tmp_path / "c.toml"
    path.write_text(text + "\n")
    return path


def test_single_view_skips_the_check_with_a_warning(tmp_path, caplog):
    folder, surface = make_scene(tmp_path / "scene", views=VIEWS[:1], size=112)
    with caplog.at_level(logging.WARNING):
        m = run_fuse_dsm(folder, tmp_path / "out", FuseDsmConfig())
    assert m["min_views"] == 0 and "single height map" in caplog.text
    dsm, gt, _ = _truth(tmp_path / "out" / "dsm.tif", surface)
    assert np.nanmean(np.abs(dsm - gt)) < 0.1


def _assert_refused(capsys, out, *args, code=1, match=""):
    assert _cli("fuse-dsm", *args, "--out", out) == code
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and match in err[0], err
    assert not (out / "dsm.tif").exists()
    return err[0]


def test_bad_inputs_are_refused_with_one_line(marseille, tmp_path, capsys):
    folder, _ = marseille
    scene = load_scene(folder)
    # no height maps
    bare = tmp_path / "bare"
    shutil.copytree(folder, bare)
    scene_bare = load_scene(bare)
    scene_bare.products = {}
    save_scene(scene_bare, bare)
    _assert_refused(capsys, tmp_path / "o1", bare, match="no height maps")
    _assert_refused(capsys, tmp_path / "o1b", folder, "--heights", tmp_path, match="no height maps here")
    # a height map of the wrong size
    hdir = _copy_heights(folder, tmp_path / "h_size")
    write_raster(hdir / "v2.tif", np.zeros((50, 60), np.float32), nodata=NODATA)
    _assert_refused(capsys, tmp_path / "o2", folder, "--heights", hdir, match="is 60x50 pixels but view 'v2'")
    # all nodata
    hdir = _copy_heights(folder, tmp_path / "h_empty")
    write_raster(hdir / "v0.tif", np.full((128, 128), NODATA, np.float32), nodata=NODATA)
    _assert_refused(capsys, tmp_path / "o3", folder, "--heights", hdir, match="all nodata")
    # an impossible CRS, and a geographic one
    _assert_refused(capsys, tmp_path / "o4", folder, "--crs", "32740", match="does not cover")
    _assert_refused(capsys, tmp_path / "o5", folder, "--crs", "4326", match="not a projected CRS")
    # more agreeing views than there are other views: a usage error
    _assert_refused(capsys, tmp_path / "o6", folder, "--min-views", "3", code=2, match="at most 2")
    assert scene.view_ids == ["v0", "v1", "v2"]


def test_views_that_do_not_overlap_are_refused(tmp_path, capsys):
    folder, _ = make_scene(tmp_path / "scene", views=VIEWS[:2], size=64)
    scene = load_scene(folder)
    moved = scene.view("v1").rpc_model().shifted(-4000.0, 0.0)  # now sees ground 2 km away
    scene.views[1].rpc = moved.to_dict()
    save_scene(scene, folder)
    _assert_refused(capsys, tmp_path / "out", folder, match="do not overlap")


def test_an_existing_result_needs_overwrite(marseille, tmp_path, capsys):
    folder, _ = marseille
    out = tmp_path / "out"
    assert _cli("fuse-dsm", folder, "--out", out) == 0
    before = (out / "dsm.tif").stat().st_mtime_ns
    capsys.readouterr()
    assert _cli("fuse-dsm", folder, "--out", out) == 1
    assert "--overwrite" in capsys.readouterr().err
    assert (out / "dsm.tif").stat().st_mtime_ns == before
    assert _cli("fuse-dsm", folder, "--out", out, "--overwrite", "--aggregate", "max") == 0
    assert json.loads((out / "scene.json").read_text())["info"]["fuse_dsm"]["config"]["aggregate"] == "max"


@pytest.mark.slow
def test_dask_scheduler_gives_the_same_dsm(marseille, tmp_path):
    folder, _ = marseille
    run_fuse_dsm(folder, tmp_path / "serial", FuseDsmConfig(tile_size=32))
    run_fuse_dsm(folder, tmp_path / "dask", FuseDsmConfig(tile_size=32, scheduler="local:2"))
    with rasterio.open(tmp_path / "serial" / "dsm.tif") as a, rasterio.open(tmp_path / "dask" / "dsm.tif") as b:
        np.testing.assert_array_equal(a.read(1), b.read(1))


def test_outlier_removal_drops_isolated_points(marseille, tmp_path):
    folder, surface = marseille
    hdir = _copy_heights(folder, tmp_path / "h")
    h = read_nodata_masked(hdir / "v0.tif")
    rng = np.random.default_rng(0)
    rows, cols = rng.integers(44, 84, 30), rng.integers(44, 84, 30)
    h[rows, cols] += 25.0  # isolated spikes
    write_raster(hdir / "v0.tif", h, rpc=load_scene(folder).view("v0").rpc_model(), nodata=NODATA)
    errors = {}
    for method in ("none", "statistical", "radius"):
        m = run_fuse_dsm(folder, tmp_path / method, FuseDsmConfig(heights_dir=str(hdir), min_views=0,
                                                                   outliers=method, aggregate="max"))
        s = m["stats"]
        assert s["kept_points"] == s["valid_pixels"] - s["removed_outliers"]
        dsm, gt, _ = _truth(tmp_path / method / "dsm.tif", surface)
        errors[method] = (np.nanmax(np.abs(dsm - gt)), s["removed_outliers"])
    assert errors["none"][0] > 20 and errors["none"][1] == 0
    for method in ("statistical", "radius"):
        assert errors[method][0] < 0.5 and 25 <= errors[method][1] < 2000, (method, errors)
