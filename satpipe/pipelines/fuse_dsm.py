"""The fuse-dsm stage: a scene's per-view height maps -> GeoTIFF DSM (+ count, spread, points).

`run_fuse_dsm(scene_dir, outdir, config)` plans the fusion (satpipe.fusion.plan), runs
`fuse_tile` on every DSM tile through the configured executor (serial or Dask), assembles
the products, saves config.toml and writes outdir/scene.json last. The output scene is the
input scene (paths re-rooted) with products dsm, dsm_count, dsm_std, dsm_views,
dsm_filled_mask (with hole filling) and points (when asked) added, and the filter counts in
info["fuse_dsm"]. Completeness is given over the whole grid and over the cells that enough
views see for a height to pass the consistency check (`completeness_seen`).
"""

from __future__ import annotations

import functools
import logging
import os
from pathlib import Path
from typing import Any, Callable

from satpipe.config import save_config, to_dict
from satpipe.fusion.assemble import assemble
from satpipe.fusion.config import FuseDsmConfig
from satpipe.fusion.fuse_tile import fuse_tile
from satpipe.fusion.plan import plan_fusion
from satpipe.io.atomic import prepare_output_dir, remove_tree
from satpipe.io.scene import Scene, load_scene, save_scene
from satpipe.pipelines.executor import make_executor

log = logging.getLogger(__name__)

__all__ = ["FuseDsmConfig", "run_fuse_dsm"]

#: hidden folder of the tiles' intermediate results, removed at the end
WORK_DIR = ".fuse-dsm-tiles"


def _run_tile(plan, index: int):
    return fuse_tile(plan, plan.tiles[index])


def run_fuse_dsm(inputs: str | os.PathLike | Scene, outdir: str | os.PathLike,
                 config: FuseDsmConfig | None = None, *,
                 progress: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """Fuse the height maps of scene `inputs` (a folder or a loaded Scene) into `outdir`.

    Returns the manifest: products (paths relative to outdir), CRS, grid, filter counts.
    progress(done, total) is called as DSM tiles finish.
    """
    config = config or FuseDsmConfig()
    config.validate()
    scene = inputs if isinstance(inputs, Scene) else load_scene(inputs)
    outdir = prepare_output_dir(outdir, overwrite=config.overwrite)
    work = outdir / WORK_DIR
    remove_tree(work)
    work.mkdir(parents=True)
    try:
        plan = plan_fusion(scene, config, work)
        with make_executor(config.scheduler) as executor:
            finished = [0]

            def tick(_index: int, _report) -> None:
                finished[0] += 1
                if progress is not None:
                    progress(finished[0], len(plan.tiles))

            reports = executor.map(functools.partial(_run_tile, plan), range(len(plan.tiles)), on_done=tick)
        result = assemble(plan, reports, outdir, overwrite=config.overwrite)
    finally:
        remove_tree(work)
    try:
        save_config(config, outdir / "config.toml")
        grid = plan.grid
        manifest = {
            "products": result["products"],
            "crs": f"EPSG:{plan.epsg}" if plan.epsg else grid.crs_wkt,
            "resolution": grid.resolution,
            "grid": {"x_min": grid.x_min, "y_max": grid.y_max, "width": grid.width, "height": grid.height},
            "nodata": -9999.0,
            "heights": "WGS84 ellipsoidal metres",
            "views": [plan.view_ids[m.view_index] for m in plan.maps],
            "min_views": plan.thresholds.min_views,
            "max_height_diff_m": plan.thresholds.max_height_diff_m,
            "gsd": plan.gsd,
            "tiles": len(plan.tiles),
            "stats": result["stats"],
            "n_points": result["stats"]["kept_points"],
            "completeness": result["valid_cells"] / (grid.width * grid.height),
            "seen_cells": result["seen_cells"],
            "completeness_seen": (result["valid_seen_cells"] / result["seen_cells"]) if result["seen_cells"] else None,
            "config": to_dict(config),
        }
        out = Scene(views=scene.views, aoi=scene.aoi, height_range=scene.height_range, gsd=scene.gsd,
                    products=_products(scene, outdir, result["products"]),
                    info={**scene.info, "fuse_dsm": {k: v for k, v in manifest.items() if k != "products"}},
                    root=outdir)
        save_scene(out, outdir)
    except BaseException:  # no DSM without its scene.json
        for name in result["products"].values():
            (outdir / name).unlink(missing_ok=True)
        raise
    return manifest


def _products(scene: Scene, outdir: Path, new: dict[str, str]) -> dict[str, Any]:
    """The input scene's products (as absolute paths, re-rooted by save_scene) plus the new ones."""
    root = scene.root or Path(".")
    products: dict[str, Any] = {}
    for name, entry in (scene.products or {}).items():
        if isinstance(entry, dict):
            products[name] = {k: str((root / p).resolve()) for k, p in entry.items()}
        else:
            products[name] = str((root / entry).resolve())
    products.update({name: str((outdir / p).resolve()) for name, p in new.items()})
    return products
