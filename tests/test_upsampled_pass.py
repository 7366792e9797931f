"""The upsampled second inference pass: resampled views, the averaging of the passes, the infer option."""

import json

import numpy as np
import pytest
import rasterio
import torch

from satpipe.errors import ConfigError
from satpipe.io.scene import load_scene
from satpipe.mvs.inference import ViewInput
from satpipe.mvs.model import ModelConfig, TSSatMVSNet
from satpipe.mvs.upsampled_pass import average_passes, fine_weight, write_upsampled
from satpipe.mvs.weights_file import save_weights
from satpipe.pipelines.infer import InferConfig, run_infer
from tests.mvs_testkit import make_rpc, write_scene_folder

pytestmark = pytest.mark.filterwarnings("ignore::rasterio.errors.NotGeoreferencedWarning")


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    folder = tmp_path_factory.mktemp("upsample_scene")
    write_scene_folder(folder, size=64)
    return folder


def _view(scene_dir, index=1):
    v = load_scene(scene_dir).views[index]
    return ViewInput(v.id, v.image, v.rpc_model(), v.width, v.height)


def test_upsampled_view_keeps_its_geometry_and_values(scene_dir, tmp_path):
    import cv2

    view = _view(scene_dir)
    fine = write_upsampled(view, 2, tmp_path / "fine.tif", strip_rows=5)  # strips must not show
    assert (fine.width, fine.height) == (128, 128)
    lon, lat = view.rpc.localization(20.0, 31.0, 1000.0)  # view pixel (20, 31) = fine (40.5, 62.5)
    c, r = fine.rpc.projection(lon, lat, 1000.0)
    assert abs(c - 40.5) < 1e-9 and abs(r - 62.5) < 1e-9
    with rasterio.open(view.image) as ds:
        whole = cv2.resize(ds.read(1).astype(np.float32), (128, 128), interpolation=cv2.INTER_CUBIC)
    with rasterio.open(fine.image) as ds:
        got = ds.read(1)
    assert np.allclose(got, whole, atol=1e-3)


def test_nodata_is_not_interpolated_into_the_upsampled_view(scene_dir, tmp_path):
    view = _view(scene_dir)
    with rasterio.open(view.image) as ds:
        profile, data = ds.profile, ds.read(1)
        rpcs = ds.rpcs
    data[10, 20] = 0
    profile.update(nodata=0)
    holed = tmp_path / "holed.tif"
    with rasterio.open(holed, "w", **profile) as ds:
        ds.write(data, 1)
        ds.rpcs = rpcs
    fine = write_upsampled(ViewInput(view.id, holed, view.rpc, view.width, view.height), 2, tmp_path / "f.tif")
    with rasterio.open(fine.image) as ds:
        got = ds.read(1)
    bad = ~np.isfinite(got)
    assert bad[18:24, 38:44].all()  # the hole and one source pixel around it, at twice the size
    assert bad.sum() == 36


def _raster(path, array, rpc):
    from satpipe.io.raster import write_raster

    return write_raster(path, array.astype(np.float32), rpc=rpc, nodata=float("nan"))


