"""The out-of-memory guard of `satpipe infer`: tile estimate, shrinking, a clear error."""

import subprocess
import sys

import pytest
import torch

from satpipe.errors import ResourceError
from satpipe.mvs.memory import MIB, SAFETY, fit_tile, stage_voxels, tile_peak_bytes
from satpipe.mvs.model import ModelConfig, TSSatMVSNet
from satpipe.mvs.weights_file import save_weights
from satpipe.pipelines.infer import InferConfig, run_infer
from tests.mvs_testkit import write_scene_folder


def test_estimate_grows_with_tile_planes_and_views():
    assert stage_voxels(512, 512, [64, 32, 8]) == 8 * 512 * 512  # stages 2 and 3 are the largest
    assert stage_voxels(512, 512, [64, 8, 4]) == 4 * 512 * 512
    base = tile_peak_bytes(512, 512, [64, 32, 8], [600 * 600] * 2)
    assert tile_peak_bytes(1024, 1024, [64, 32, 8], [1100 * 1100] * 2) > 3 * base
    assert tile_peak_bytes(512, 512, [64, 32, 16], [600 * 600] * 2) > base
    assert tile_peak_bytes(512, 512, [64, 32, 8], [600 * 600] * 3) > base


def test_fit_tile_keeps_shrinks_or_refuses():
    def needed(tile):
        return tile * tile * 1000.0

    keep = fit_tile(512, needed, 1e12)
    assert keep.tile == 512 and keep.shrunk_from is None
    fit = fit_tile(512, needed, SAFETY * needed(300))  # 512 and 384 do not fit, 288 does
    assert fit.shrunk_from == 512 and fit.tile == 288 and fit.tile % 16 == 0
    assert fit.needed_bytes <= fit.available_bytes
    with pytest.raises(ResourceError, match=r"a 512-pixel tile needs about \d+ MiB.*only 1 MiB"):
        fit_tile(512, needed, 1 * MIB, path="images/v0.tif")


@pytest.fixture(scope="module")
def scene_and_weights(tmp_path_factory):
    folder = tmp_path_factory.mktemp("mem_scene")
    write_scene_folder(folder, size=80)
    torch.manual_seed(0)
    weights = save_weights(TSSatMVSNet(ModelConfig(planes=[16, 8, 4])).eval(), tmp_path_factory.mktemp("w") / "w.pt")
    return folder, weights


def test_infer_refuses_a_tile_that_cannot_fit(scene_and_weights, tmp_path):
    folder, weights = scene_and_weights
    cfg = InferConfig(weights=str(weights), tile=64, overlap=16, device="cpu", memory_gib=0.01,
                      range_prepass=0)
    with pytest.raises(ResourceError, match="64-pixel tile needs about"):
        run_infer([folder], tmp_path / "o", cfg)
    assert not (tmp_path / "o" / "scene.json").exists()
    toml = tmp_path / "infer.toml"
    toml.write_text("memory_gib = 0.01\nrange_prepass = 0\n")
    res = subprocess.run([sys.executable, "-m", "satpipe.cli", "infer", str(folder), "--out", str(tmp_path / "c"),
                          "--weights", str(weights), "--tile", "64", "--overlap", "16", "--device", "cpu", "--config", str(toml)],
                         capture_output=True, text=True)
    assert res.returncode == 1 and "Traceback" not in res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "64-pixel tile needs about" in lines[0] and "MiB are available" in lines[0]


def test_infer_reads_every_image_with_a_capped_gdal_cache(scene_and_weights, tmp_path, monkeypatch):
    """The image check, the coarse pass and the tiles read under GDAL_CACHEMAX = GDAL_CACHE_MB.

    GDAL's default cache (5 % of the RAM) keeps every block read until it is full, so the
    views read in full would make peak memory grow with the image size (docs/benchmarks.md,
    infer run 4: 1.10-1.12x for 16x the pixels before the cap, 1.02x after).
    """
    import rasterio.env

    import satpipe.mvs.inference as inference
    from satpipe.io.raster import GDAL_CACHE_MB

    seen = []
    original = inference.open_raster

    def recording_open(path):
        seen.append(rasterio.env.getenv().get("GDAL_CACHEMAX") if rasterio.env.hasenv() else None)
        return original(path)

    monkeypatch.setattr(inference, "open_raster", recording_open)
    folder, weights = scene_and_weights
    run_infer([folder], tmp_path / "o", InferConfig(weights=str(weights), tile=64, overlap=16, device="cpu"))
    assert len(seen) >= 3 and all(v == GDAL_CACHE_MB for v in seen), seen
