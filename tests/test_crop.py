"""`satpipe crop`: exact RPC updates, windows covering the AOI, scene folders, tiles and bad input."""

import json
import math

import numpy as np
import pytest
import rasterio

from satpipe.cli import main
from satpipe.errors import ConfigError, GeometryError, InputError
from satpipe.geometry.footprint import bbox_ring, densify_ring, stereo_footprint
from satpipe.geometry.rpc import RPCModel, read_rpc
from satpipe.io import atomic
from satpipe.io.raster import write_raster
from satpipe.io.scene import load_scene
from satpipe.pipelines.crop import (
    CropConfig,
    acquisition_time,
    dem_height_range,
    rpc_text,
    run_crop,
    tile_grid,
)

LON0, LAT0, H0 = 10.0, 45.0, 200.0
DEG_PER_PX = 5e-6  # ~0.4 m pixels


def affine_rpc(width, height, *, parallax=(0.15, -0.08), shift=(0.0, 0.0)) -> RPCModel:
    """Affine RPC with unit denominators: col grows with lon, row with -lat, both move with height.

    parallax: pixels per metre of height (col, row); shift: image offset of the view (pixels).
    """
    s_lon = s_lat = width * DEG_PER_PX / 2
    s_h = 500.0
    col = np.zeros(20)
    row = np.zeros(20)
    col[1] = s_lon / DEG_PER_PX
    col[3] = parallax[0] * s_h
    row[2] = -s_lat / DEG_PER_PX
    row[3] = parallax[1] * s_h
    den = np.zeros(20)
    den[0] = 1.0
    return RPCModel(
        row_num=row, row_den=den, col_num=col, col_den=den,
        row_offset=height / 2 + shift[1], col_offset=width / 2 + shift[0], lat_offset=LAT0, lon_offset=LON0,
        alt_offset=H0, row_scale=1.0, col_scale=1.0, lat_scale=s_lat, lon_scale=s_lon, alt_scale=s_h,
    )


def make_image(path, width, height, rpc, *, bands=1, dtype=np.uint16, seed=0, tags=None):
    rng = np.random.default_rng(seed)
    arr = rng.integers(0, 4000, size=(bands, height, width)).astype(dtype)
    write_raster(path, arr if bands > 1 else arr[0], rpc=rpc, tags=tags)
    return arr


@pytest.fixture()
def views(tmp_path):
    """Three synthetic 600x500 views with different parallax, and their pixel arrays."""
    src = tmp_path / "src"
    src.mkdir()
    specs = [((0.15, -0.08), (0, 0)), ((-0.2, 0.05), (12, -7)), ((0.05, 0.22), (-9, 15))]
    out = []
    for i, (par, shift) in enumerate(specs):
        rpc = affine_rpc(600, 500, parallax=par, shift=shift)
        path = src / f"view{i}.tif"
        out.append((path, rpc, make_image(path, 600, 500, rpc, seed=i)))
    return out


def small_bbox(rpc, x0=200, y0=150, x1=320, y1=260, alt=H0):
    """A lon/lat bbox seen at pixels [x0, x1] x [y0, y1] of `rpc` at height `alt`."""
    lon, lat = rpc.localization(np.array([x0, x1]), np.array([y1, y0]), alt)
    return (float(lon[0]), float(lat[0]), float(lon[1]), float(lat[1]))


def cli(*args):
    """Run the CLI in-process; returns the exit code (0 when it returns)."""
    try:
        main([str(a) for a in args])
    except SystemExit as exc:
        return exc.code
    return 0


