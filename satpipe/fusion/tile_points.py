"""The 3-D points of one DSM tile, streamed from the height maps, with what each filter removed.

For a tile, each height map is read only in the window that can see the tile's ground
(the tile's outline with margin, projected at every height of the maps' range). Its valid
pixels are localized at their heights (float64), moved to the DSM CRS, and kept when they
land in the tile (core or margin); then the confidence and consistency filters run (on the
heights before refinement where the maps carry them: the refiner decides a kept pixel's
height, not whether it is kept).
Statistics count only the points landing in the core, so summing over tiles counts every
point once.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from satpipe.fusion.consistency import passes_consistency, view_agreement
from satpipe.fusion.tiles import Tile
from satpipe.geometry.footprint import densify_ring, image_window, window_intersection

#: extra pixels read around each window, for bilinear neighbours and rounding
WINDOW_PAD_PX = 3


@dataclass
class TilePoints:
    """Points of a tile's outer window (core and margin)."""

    x: np.ndarray  # (N,) float64, CRS metres
    y: np.ndarray  # (N,) float64
    z: np.ndarray  # (N,) float64, ellipsoidal metres
    view: np.ndarray  # (N,) int32, index into plan.view_ids
    core: np.ndarray  # (N,) bool, True for points in the tile's core
    stats: dict[str, int] = field(default_factory=dict)
    #: (N, 3) x, y, z of the points at the heights the filters read (before refinement; else x, y, z)
    check: np.ndarray | None = None

    def subset(self, keep: np.ndarray) -> "TilePoints":
        return TilePoints(self.x[keep], self.y[keep], self.z[keep], self.view[keep], self.core[keep], self.stats,
                          None if self.check is None else self.check[keep])

    def filter_points(self) -> np.ndarray:
        """(N, 3) the points the outlier filter tests."""
        return np.stack([self.x, self.y, self.z], axis=1) if self.check is None else self.check


def _windows(plan, tile: Tile) -> dict[int, object]:
    """map position -> HeightWindow of that map covering the tile (maps that cannot see it are left out)."""
    xmin, ymin, xmax, ymax = plan.grid.bounds(tile.outer)
    box = densify_ring([(xmin, ymin), (xmax, ymin), (xmax, ymax), (xmin, ymax)], 8)  # (32, 2)
    pad = WINDOW_PAD_PX + math.ceil(plan.thresholds.max_reprojection_px)
    out = {}
    for k, m in enumerate(plan.maps):
        rpc = m.rpc_model()
        lon, lat = plan.transformer.to_lonlat(box[:, 0], box[:, 1], lon_centre=rpc.lon_offset)
        ring = np.stack([lon, lat], axis=-1)
        window = window_intersection(image_window(rpc, ring, plan.hmin, plan.hmax, pad), m.width, m.height)
        if window is not None:
            out[k] = m.read(window)
    return out


def tile_points(plan, tile: Tile) -> TilePoints:
    """Localized, filtered points of every height map that land in the tile's outer window."""
    windows = _windows(plan, tile)
    thr = plan.thresholds
    stats = dict(valid_pixels=0, removed_confidence=0, removed_consistency=0)
    parts = []
    checks: list[np.ndarray] = []  # (n, 3) per part: the points at the filters' heights
    checked = any(w.check_heights is not None for w in windows.values())
    for k, win in windows.items():
        rows_i, cols_i = np.nonzero(np.isfinite(win.heights))
        if rows_i.size == 0:
            continue
        col = (cols_i + win.x0).astype(np.float64)  # (N,) image coordinates
        row = (rows_i + win.y0).astype(np.float64)
        h = win.heights[rows_i, cols_i]
        lon, lat = win.rpc.localization(col, row, h, on_fail="nan")
        x, y = plan.transformer.to_crs(lon, lat)
        gc, gr = plan.grid.cell_of(x, y)
        o = tile.outer
        inside = np.isfinite(x) & (gc >= o.col0) & (gc < o.col0 + o.cols) & (gr >= o.row0) & (gr < o.row0 + o.rows)
        c = tile.core
        core = (gc >= c.col0) & (gc < c.col0 + c.cols) & (gr >= c.row0) & (gr < c.row0 + c.rows)
        sel = np.flatnonzero(inside)
        stats["valid_pixels"] += int(core[sel].sum())
        if win.confidence is not None and plan.config.min_confidence is not None:
            conf = win.confidence[rows_i[sel], cols_i[sel]]
            good = conf >= plan.config.min_confidence  # NaN confidence fails
            stats["removed_confidence"] += int((core[sel] & ~good).sum())
            sel = sel[good]
        if win.check_heights is None:
            hc, lonc, latc = h[sel], lon[sel], lat[sel]
        else:  # the filters read the heights before refinement: localize the pixels at those
            hc = win.check_heights[rows_i[sel], cols_i[sel]]
            lonc, latc = win.rpc.localization(col[sel], row[sel], hc, on_fail="nan")
        if thr.min_views > 0 and sel.size:
            others = [w.for_checks() for j, w in windows.items() if j != k]
            agree, votes = view_agreement(win.rpc, col[sel], row[sel], hc, lonc, latc, others, thr)
            good = passes_consistency(agree, votes, thr)
            stats["removed_consistency"] += int((core[sel] & ~good).sum())
            sel, hc, lonc, latc = sel[good], hc[good], lonc[good], latc[good]
        view = np.full(sel.size, plan.maps[k].view_index, dtype=np.int32)
        if checked:
            xc, yc = (x[sel], y[sel]) if win.check_heights is None else plan.transformer.to_crs(lonc, latc)
            checks.append(np.stack([xc, yc, hc], axis=1))
        parts.append((x[sel], y[sel], h[sel], view, core[sel]))
    if not parts:
        empty = np.zeros(0)
        return TilePoints(empty, empty, empty, np.zeros(0, np.int32), np.zeros(0, bool), stats)
    x, y, z, view, core = (np.concatenate(p) for p in zip(*parts))
    return TilePoints(x, y, z, view, core, stats, np.concatenate(checks) if checked else None)
