"""What stereo matches in an image: one band as it is, several as their mean, alpha as a mask."""

import shutil

import numpy as np
import pytest
import rasterio
import torch
from rasterio.enums import ColorInterp

from satpipe.errors import InputError
from satpipe.io.raster import read_intensity
from satpipe.mvs.inference import check_matchable
from satpipe.mvs.model import ModelConfig, TSSatMVSNet
from satpipe.mvs.weights_file import save_weights
from satpipe.pipelines.adjust import _read_view
from satpipe.pipelines.infer import InferConfig, run_infer
from tests.mvs_testkit import write_scene_folder

pytestmark = pytest.mark.filterwarnings("ignore::rasterio.errors.NotGeoreferencedWarning")


def _write(path, bands, nodata=None, alpha=False):
    bands = np.asarray(bands)
    with rasterio.open(path, "w", driver="GTiff", width=bands.shape[2], height=bands.shape[1], count=len(bands),
                       dtype=bands.dtype, nodata=nodata) as ds:
        ds.write(bands)
        if alpha:
            ds.colorinterp = [ColorInterp.red, ColorInterp.green, ColorInterp.blue, ColorInterp.alpha]
    return path


def test_one_band_is_read_as_it_is(tmp_path):
    band = np.arange(12, dtype=np.uint16).reshape(1, 3, 4)
    band[0, 1, 2] = 7
    path = _write(tmp_path / "one.tif", band, nodata=7)
    with rasterio.open(path) as ds:
        values, valid = read_intensity(ds)
    assert values.dtype == np.float32 and np.array_equal(values, band[0].astype(np.float32))
    assert not valid[band[0] == 7].any() and valid[band[0] != 7].all()


def test_several_bands_give_their_mean_and_any_band_invalidates(tmp_path):
    rng = np.random.default_rng(0)
    bands = rng.integers(100, 4000, size=(3, 5, 6)).astype(np.uint16)
    bands[1, 2, 3] = 0  # nodata in one band only
    bands[2, 4, 0] = 65535  # saturated in one band only
    path = _write(tmp_path / "rgb.tif", bands, nodata=0)
    with rasterio.open(path) as ds:
        values, valid = read_intensity(ds)
        _, valid_sat = read_intensity(ds, saturated=True)
    assert np.allclose(values, bands.astype(np.float64).mean(axis=0))
    assert not valid[2, 3] and valid.sum() == 29
    assert valid[4, 0] and not valid_sat[4, 0] and valid_sat.sum() == 28


def test_an_alpha_band_masks_and_is_not_averaged(tmp_path):
    rgb = np.full((3, 4, 4), 1000, np.uint16)
    rgb[0] = 400
    alpha = np.full((1, 4, 4), 255, np.uint16)
    alpha[0, 0, :] = 0
    path = _write(tmp_path / "rgba.tif", np.concatenate([rgb, alpha]), alpha=True)
    with rasterio.open(path) as ds:
        values, valid = read_intensity(ds)
    assert np.allclose(values, 800.0)
    assert not valid[0].any() and valid[1:].all()


def _as_rgb(src_dir, dst_dir, colour=None):
    """A copy of a scene folder whose images have three bands (each the grey image, or scaled by `colour`)."""
    shutil.copytree(src_dir, dst_dir)
    for image in sorted((dst_dir / "images").glob("*.tif")):
        with rasterio.open(image) as ds:
            grey, tags, profile = ds.read(1), ds.tags(ns="RPC"), ds.profile
        profile.update(count=3)
        scale = colour or (1.0, 1.0, 1.0)
        bands = np.stack([np.round(grey * s).astype(grey.dtype) for s in scale])
        image.unlink()
        with rasterio.open(image, "w", **profile) as ds:
            ds.write(bands)
            ds.update_tags(ns="RPC", **tags)
    return dst_dir


@pytest.fixture(scope="module")
def grey_and_rgb(tmp_path_factory):
    root = tmp_path_factory.mktemp("intensity")
    grey = root / "grey"
    write_scene_folder(grey, size=64)
    return grey, _as_rgb(grey, root / "rgb")


def test_equal_bands_give_the_grey_image_heights(grey_and_rgb, tmp_path):
    grey, rgb = grey_and_rgb
    torch.manual_seed(0)
    weights = save_weights(TSSatMVSNet(ModelConfig(planes=[16, 8, 4])).eval(), tmp_path / "w.pt")
    cfg = dict(weights=str(weights), tile=32, overlap=8, device="cpu", threads=1, tile_workers=1, max_sources=1)
    a = run_infer([grey], tmp_path / "grey", InferConfig(**cfg))
    b = run_infer([rgb], tmp_path / "rgb", InferConfig(**cfg))
    for vid in ("v0", "v1", "v2"):
        with rasterio.open(a.product_path("heights", vid)) as da, rasterio.open(b.product_path("heights", vid)) as db:
            assert np.array_equal(da.read(1), db.read(1), equal_nan=True)


def test_adjust_reads_the_mean_of_the_bands(grey_and_rgb, tmp_path):
    from satpipe.io.scene import load_scene

    grey, _ = grey_and_rgb
    coloured = _as_rgb(grey, tmp_path / "coloured", colour=(0.5, 1.0, 1.5))
    view = load_scene(coloured).views[0]
    values, valid = _read_view(view)
    with rasterio.open(view.image) as ds:
        expected = ds.read().astype(np.float64).mean(axis=0)
    assert valid.all() and np.allclose(values, expected)


def test_bands_whose_mean_is_constant_are_refused(tmp_path):
    ramp = np.tile(np.arange(8, dtype=np.uint16) * 100, (8, 1))
    path = _write(tmp_path / "flat_mean.tif", np.stack([ramp + 100, 900 - ramp]))
    with pytest.raises(InputError, match="constant image"):
        check_matchable(path)


def test_a_corrupt_image_is_named_when_a_scene_is_loaded_for_training(grey_and_rgb, tmp_path):
    from satpipe.mvs.data import load_scene_group
    from tests.hostile.conftest import corrupt_block

    grey, _ = grey_and_rgb
    broken = tmp_path / "broken"
    shutil.copytree(grey, broken)
    image = broken / "images" / "v1.tif"
    corrupt_block(image, tmp_path / "v1.tif")
    shutil.move(tmp_path / "v1.tif", image)
    with pytest.raises(InputError, match="could not be read") as err:
        load_scene_group(broken)
    assert "v1.tif" in str(err.value)
