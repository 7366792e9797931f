"""Fusion of refined heights whose filters read the heights before refinement (products unrefined_heights)."""

import shutil

import numpy as np
import rasterio

from satpipe.io.raster import write_raster
from satpipe.io.scene import load_scene, save_scene
from satpipe.pipelines.fuse_dsm import FuseDsmConfig, run_fuse_dsm
from test_fuse_synthetic import make_scene


def _refined_scene(tmp_path):
    """Exact height maps as the unrefined ones; the 'refined' v0 raised by 2 m over a block
    (more than the consistency test lets through at 0.5 m GSD: 3 GSD = 1.5 m)."""
    folder, _ = make_scene(tmp_path / "scene", size=112)
    scene = load_scene(folder)
    shutil.copytree(folder / "heights", folder / "unrefined_heights")
    with rasterio.open(folder / "heights" / "v0.tif") as ds:
        h, rpc = ds.read(1), ds.rpcs
    h[40:70, 40:70] += 2.0
    write_raster(folder / "heights" / "v0.tif", h, nodata=-9999.0)
    with rasterio.open(folder / "heights" / "v0.tif", "r+") as ds:
        ds.rpcs = rpc
    scene.products["unrefined_heights"] = {v.id: f"unrefined_heights/{v.id}.tif" for v in scene.views}
    save_scene(scene, folder)
    return folder


def test_the_filters_read_the_unrefined_heights_and_the_refined_ones_are_fused(tmp_path):
    folder = _refined_scene(tmp_path)
    common = dict(aggregate="mean", outliers="radius")
    checked = run_fuse_dsm(folder, tmp_path / "checked", FuseDsmConfig(**common))
    raw = run_fuse_dsm(folder, tmp_path / "raw", FuseDsmConfig(check_unrefined=False, **common))
    scene = load_scene(folder)
    scene.products["heights"] = scene.products.pop("unrefined_heights")
    save_scene(scene, folder)
    exact = run_fuse_dsm(folder, tmp_path / "exact", FuseDsmConfig(**common))
    # the same pixels pass as with the exact maps; tested on the raised heights, the block fails
    assert checked["stats"] == exact["stats"]
    assert raw["stats"]["removed_consistency"] > exact["stats"]["removed_consistency"] + 300
    with rasterio.open(tmp_path / "checked" / "dsm.tif") as a, rasterio.open(tmp_path / "exact" / "dsm.tif") as b:
        fused, truth = a.read(1, masked=True), b.read(1, masked=True)
    assert (fused.mask == truth.mask).all()
    lifted = (fused - truth).filled(0.0)
    # the raised block is in the DSM (its points land a little aside, so a few cells lose a higher neighbour)
    assert lifted.max() > 0.5 and (lifted > 0.1).sum() > 5 * (lifted < -0.1).sum()
