"""How many height maps' views see each DSM cell: where a fused height can exist at all.

A height needs at least two views (the reference and a source), and the consistency check
asks for min_views + 1 height maps that see the point. Near the edges of a scene the views'
footprints part (a tilted view's footprint moves with the terrain height, and images are
rotated against the north-up grid), so the grid holds cells that fewer views see: those
stay empty by design, and completeness is only meaningful over the cells enough views see.

A view sees a cell that holds a height when its image holds the projection of the cell
centre at that height (pixel centres at -0.5 .. size - 0.5; occlusions are ignored). An
empty cell has no height: it gets the most views that see it at one height of the scene's
height range (where its terrain may lie), so the count never understates what could be
seen, and completeness over the seen cells never overstates. Each cell is decided alone, so the result does not depend on the tiling.
"""

from __future__ import annotations

import numpy as np

from satpipe.fusion.tiles import GridWindow
from satpipe.geometry.crs import wrap_longitude

#: pieces of the height range an empty cell's projection is followed along (RPCs are
#: nearly linear in height, so a few straight pieces follow the curve closely)
HEIGHT_PIECES = 4


def _inside(col: np.ndarray, row: np.ndarray, width: int, height: int) -> np.ndarray:
    """(N,) bool: image points (pixel-centre convention) on the image; NaN is outside."""
    return (col >= -0.5) & (col < width - 0.5) & (row >= -0.5) & (row < height - 0.5)


def _segment_on_image(c0: np.ndarray, r0: np.ndarray, c1: np.ndarray, r1: np.ndarray, width: int,
                      height: int) -> tuple[np.ndarray, np.ndarray]:
    """(t_lo, t_hi), each (N,): the part [t_lo, t_hi] of the segments (c0, r0) + t ((c1, r1) - (c0, r0)),
    t in [0, 1], that lies on the image (Liang-Barsky clipping); t_lo > t_hi where none does."""
    t_lo = np.zeros(c0.shape)
    t_hi = np.ones(c0.shape)
    for p0, p1, size in ((c0, c1, width), (r0, r1, height)):
        lo, hi = -0.5, size - 0.5
        d = p1 - p0
        flat = np.abs(d) < 1e-12
        with np.errstate(divide="ignore", invalid="ignore"):
            ta = np.where(flat, -np.inf, (lo - p0) / d)
            tb = np.where(flat, np.inf, (hi - p0) / d)
        t_lo = np.maximum(t_lo, np.minimum(ta, tb))
        t_hi = np.minimum(t_hi, np.maximum(ta, tb))
        t_hi = np.where(flat & ~((p0 >= lo) & (p0 < hi)), -np.inf, t_hi)  # parallel and outside
    bad = ~(np.isfinite(c0) & np.isfinite(r0) & np.isfinite(c1) & np.isfinite(r1))
    return t_lo, np.where(bad, -np.inf, t_hi)


def _most_at_one_height(t_lo: np.ndarray, t_hi: np.ndarray) -> np.ndarray:
    """(K,) the most intervals [t_lo, t_hi] (V, K) that share one t: the most views seeing a cell at one height."""
    best = np.zeros(t_lo.shape[1], dtype=np.int64)
    for j in range(t_lo.shape[0]):  # the most-shared t can be taken at some interval's start
        start = t_lo[j]
        holds = (t_lo <= start) & (start <= t_hi)  # (V, K)
        best = np.maximum(best, np.where(start <= t_hi[j], holds.sum(axis=0), 0))
    return best


def views_seeing(plan, window: GridWindow, height: np.ndarray) -> np.ndarray:
    """(rows, cols) uint8: height maps whose view sees each cell of `window`.

    height: (rows, cols) fused heights of the window, NaN where a cell is empty; an empty
    cell gets the most views that see it at one height of the terrain range.
    """
    x, y = plan.grid.cell_centres(window)  # (rows, cols) each
    has = np.isfinite(height)
    empty = ~has
    lo, hi = plan.terrain_range or (plan.hmin, plan.hmax)
    levels = np.linspace(lo, hi, HEIGHT_PIECES + 1)
    count = np.zeros(window.shape, dtype=np.int64)
    n_empty = int(empty.sum())
    # per piece of the height range, the part of it where each view sees each empty cell
    t_lo = np.full((HEIGHT_PIECES, len(plan.maps), n_empty), np.inf)  # (pieces, views, K)
    t_hi = np.full((HEIGHT_PIECES, len(plan.maps), n_empty), -np.inf)
    lon0, lat = plan.transformer.to_lonlat(x, y)  # once: each view only re-wraps the longitudes
    for k, m in enumerate(plan.maps):
        rpc = m.rpc_model()
        lon = wrap_longitude(lon0, rpc.lon_offset)
        with np.errstate(invalid="ignore", over="ignore"):
            if has.any():
                c, r = rpc.projection(lon[has], lat[has], height[has].astype(np.float64))
                count[has] += _inside(c, r, m.width, m.height)
            if n_empty:
                le, la = lon[empty], lat[empty]  # (K,)
                c_prev, r_prev = rpc.projection(le, la, np.full(le.shape, levels[0]))
                for piece, h in enumerate(levels[1:]):
                    c, r = rpc.projection(le, la, np.full(le.shape, h))
                    t_lo[piece, k], t_hi[piece, k] = _segment_on_image(c_prev, r_prev, c, r, m.width, m.height)
                    c_prev, r_prev = c, r
    if n_empty:
        count[empty] = np.max([_most_at_one_height(a, b) for a, b in zip(t_lo, t_hi)], axis=0)
    return np.minimum(count, 255).astype(np.uint8)
