"""Gather the tiles' results into the DSM rasters and the point cloud, one tile in memory at a time.

Products (in `outdir`): dsm.tif (float32 heights), dsm_count.tif (uint16 points per cell,
saturating at 65535), dsm_std.tif (float32 spread of the heights in each cell), dsm_views.tif
(uint8 height maps whose view sees the cell, satpipe.fusion.coverage), dsm_filled_mask.tif
(uint8, 1 where a hole was filled; only with hole filling) and points.<las|laz|ply> when asked. Rasters are Cloud-Optimized GeoTIFFs in the DSM CRS; heights
are WGS84 ellipsoidal metres with nodata -9999. Nothing appears under its final name
unless every tile succeeded and at least one point survived.
"""

from __future__ import annotations

import contextlib
import logging
from pathlib import Path
from typing import Iterable

import numpy as np

from satpipe.errors import GeometryError
from satpipe.fusion.fuse_tile import STAT_KEYS, TileReport
from satpipe.io.dsm import StagedRaster
from satpipe.io.pointcloud import PointWriter
from satpipe.io.raster import limited_gdal_cache

log = logging.getLogger(__name__)

NODATA = -9999.0
HEIGHT_TAGS = {"VERTICAL_DATUM": "WGS84 ellipsoid", "HEIGHT_UNITS": "metre", "AREA_OR_POINT": "Area"}


def total_stats(reports: Iterable[TileReport]) -> dict[str, int]:
    """Filter counts summed over tiles."""
    total = dict.fromkeys(STAT_KEYS, 0)
    for r in reports:
        for k in STAT_KEYS:
            total[k] += int(r.stats.get(k, 0))
    return total


def _rasters(plan, outdir: Path) -> dict[str, StagedRaster]:
    grid = plan.grid
    common = dict(width=grid.width, height=grid.height, crs=grid.crs_wkt, transform=grid.transform)
    out = {
        "dsm": StagedRaster(outdir / "dsm.tif", dtype="float32", nodata=NODATA, units="metre",
                            description="height above the WGS84 ellipsoid (m)", tags=HEIGHT_TAGS, **common),
        "dsm_count": StagedRaster(outdir / "dsm_count.tif", dtype="uint16", nodata=None,
                                  description="points per cell", overview_resampling="NEAREST", **common),
        "dsm_std": StagedRaster(outdir / "dsm_std.tif", dtype="float32", nodata=NODATA, units="metre",
                                description="standard deviation of the heights in the cell (m)", **common),
        "dsm_views": StagedRaster(outdir / "dsm_views.tif", dtype="uint8", nodata=None,
                                  description="height maps whose view sees the cell",
                                  overview_resampling="NEAREST", **common),
    }
    if plan.config.fill_holes > 0:
        out["dsm_filled_mask"] = StagedRaster(outdir / "dsm_filled_mask.tif", dtype="uint8", nodata=None,
                                              description="1 where a hole was filled",
                                              overview_resampling="NEAREST", **common)
    return out


def assemble(plan, reports: list[TileReport], outdir: str | Path, *, overwrite: bool = False) -> dict:
    """Write the products from the tile reports.

    Returns {"products": {name: file name}, "stats": filter counts, "valid_cells": DSM cells with a height,
    "seen_cells": cells that enough views see to pass the consistency check (min_views + 1),
    "valid_seen_cells": those of them with a height}.
    """
    outdir = Path(outdir)
    stats = total_stats(reports)
    if stats["kept_points"] == 0:
        raise GeometryError(
            f"no point survived the filters ({stats['valid_pixels']} valid pixels in the DSM area, "
            f"{stats['removed_confidence']} removed by confidence, {stats['removed_consistency']} by the "
            f"multi-view consistency, {stats['removed_outliers']} as outliers): do the views overlap, "
            "and are the thresholds sensible?", outdir)
    cfg = plan.config
    published: list[Path] = []  # removed again if a later product fails: no DSM without its companions
    try:
        with contextlib.ExitStack() as stack:
            stack.enter_context(limited_gdal_cache())
            rasters = _rasters(plan, outdir)
            for r in rasters.values():
                stack.callback(r.discard)
            writer = None
            valid_cells = seen_cells = valid_seen_cells = 0
            enough_views = plan.thresholds.min_views + 1
            if cfg.points != "none":
                origin = (plan.grid.x_min, plan.grid.y_max, plan.hmin)
                writer = stack.enter_context(PointWriter(outdir / f"points.{cfg.points}", cfg.points,
                                                         plan.transformer.crs, origin, overwrite=overwrite))
            for report in sorted(reports, key=lambda r: r.index):
                if report.path is None:
                    continue
                core = plan.tiles[report.index].core
                with np.load(report.path) as data:
                    has_height = np.isfinite(data["height"])
                    height = np.where(has_height, data["height"], NODATA)
                    seen = data["views"] >= enough_views
                    valid_cells += int(has_height.sum())
                    seen_cells += int(seen.sum())
                    valid_seen_cells += int((seen & has_height).sum())
                    std = np.where(np.isfinite(data["std"]), data["std"], NODATA)
                    rasters["dsm"].write(height.astype(np.float32), core.row0, core.col0)
                    rasters["dsm_count"].write(np.minimum(data["count"], 65535).astype(np.uint16), core.row0, core.col0)
                    rasters["dsm_std"].write(std.astype(np.float32), core.row0, core.col0)
                    rasters["dsm_views"].write(data["views"], core.row0, core.col0)
                    if "dsm_filled_mask" in rasters:
                        rasters["dsm_filled_mask"].write(data["filled"].astype(np.uint8), core.row0, core.col0)
                    if writer is not None:
                        writer.write(data["x"], data["y"], data["z"], data["view"])
            products = {}
            for name, r in rasters.items():
                r.publish(overwrite=overwrite)
                published.append(r.path)
                products[name] = r.path.name
            if writer is not None:
                products["points"] = writer.path.name
    except BaseException:
        for path in published:
            path.unlink(missing_ok=True)
        raise
    log.info("points: %d valid, %d removed by confidence, %d by consistency, %d as outliers, %d kept",
             stats["valid_pixels"], stats["removed_confidence"], stats["removed_consistency"],
             stats["removed_outliers"], stats["kept_points"])
    return {"products": products, "stats": stats, "valid_cells": valid_cells, "seen_cells": seen_cells,
            "valid_seen_cells": valid_seen_cells}