# -------------------------------------------------------------------------- exactness
def test_shared_triplet_crop_keeps_the_geometry_exact(triplet, tmp_path):
    ref = read_rpc(triplet[1])
    lon, lat = ref.localization(np.array([350.0, 650.0]), np.array([650.0, 350.0]), 180.0)
    bbox = (lon[0], lat[0], lon[1], lat[1])
    scene = run_crop(triplet, tmp_path / "scene", CropConfig(bbox=bbox, height_range=(80.0, 280.0)))
    assert [v.id for v in scene.views] == ["img_01", "img_02", "img_03"]
    rng = np.random.default_rng(0)
    for view, path in zip(scene.views, triplet):
        original = read_rpc(path)
        cropped = read_rpc(view.image)  # the RPC written in the crop's tags
        x0, y0, w, h = view.extra["window"]
        col = rng.integers(0, w, 400).astype(float)
        row = rng.integers(0, h, 400).astype(float)
        alt = rng.uniform(80, 280, 400)
        lon_c, lat_c = cropped.localization(col, row, alt)
        c_orig, r_orig = original.projection(lon_c, lat_c, alt)
        assert np.abs(c_orig - (col + x0)).max() < 1e-6
        assert np.abs(r_orig - (row + y0)).max() < 1e-6
        with rasterio.open(path) as ds:
            expected = ds.read(1, window=rasterio.windows.Window(x0, y0, w, h))
        with rasterio.open(view.image) as ds:
            assert ds.dtypes[0] == "uint16" and ds.crs is None
            np.testing.assert_array_equal(ds.read(1), expected)
    loaded = load_scene(tmp_path / "scene")
    assert loaded.height_range == (80.0, 280.0)
    assert 0.45 < loaded.gsd < 0.55
    z = {v.id: v.satellite_zenith for v in loaded.views}
    assert abs(z["img_02"] - 3.8) < 0.5 and abs(z["img_01"] - 7.0) < 0.5
    assert loaded.views[0].acquisition_time.startswith("2013-04-17T10:36")


def test_windows_cover_the_aoi_at_every_height(views, tmp_path):
    bbox = small_bbox(views[0][1])
    scene = run_crop([p for p, _, _ in views], tmp_path / "s",
                     CropConfig(bbox=bbox, height_range=(100.0, 300.0), margin=4))
    rng = np.random.default_rng(1)
    lon = rng.uniform(bbox[0], bbox[2], 3000)
    lat = rng.uniform(bbox[1], bbox[3], 3000)
    alt = rng.uniform(100.0, 300.0, 3000)
    for view, (_, rpc, arr) in zip(scene.views, views):
        x0, y0, w, h = view.extra["window"]
        col, row = view.rpc_model().projection(lon, lat, alt)
        assert col.min() >= 4 and col.max() <= w - 1 - 4
        assert row.min() >= 4 and row.max() <= h - 1 - 4
        with rasterio.open(view.image) as ds:
            np.testing.assert_array_equal(ds.read(1), arr[0, y0:y0 + h, x0:x0 + w])
    assert scene.aoi["type"] == "Polygon"


def test_tiled_geotiff_and_multiband_crop(tmp_path):
    rpc = affine_rpc(2200, 2100)
    arr = make_image(tmp_path / "big.tif", 2200, 2100, rpc)
    with rasterio.open(tmp_path / "big.tif") as ds:
        assert ds.profile["tiled"]
    rpc3 = affine_rpc(400, 300, parallax=(-0.1, 0.1))
    arr3 = make_image(tmp_path / "rgb.tif", 400, 300, rpc3, bands=3, dtype=np.uint8, seed=5)
    bbox = small_bbox(rpc, 900, 800, 1500, 1400)
    # small blocks: the copy goes through many read/write blocks
    cfg = CropConfig(bbox=bbox, height_range=(150.0, 250.0), skip_missing=True, block_bytes=50_000)
    scene = run_crop([tmp_path / "big.tif", tmp_path / "rgb.tif"], tmp_path / "s", cfg)
    big = scene.view("big")
    x0, y0, w, h = big.extra["window"]
    assert w > 600 and h > 600
    with rasterio.open(big.image) as ds:
        np.testing.assert_array_equal(ds.read(1), arr[0, y0:y0 + h, x0:x0 + w])
    rgb = scene.view("rgb")
    x0, y0, w, h = rgb.extra["window"]
    assert rgb.extra["coverage"] < 1.0  # the AOI reaches past that small image
    with rasterio.open(rgb.image) as ds:
        assert ds.count == 3 and ds.dtypes[0] == "uint8"
        np.testing.assert_array_equal(ds.read(), arr3[:, y0:y0 + h, x0:x0 + w])


