"""The `images/<id>.rpc` files of synth, crop and adjust: GDAL reads them as the image's RPC.

GDAL takes `<image>.rpc` beside a GeoTIFF as that image's RPC, before the GeoTIFF tags, and
passes each value on as text. rasterio users such as rpcm (S2P's RPC reader) parse those
texts with float(), so a unit after a value ("383.5 pixels") breaks them.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import rasterio

from satpipe.geometry.rpc import RPCModel, read_rpc
from satpipe.io.scene import load_scene
from satpipe.io.whu_tlc import read_rpc_file
from satpipe.pipelines.adjust import AdjustConfig, run_adjust
from satpipe.pipelines.crop import CropConfig, run_crop
from satpipe.pipelines.synth import run_synth
from satpipe.synth.scene import SceneConfig

_SCALARS = {"LINE_OFF": "row_offset", "SAMP_OFF": "col_offset", "LAT_OFF": "lat_offset",
            "LONG_OFF": "lon_offset", "HEIGHT_OFF": "alt_offset", "LINE_SCALE": "row_scale",
            "SAMP_SCALE": "col_scale", "LAT_SCALE": "lat_scale", "LONG_SCALE": "lon_scale",
            "HEIGHT_SCALE": "alt_scale"}
_POLYS = {"LINE_NUM_COEFF": "row_num", "LINE_DEN_COEFF": "row_den",
          "SAMP_NUM_COEFF": "col_num", "SAMP_DEN_COEFF": "col_den"}


def assert_gdal_reads_the_sidecar_as(image: Path, model: RPCModel) -> None:
    """rasterio's RPC of `image` comes from its `.rpc` file and equals `model`, value for value."""
    sidecar = image.with_suffix(".rpc")
    with rasterio.open(image) as ds:
        files = [Path(f).resolve() for f in ds.files]
        tags = ds.tags(ns="RPC")
        rpcs = ds.rpcs
    assert sidecar.resolve() in files  # GDAL did pick the sidecar up
    for key, attr in _SCALARS.items():
        assert float(tags[key]) == getattr(model, attr), key  # float() as rpcm does: no units
    for key, attr in _POLYS.items():
        assert [float(v) for v in tags[key].split()] == list(getattr(model, attr)), key
    assert rpcs.line_off == model.row_offset and rpcs.samp_off == model.col_offset
    assert rpcs.height_scale == model.alt_scale and list(rpcs.samp_num_coeff) == list(model.col_num)


def _forward(model: RPCModel) -> dict:
    """The model's offsets, scales and forward polynomials (no inverse)."""
    d = model.to_dict()
    d.pop("inverse", None)
    return d


@pytest.fixture(scope="module")
def synth_scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("sidecar")
    config = SceneConfig(preset="hills", seed=3, size=160, views=3, pointing_error_px=1.5)
    return load_scene(run_synth(None, root / "scene", config).root), root


def test_synth_sidecar_is_the_images_rpc_for_gdal_and_our_readers(synth_scene):
    scene, _ = synth_scene
    for view in scene.views:
        model = view.rpc_model()
        image = Path(view.image)
        assert_gdal_reads_the_sidecar_as(image, model)
        assert _forward(read_rpc(image)) == _forward(model)  # GDAL passes the 90 forward values on
        from_text = RPCModel.from_dict(read_rpc_file(image.with_suffix(".rpc")))
        assert from_text.to_dict() == model.to_dict()
        assert read_rpc(image.with_suffix(".rpc")).to_dict() == model.to_dict()


def test_crop_and_adjust_sidecars_are_the_images_rpc_for_gdal(synth_scene):
    scene, root = synth_scene
    images = [Path(v.image) for v in scene.views]
    cropped = run_crop(images, root / "crop", CropConfig(window=(20, 20, 120, 120),
                                                          height_range=tuple(scene.height_range)))
    for view in cropped.views:
        assert_gdal_reads_the_sidecar_as(Path(view.image), view.rpc_model())
    adjusted = run_adjust(scene, root / "adjusted", AdjustConfig())
    for view in adjusted.views:
        image = Path(view.image)
        assert_gdal_reads_the_sidecar_as(image, view.rpc_model())
        assert _forward(read_rpc(image)) == _forward(view.rpc_model())
