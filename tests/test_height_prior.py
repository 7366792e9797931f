"""The scene's height range from sparse matches when only the RPCs bound it."""

import numpy as np
import pytest
import rasterio

from satpipe.adjustment.height_prior import ViewPatch, intersect_heights, matched_height_range
from satpipe.geometry.rpc import read_rpc
from satpipe.io.raster import write_raster
from satpipe.pipelines.crop import CropConfig, run_crop


@pytest.fixture(scope="module")
def hills(tmp_path_factory):
    """A 256 px synthetic triplet over hills: its images (RPCs in the tags) and exact DSM."""
    from satpipe.pipelines.synth import run_synth
    from satpipe.synth.scene import SceneConfig

    root = tmp_path_factory.mktemp("hills")
    scene = run_synth(None, root / "scene", SceneConfig(preset="hills", seed=11, size=256))
    images = [root / "scene" / "images" / f"{v.id}.tif" for v in scene.views]
    with rasterio.open(root / "scene" / "gt" / "dsm.tif") as ds:
        dsm = ds.read(1, masked=True)
    return images, float(dsm.min()), float(dsm.max()), tuple(scene.height_range)


def test_intersection_gives_back_the_heights_and_the_pointing_offset(hills):
    images, _, _, (lo, hi) = hills
    rpc_a, rpc_b = read_rpc(images[0]), read_rpc(images[1])
    rng = np.random.default_rng(0)
    pa = rng.uniform(20, 230, size=(200, 2))
    h = rng.uniform(lo, hi, size=200)
    lon, lat = rpc_a.localization(pa[:, 0], pa[:, 1], h)
    pb = np.stack(rpc_b.projection(lon, lat, h), axis=-1) + [1.5, -0.7]  # a relative pointing error
    got, across, m_per_px = intersect_heights(rpc_a, rpc_b, pa, pb, lo - 300.0, hi + 300.0)
    shifted = np.abs(got - h)
    # the shift moves a match along the epipolar curve too: by at most |shift| pixels of height
    assert np.all(shifted <= 1.7 * m_per_px + 1e-3)
    assert np.ptp(across) < 0.02 and 0.1 < abs(np.median(across)) < 1.7
    pb_exact = pb - [1.5, -0.7]
    got, across, _ = intersect_heights(rpc_a, rpc_b, pa, pb_exact, lo - 300.0, hi + 300.0)
    assert np.max(np.abs(got - h)) < 0.01 and np.max(np.abs(across)) < 1e-3


def test_crop_narrows_the_rpc_range_to_the_terrain(hills, tmp_path, caplog):
    images, dsm_min, dsm_max, rpc_range = hills
    with caplog.at_level("INFO"):
        scene = run_crop(images, tmp_path / "s", CropConfig())
    lo, hi = scene.height_range
    info = scene.info["crop"]
    assert info["height_range_from"] == "matches" and info["matches"] > 100, info
    assert lo <= dsm_min and hi >= dsm_max, (scene.height_range, dsm_min, dsm_max)
    assert rpc_range[0] <= lo and hi <= rpc_range[1] and hi - lo < rpc_range[1] - rpc_range[0]
    assert "height range from" in caplog.text
    off = run_crop(images, tmp_path / "off", CropConfig(heights_from_matches=False))
    assert off.height_range == pytest.approx(rpc_range) and off.info["crop"]["height_range_from"] == "rpc"
    given = run_crop(images, tmp_path / "given", CropConfig(height_range=(dsm_min, dsm_max)))
    assert given.height_range == pytest.approx((dsm_min, dsm_max))


@pytest.mark.parametrize("config", [
    dict(preset="valley", seed=8103, gsd=2.3, camera="trilinear"),  # a gorge 15 px wide, 80 m deep
    dict(preset="urban", seed=8400, gsd=0.5, camera="agile"),  # roofs up to 45 m above the streets
], ids=["gorge", "town"])
def test_the_range_holds_gorge_floors_and_roofs(config, tmp_path):
    """Matches are sparse on a gorge's floor and on roofs; the range must still hold them (with a
    margin of half the matches' span it stopped above this gorge's floor)."""
    from satpipe.pipelines.synth import run_synth
    from satpipe.synth.scene import SceneConfig

    scene = run_synth(None, tmp_path / "scene", SceneConfig(size=512, views=3, **config))
    images = [tmp_path / "scene" / "images" / f"{v.id}.tif" for v in scene.views]
    with rasterio.open(tmp_path / "scene" / "gt" / "dsm.tif") as ds:
        dsm = ds.read(1, masked=True)
    patches = [ViewPatch(p, read_rpc(p), (0, 0, 512, 512)) for p in images]
    estimate = matched_height_range(patches[0], patches[1:], (-500.0, 5000.0))
    assert estimate is not None and estimate.low <= float(dsm.min()) and estimate.high >= float(dsm.max()), \
        (estimate, float(dsm.min()), float(dsm.max()))


def test_decimated_views_give_the_same_range(hills):
    """Views larger than max_side are read decimated; the keypoints come back in full-resolution pixels."""
    images, dsm_min, dsm_max, rpc_range = hills
    patches = [ViewPatch(p, read_rpc(p), (0, 0, 256, 256)) for p in images]
    full = matched_height_range(patches[0], patches[1:], rpc_range)
    half = matched_height_range(patches[0], patches[1:], rpc_range, max_side=128)
    assert half is not None and half.low <= dsm_min and half.high >= dsm_max
    assert abs(half.median - full.median) < 5.0, (half, full)


def test_views_that_do_not_match_keep_the_rpc_range(hills, tmp_path, caplog):
    images, _, _, rpc_range = hills
    rng = np.random.default_rng(1)
    noise = []
    for i, path in enumerate(images):
        with rasterio.open(path) as ds:
            shape = (ds.height, ds.width)
        out = tmp_path / f"noise{i}.tif"
        write_raster(out, rng.integers(0, 4000, size=shape).astype(np.uint16), rpc=read_rpc(path))
        noise.append(out)
    with caplog.at_level("WARNING"):
        scene = run_crop(noise, tmp_path / "s", CropConfig())
    assert scene.height_range == pytest.approx(rpc_range)
    assert scene.info["crop"]["height_range_from"] == "rpc"
    assert "give no height range" in caplog.text