def test_rpc_text_file_holds_the_cropped_model(views, tmp_path):
    scene = run_crop([p for p, _, _ in views], tmp_path / "s",
                     CropConfig(bbox=small_bbox(views[0][1]), height_range=(150.0, 250.0)))
    view = scene.views[1]
    text = (scene.root / scene.products["rpc"][view.id]).read_text()
    values = {}
    for line in text.splitlines():
        key, value = line.split(":", 1)
        values[key.strip()] = float(value.split()[0])
    assert len(values) == 90
    model = view.rpc_model()
    assert values["SAMP_OFF"] == model.col_offset and values["LINE_OFF"] == model.row_offset
    assert [values[f"SAMP_NUM_COEFF_{i}"] for i in range(1, 21)] == list(model.col_num)
    assert rpc_text(model) == text


# ---------------------------------------------------------------------- window mode, tiles
def test_window_mode_crops_the_first_image_exactly(views, tmp_path):
    cfg = CropConfig(window=(100, 80, 150, 120), height_range=(100.0, 300.0), margin=2)
    scene = run_crop([p for p, _, _ in views], tmp_path / "s", cfg)
    assert scene.views[0].extra["window"] == [100, 80, 150, 120]
    # a pixel of the reference window, at any height of the range, lies inside every other crop
    ref = views[0][1]
    rng = np.random.default_rng(2)
    col = rng.uniform(99.5, 249.5, 500)
    row = rng.uniform(79.5, 199.5, 500)
    alt = rng.uniform(100.0, 300.0, 500)
    lon, lat = ref.localization(col, row, alt)
    for view in scene.views[1:]:
        c, r = view.rpc_model().projection(lon, lat, alt)
        assert c.min() >= 0 and c.max() <= view.width - 1
        assert r.min() >= 0 and r.max() <= view.height - 1


def test_tile_grid():
    tiles = tile_grid((10, 20, 250, 100), 100, 20)
    xs = sorted({w[0] for _, _, w in tiles})
    assert xs == [10, 90, 160]  # the last tile moves back to end at the edge (10 + 250)
    assert all(w[2] == 100 and w[3] == 100 for _, _, w in tiles)
    assert {(r, c) for r, c, _ in tiles} == {(0, 0), (0, 1), (0, 2)}
    assert tile_grid((0, 0, 50, 40), 100, 10) == [(0, 0, (0, 0, 50, 40))]


def test_tiled_scenes(views, tmp_path):
    cfg = CropConfig(window=(50, 40, 300, 200), height_range=(150.0, 250.0), tile=128, overlap=16)
    scenes = run_crop([p for p, _, _ in views], tmp_path / "t", cfg)
    index = json.loads((tmp_path / "t" / "tiles.json").read_text())
    assert len(scenes) == len(index["tiles"]) == 6
    for entry, scene in zip(index["tiles"], scenes):
        loaded = load_scene(tmp_path / "t" / entry["scene"])
        assert loaded.views[0].extra["window"] == entry["window"]
        assert len(loaded.views) == 3
    assert (tmp_path / "t" / "tile_1_2" / "images" / "view2.tif").exists()
    assert cli("crop", *[p for p, _, _ in views], "--out", tmp_path / "t", "--window", 50, 40, 300, 200,
               "--height-range", 150, 250, "--tile", 128) == 1  # exists, no --overwrite