def test_passes_are_averaged_where_the_fine_block_is_whole(tmp_path):
    rpc = make_rpc(4, 2.0)
    first_h = np.arange(12.0).reshape(3, 4)
    first_h[2, 3] = np.nan
    fine_h = np.repeat(np.repeat(first_h + 2.0, 2, axis=0), 2, axis=1)
    fine_h[0, 0] += 0.4  # block (0, 0): mean +0.1
    fine_h[1, 2] = np.nan  # block (0, 1) incomplete: the first pass alone
    fine_h[2:4, 0:2] += 1.0  # block (1, 0) 3 m off, more than 2.5: the first pass alone
    fine_h[4:, 6:] = 5.0  # under the first pass's hole: still no height
    paths = [_raster(tmp_path / f"{n}.tif", a, rpc) for n, a in
             (("h1", first_h), ("c1", np.where(np.isnan(first_h), np.nan, 0.2)), ("h2", fine_h), ("c2", np.full((6, 8), 0.6)))]
    ref = ViewInput("v", paths[0], rpc, 4, 3)
    n = average_passes(ref, (paths[0], paths[1]), (paths[2], paths[3]), 2, 2.5, 0.0, tmp_path / "h.tif",
                       tmp_path / "c.tif", tmp_path / "s.tif", strip_rows=1)
    assert n == 11
    with rasterio.open(tmp_path / "h.tif") as ds:
        h = ds.read(1)
    expect = first_h + 1.0
    expect[0, 0] += 0.05
    expect[0, 1] = first_h[0, 1]
    expect[1, 0] = first_h[1, 0]
    assert np.allclose(h, expect, equal_nan=True)
    with rasterio.open(tmp_path / "c.tif") as ds:
        c = ds.read(1)
    assert c[0, 1] == pytest.approx(0.2) and c[1, 1] == pytest.approx(0.4) and np.isnan(c[2, 3])
    with rasterio.open(tmp_path / "s.tif") as ds:
        s = ds.read(1)
    assert s[1, 1] == pytest.approx(h[2, 2] - h[1, 1], abs=1e-5)  # the slope of the averaged heights


def test_the_fine_pass_weighs_where_the_surface_bends():
    y, x = np.mgrid[-6:7, -6:7].astype(float)
    plane = 100.0 + 0.7 * x - 0.3 * y  # (13, 13): a steep slope without curvature
    assert np.allclose(fine_weight(plane, 0.1), 0.0)
    bowl = 0.01 * (x ** 2 + y ** 2)  # Laplacian 0.04 m per pixel^2, also after a 3x3 mean
    assert np.allclose(fine_weight(bowl, 0.08), 0.25) and np.allclose(fine_weight(bowl, 0.02), 0.5)
    assert np.allclose(fine_weight(bowl, 0.0), 0.5)
    holed = bowl.copy()
    holed[6, 6] = np.nan
    w = fine_weight(holed, 0.02)  # (9, 9): no weight within two pixels of the hole
    assert (w[2:7, 2:7] == 0).all() and w[0, 0] == pytest.approx(0.5)


def test_upsample_must_be_a_small_factor():
    with pytest.raises(ConfigError, match="upsample"):
        InferConfig(upsample=0).validate()
    with pytest.raises(ConfigError, match="upsample"):
        InferConfig(upsample=5).validate()
    with pytest.raises(ConfigError, match="upsample_curvature_gsd"):
        InferConfig(upsample=2, upsample_curvature_gsd=-1.0).validate()


@pytest.mark.slow
def test_infer_with_an_upsampled_pass(scene_dir, tmp_path):
    torch.manual_seed(0)
    weights = save_weights(TSSatMVSNet(ModelConfig(planes=[16, 8, 4])).eval(), tmp_path / "w.pt")
    common = dict(weights=str(weights), tile=48, overlap=16, device="cpu", max_sources=1)
    run_infer([scene_dir], tmp_path / "one", InferConfig(**common))
    ticks = []
    run_infer([scene_dir], tmp_path / "two", InferConfig(**common, upsample=2, slope_maps=True),
              progress=lambda done, total: ticks.append((done, total)))
    assert ticks[-1][0] == ticks[-1][1] and ticks[-1][1] > 3 * 3  # both passes' tiles counted
    assert not (tmp_path / "two" / ".passes").exists()
    scene = load_scene(tmp_path / "two")
    for v in scene.views:
        with rasterio.open(scene.product_path("heights", v.id)) as ds:
            two = ds.read(1)
            assert (ds.width, ds.height) == (v.width, v.height) and ds.rpcs is not None
        with rasterio.open(load_scene(tmp_path / "one").product_path("heights", v.id)) as ds:
            one = ds.read(1)
        assert np.array_equal(np.isfinite(two), np.isfinite(one))  # valid where the first pass is
        assert not np.allclose(two[np.isfinite(two)], one[np.isfinite(one)])
        assert scene.product_path("slope", v.id).exists()
    info = json.loads((tmp_path / "two" / "scene.json").read_text())["info"]["infer"]["views"]
    assert all(r["tiles"] > 4 for r in info.values())
