"""One DSM tile, start to finish: points -> outlier removal -> cells -> small holes filled -> views.

`fuse_tile(plan, tile)` is an independent task: it reads only the height-map windows the
tile needs and leaves its core's rasters (and points, when a point cloud is asked for) in
one .npz file under plan.work_dir, returning a small report; `assemble` gathers them.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from satpipe.fusion.coverage import views_seeing
from satpipe.fusion.holes import fill_small_holes
from satpipe.fusion.rasterize import rasterize
from satpipe.fusion.tile_points import tile_points
from satpipe.fusion.tiles import Tile
from satpipe.io.atomic import atomic_path
from satpipe.io.pointcloud import outlier_mask

log = logging.getLogger(__name__)

STAT_KEYS = ("valid_pixels", "removed_confidence", "removed_consistency", "removed_outliers", "kept_points")


@dataclass
class TileReport:
    """What a tile produced: its file (its core's rasters, even without a point) and its filter counts."""

    index: int
    path: Path | None
    stats: dict[str, int]


def fuse_tile(plan, tile: Tile) -> TileReport:
    """Fuse the points that land in `tile` into its core's height, count, spread, filled-mask and views rasters."""
    cfg = plan.config
    pts = tile_points(plan, tile)
    stats = dict(pts.stats)
    if len(pts.x) and cfg.outliers != "none":
        tested = pts.filter_points()  # (N, 3)
        keep = np.isfinite(tested).all(axis=1)
        keep[keep] = outlier_mask(tested[keep], cfg.outliers, neighbors=cfg.outlier_neighbors,
                                  std_ratio=cfg.outlier_std_ratio,
                                  radius=cfg.outlier_radius_cells * plan.grid.resolution,
                                  min_points=cfg.outlier_min_points)
        stats["removed_outliers"] = int((pts.core & ~keep).sum())
        pts = pts.subset(keep)
    else:
        stats["removed_outliers"] = 0
    stats["kept_points"] = int(pts.core.sum())
    core = tile.core.slices(inside=tile.outer)
    if stats["kept_points"]:
        cells = rasterize(plan.grid, tile.outer, pts.x, pts.y, pts.z, aggregate=cfg.aggregate,
                          gaussian_sigma=cfg.gaussian_sigma_cells, gaussian_radius=cfg.gaussian_radius_cells)
        height, filled = fill_small_holes(cells.height, cfg.fill_holes, tile.open_sides)
        arrays = dict(height=height[core], count=cells.count[core], std=cells.std[core], filled=filled[core])
    else:  # an empty tile still says which views see its cells
        shape = tile.core.shape
        arrays = dict(height=np.full(shape, np.nan, np.float32), count=np.zeros(shape, np.int64),
                      std=np.full(shape, np.nan, np.float32), filled=np.zeros(shape, bool))
    arrays["views"] = views_seeing(plan, tile.core, arrays["height"])
    if cfg.points != "none":
        c = pts.core
        arrays.update(x=pts.x[c], y=pts.y[c], z=pts.z[c], view=pts.view[c])
    path = Path(plan.work_dir) / f"tile_{tile.index:06d}.npz"
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
    log.debug("tile %d: %s", tile.index, stats)
    return TileReport(tile.index, path, stats)