# ------------------------------------------------------------------------- height range
def test_height_range_from_rpcs_and_from_a_dem(views, tmp_path):
    bbox = small_bbox(views[0][1])
    scene = run_crop([p for p, _, _ in views], tmp_path / "a", CropConfig(bbox=bbox))
    assert scene.height_range == (H0 - 500.0, H0 + 500.0)
    # a DEM in lon/lat: 130..240 m over the AOI, nodata in it, extreme values only well outside it
    step = 2e-5
    lon = np.arange(bbox[0] - 0.002, bbox[2] + 0.002, step)
    lat = np.arange(bbox[3] + 0.002, bbox[1] - 0.002, -step)
    lon_g, lat_g = np.meshgrid(lon, lat)
    def within(d):  # cells whose centre lies within d degrees of the AOI box
        return ((lon_g > bbox[0] - d) & (lon_g < bbox[2] + d) & (lat_g > bbox[1] - d) & (lat_g < bbox[3] + d))

    inside = within(0.0)
    dem = np.where(within(1.5 * step), 185.0, 5000.0).astype(np.float32)
    dem[(lon_g < bbox[0] - 5 * step)] = -50.0
    rows, cols = np.nonzero(inside)
    dem[rows[0], cols[0]] = 130.0
    dem[rows[-1], cols[-1]] = 240.0
    dem[rows[len(rows) // 2], cols[len(rows) // 2]] = -9999.0  # nodata
    transform = rasterio.Affine(step, 0, lon[0] - step / 2, 0, -step, lat[0] + step / 2)
    write_raster(tmp_path / "dem.tif", dem, crs="EPSG:4326", transform=transform, nodata=-9999.0)
    lo, hi = dem_height_range(tmp_path / "dem.tif", bbox_ring(*bbox), 10.0)
    assert (lo, hi) == (120.0, 250.0)
    scene = run_crop([p for p, _, _ in views], tmp_path / "b",
                     CropConfig(bbox=bbox, dem=str(tmp_path / "dem.tif"), dem_margin=10.0))
    assert scene.height_range == (lo, hi)
    assert scene.info["crop"]["height_range_from"] == "dem"


# --------------------------------------------------------------------------- metadata
def test_acquisition_time_sources(tmp_path):
    img = tmp_path / "a.tif"
    assert acquisition_time(img, {}) is None
    assert acquisition_time(img, {"TIFFTAG_DATETIME": "2019:05:01 10:11:12"}) == "2019-05-01T10:11:12Z"
    assert acquisition_time(img, {"NITF_IDATIM": "20180102030405"}) == "2018-01-02T03:04:05Z"
    (tmp_path / "a.IMD").write_text('BEGIN_GROUP = IMAGE_1\n\tfirstLineTime = 2015-09-01T13:56:03.123456Z;\n')
    assert acquisition_time(img, {"TIFFTAG_DATETIME": "2019:05:01 10:11:12"}) == "2015-09-01T13:56:03.123456Z"
    b = tmp_path / "b.tif"
    (tmp_path / "b.XML").write_text("<Located_Geometric_Values><TIME>x</TIME></Located_Geometric_Values>"
                                    "<IMAGING_DATE>2013-06-29</IMAGING_DATE><IMAGING_TIME>06:37:14.4Z</IMAGING_TIME>")
    assert acquisition_time(b, {}) == "2013-06-29T06:37:14.4Z"


def test_acquisition_time_from_tiff_tag_lands_in_the_scene(tmp_path):
    rpc = affine_rpc(300, 300)
    make_image(tmp_path / "t0.tif", 300, 300, rpc, tags={"TIFFTAG_DATETIME": "2020:02:03 04:05:06"})
    make_image(tmp_path / "t1.tif", 300, 300, affine_rpc(300, 300, parallax=(-0.1, 0)))
    scene = run_crop([tmp_path / "t0.tif", tmp_path / "t1.tif"], tmp_path / "s",
                     CropConfig(bbox=small_bbox(rpc, 100, 100, 200, 200), height_range=(190.0, 210.0)))
    assert scene.views[0].acquisition_time == "2020-02-03T04:05:06Z"
    assert scene.views[1].acquisition_time is None
    data = json.loads((tmp_path / "s" / "scene.json").read_text())
    assert data["views"][1]["acquisition_time"] is None


def test_geojson_aoi(views, tmp_path):
    lon0, lat0, lon1, lat1 = small_bbox(views[0][1])
    tri = [[lon0, lat0], [lon1, lat0], [lon0, lat1], [lon0, lat0]]
    (tmp_path / "aoi.geojson").write_text(json.dumps(
        {"type": "FeatureCollection", "features": [{"type": "Feature", "properties": {},
                                                    "geometry": {"type": "Polygon", "coordinates": [tri]}}]}))
    scene = run_crop([p for p, _, _ in views], tmp_path / "s",
                     CropConfig(geojson=str(tmp_path / "aoi.geojson"), height_range=(150.0, 250.0)))
    assert scene.aoi["coordinates"][0] == tri
    two = {"type": "MultiPolygon", "coordinates": [[tri], [tri]]}
    (tmp_path / "two.geojson").write_text(json.dumps(two))
    with pytest.raises(InputError, match="2 polygons"):
        run_crop([views[0][0]], tmp_path / "x", CropConfig(geojson=str(tmp_path / "two.geojson")))
    flat = [[lon0, lat0], [lon1, lat0], [lon1 + (lon1 - lon0), lat0], [lon0, lat0]]
    (tmp_path / "flat.geojson").write_text(json.dumps({"type": "Polygon", "coordinates": [flat]}))
    with pytest.raises(GeometryError, match="zero area"):
        run_crop([views[0][0]], tmp_path / "y", CropConfig(geojson=str(tmp_path / "flat.geojson")))


def test_no_aoi_crops_the_ground_two_views_see(views, tmp_path, caplog):
    hrange = (150.0, 250.0)
    mid = 0.5 * sum(hrange)
    with caplog.at_level("INFO"):
        scene = run_crop([p for p, _, _ in views], tmp_path / "s", CropConfig(height_range=hrange))
    assert "no AOI given" in caplog.text and "covers only" not in caplog.text
    assert scene.info["crop"]["aoi_from"] == "overlap"
    ring = np.asarray(scene.aoi["coordinates"][0])
    # every vertex of the AOI lies inside two source images at mid height and on the edge of one of
    # them: the AOI reaches as far as stereo can, and no farther
    inside = np.zeros(len(ring), dtype=int)
    on_edge = np.zeros(len(ring), dtype=bool)
    for _, rpc, _ in views:
        col, row = rpc.projection(ring[:, 0], ring[:, 1], mid)
        col, row = col + 0.5, row + 0.5  # pixel centres are integers: the image spans -0.5 .. size - 0.5
        inside += (col > -1e-6) & (col < 600 + 1e-6) & (row > -1e-6) & (row < 500 + 1e-6)
        on_edge |= np.isclose(col, 0, atol=1e-6) | np.isclose(col, 600, atol=1e-6)
        on_edge |= np.isclose(row, 0, atol=1e-6) | np.isclose(row, 500, atol=1e-6)
    assert np.all(inside >= 2) and on_edge.all(), (inside, on_edge)
    # each view's crop covers the AOI at every height of the range, clipped to the image
    for view in scene.views:
        x0, y0, w, h = view.extra["window"]
        assert w > 500 and h > 400 and x0 >= 0 and y0 >= 0 and x0 + w <= 600 and y0 + h <= 500
    assert cli("crop", *[p for p, _, _ in views], "--out", tmp_path / "c", "--height-range", 150, 250) == 0
    assert load_scene(tmp_path / "c").view_ids == ["view0", "view1", "view2"]
    caplog.clear()
    tiles = run_crop([p for p, _, _ in views], tmp_path / "t", CropConfig(height_range=hrange, tile=300, overlap=16))
    assert len(tiles) > 1 and "covers only" not in caplog.text  # tiles of the common ground: cut by design


def test_stereo_footprint_is_the_hull_of_the_pairs_common_ground():
    # three unit-square-like views side by side: 0 and 1 overlap, 1 and 2 overlap, 0 and 2 do not
    rpcs = [affine_rpc(600, 500, shift=(dx, 0)) for dx in (0, 400, 800)]
    ring, lonely = stereo_footprint([(r, 600, 500) for r in rpcs], H0)
    assert lonely == []
    col, row = rpcs[0].projection(*np.asarray(ring)[:, :2].T, H0)
    # a view shifted by dx images view 0's columns -dx .. 600 - dx; in view 0's pixels the common
    # ground of 0 and 1 is -0.5 .. 199.5, that of 1 and 2 is -400.5 .. -200.5, the hull spans both
    assert np.min(col) == pytest.approx(-400.5, abs=1e-6) and np.max(col) == pytest.approx(199.5, abs=1e-6)
    assert np.min(row) == pytest.approx(-0.5, abs=1e-6) and np.max(row) == pytest.approx(499.5, abs=1e-6)
    far = affine_rpc(600, 500, shift=(5000, 0))
    ring, lonely = stereo_footprint([(rpcs[0], 600, 500), (far, 600, 500)], H0)
    assert ring == [] and lonely == [0, 1]


def test_no_aoi_with_a_view_that_shares_no_ground(views, tmp_path, capsys):
    far = affine_rpc(600, 500, shift=(5000, 0))
    make_image(tmp_path / "far.tif", 600, 500, far)
    images = [views[0][0], tmp_path / "far.tif", views[1][0]]
    args = ["crop", *images, "--out", tmp_path / "s", "--height-range", 150, 250]
    assert cli(*args) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "far.tif" in err and "shares no ground with any other" in err, err
    assert not (tmp_path / "s" / "scene.json").exists()
    assert cli(*args, "--skip-missing") == 0
    assert load_scene(tmp_path / "s").view_ids == ["view0", "view1"]


# ---------------------------------------------------------------------------- bad input
def test_aoi_outside_a_view_fails_or_is_skipped(views, tmp_path, caplog):
    far = affine_rpc(600, 500, shift=(5000, 0))
    make_image(tmp_path / "far.tif", 600, 500, far)
    images = [views[0][0], tmp_path / "far.tif", views[1][0]]
    bbox = small_bbox(views[0][1])
    args = ["crop", *images, "--out", tmp_path / "s", "--bbox", *bbox, "--height-range", 150, 250]
    assert cli(*args) == 1
    assert not (tmp_path / "s" / "scene.json").exists()
    assert cli(*args, "--skip-missing") == 0
    assert load_scene(tmp_path / "s").view_ids == ["view0", "view1"]
    with caplog.at_level("WARNING"):
        run_crop([tmp_path / "far.tif", views[0][0]], tmp_path / "one",
                 CropConfig(bbox=bbox, height_range=(150.0, 250.0), skip_missing=True))
    assert "only one view" in caplog.text
    with pytest.raises(GeometryError, match="outside every view"):
        run_crop([tmp_path / "far.tif"], tmp_path / "none", CropConfig(bbox=bbox, skip_missing=True))


def test_cli_error_messages_and_codes(views, tmp_path, capsys):
    img = views[0][0]
    bbox = small_bbox(views[0][1])
    out = tmp_path / "s"
    cases = [
        (["--bbox", bbox[2], bbox[1], bbox[0], bbox[3]], 1, "inverted"),
        (["--window", 10, 10, 0, 5], 1, "no pixels"),
        (["--bbox", *bbox, "--height-range", 300, 100], 1, "inverted"),
        (["--bbox", *bbox, "--window", 0, 0, 10, 10], 2, "not several"),
        (["--bbox", *bbox, "--tile", 100, "--overlap", 100], 2, "--overlap"),
    ]
    for extra, code, message in cases:
        assert cli("crop", img, "--out", out, *extra) == code, extra
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err, (extra, err)
        assert len(err.strip().splitlines()) == 1
    assert cli("crop", img, "--bbox", *bbox) == 2  # --out missing: a click usage error
    assert not (out / "scene.json").exists()


def test_bad_images_and_rpcs(views, tmp_path, capsys):
    bbox = small_bbox(views[0][1])
    good = views[0][0]
    garbage = tmp_path / "garbage.tif"
    garbage.write_bytes(b"II*\x00" + b"\x07" * 200)
    no_rpc = tmp_path / "norpc.tif"
    write_raster(no_rpc, np.zeros((50, 50), np.uint16))
    bad_side = tmp_path / "badside.tif"
    write_raster(bad_side, np.zeros((50, 50), np.uint16))
    (tmp_path / "badside.rpc").write_text("LINE_OFF: abc\n")
    zero_scale = tmp_path / "zero.tif"
    d = views[0][1].to_dict()
    d["row_scale"] = 1.0
    model = RPCModel.from_dict(d)
    write_raster(zero_scale, np.zeros((50, 50), np.uint16), rpc=model)
    with rasterio.open(zero_scale, "r+") as ds:
        ds.update_tags(ns="RPC", LINE_SCALE="0")
    dup = tmp_path / "dup"
    dup.mkdir()
    make_image(dup / "view0.tif", 100, 100, views[0][1])
    cases = [
        (garbage, "not a readable raster"),
        (tmp_path / "missing.tif", "file not found"),
        (no_rpc, "no RPC"),
        (bad_side, "malformed RPC"),
        (zero_scale, "zero"),
        (dup / "view0.tif", "same file stem"),
    ]
    for bad, message in cases:
        assert cli("crop", good, bad, "--out", tmp_path / "s", "--bbox", *bbox) == 1, bad
        err = capsys.readouterr().err
        assert message in err and bad.stem in err, (bad, err)
    assert not (tmp_path / "s" / "scene.json").exists()


def test_interrupted_crop_leaves_nothing_complete(views, tmp_path):
    calls = []

    def fail_on_second_image(final):
        calls.append(final)
        if final.name == "view1.tif":
            raise OSError(28, "No space left on device")

    atomic.set_fault_hook(fail_on_second_image)
    try:
        with pytest.raises(Exception):
            run_crop([p for p, _, _ in views], tmp_path / "s",
                     CropConfig(bbox=small_bbox(views[0][1]), height_range=(150.0, 250.0)))
    finally:
        atomic.set_fault_hook(None)
    assert not (tmp_path / "s" / "scene.json").exists()
    assert not (tmp_path / "s" / "images" / "view1.tif").exists()
    assert any(c.name == "view1.tif" for c in calls)


def test_overwrite_replaces_a_result(views, tmp_path):
    images = [p for p, _, _ in views]
    bbox = small_bbox(views[0][1])
    run_crop(images, tmp_path / "s", CropConfig(bbox=bbox, height_range=(150.0, 250.0)))
    with pytest.raises(Exception, match="--overwrite"):
        run_crop(images[:2], tmp_path / "s", CropConfig(bbox=bbox, height_range=(150.0, 250.0)))
    scene = run_crop(images[:2], tmp_path / "s", CropConfig(bbox=bbox, height_range=(150.0, 250.0), overwrite=True))
    assert load_scene(tmp_path / "s").view_ids == scene.view_ids == ["view0", "view1"]
    assert (tmp_path / "s" / "config.toml").exists()


def test_config_validation():
    with pytest.raises(ConfigError):
        CropConfig(bbox=(0, 0, 1, 1), geojson="a.json").validate()
    with pytest.raises(ConfigError):
        CropConfig(bbox=(0, 0, 1, 1), margin=-1).validate()
    with pytest.raises(ConfigError):
        CropConfig(bbox=(0, 0, 1, 1), height_range=(0, 1), dem="d.tif").validate()
    CropConfig(window=(0, 0, 5, 5), tile=10, overlap=9).validate()
    assert math.isfinite(densify_ring(bbox_ring(0, 0, 1, 1), 3).sum())
