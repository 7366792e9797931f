"""Which views truly see each ground-truth DSM cell, occlusions included.

A view sees a cell when the point projects inside the image and the line of sight through
it (the cell centre at the terrain's height there, projected by the view's true RPC) meets
no terrain above it first, farther than `tolerance_cells` from the point. A ray that only
grazes the point, as at a crest, and stops lower down has seen it; a ray that meets no
terrain at all came in through the grid's side, with nothing known above the point, and
counts as not seeing it.
A cell behind a wall, a ridge or a gorge's rim, or on a slope facing away steeper than the
view, is hidden: the ray through it stops on something else first.

The count of such views is the ground truth of "where stereo can reach": a cell fewer than
two views see has no second look, whatever the method, so completeness on synthetic scenes
is measured over the cells two or more views see (`gt/visible_views.tif`, satpipe evaluate
--mask ... --mask-min 2). Unlike fuse-dsm's dsm_views.tif, which counts the views whose
footprint covers a cell at its fused height, it knows about occlusions and depends on no
tool's output.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from pyproj import Transformer

from satpipe.errors import GeometryError
from satpipe.geometry.rpc import RPCModel
from satpipe.synth.render import HeightGrid, LineOfSightTracer, RenderSettings

#: cells traced at once (bounds the memory of the marching state and of the coordinates)
_BATCH = 1 << 16


def cells_seen(tracer: LineOfSightTracer, rows: np.ndarray, cols: np.ndarray, lon: np.ndarray,
               lat: np.ndarray, tolerance_cells: float = 0.5) -> np.ndarray:
    """(N,) bool: whether the view of `tracer` sees the grid cells (rows, cols) (N,) ints.

    lon, lat: (N,) the cells' centres (the same for every view, so computed once by the caller).
    """
    grid = tracer.grid
    z = grid.heights[rows, cols]
    col, row = tracer.rpc.projection(lon, lat, z)
    inside = (col >= -0.5) & (col <= tracer.width - 0.5) & (row >= -0.5) & (row <= tracer.height - 0.5)
    seen = np.zeros(z.size, dtype=bool)
    where = np.flatnonzero(inside)
    idx, ci, ri, h = tracer.first_hits(col[where], row[where])
    hit = where[idx]
    away = np.sqrt(((ci - cols[hit]) * grid.cell) ** 2 + ((ri - rows[hit]) * grid.cell) ** 2 + (h - z[hit]) ** 2)
    # hidden: the ray stops on terrain above the point, beyond the tolerance; a ray that only
    # grazes the point (a crest) and stops farther down saw it
    seen[hit] = (h <= z[hit]) | (away <= tolerance_cells * grid.cell)
    return seen


def visible_view_count(grid: HeightGrid, window: tuple[int, int, int, int],
                       views: Sequence[tuple[RPCModel, int, int]], *, settings: RenderSettings | None = None,
                       height_range: tuple[float, float] | None = None,
                       tolerance_cells: float = 0.5) -> np.ndarray:
    """(rows, cols) uint8: how many of `views` see each cell of the grid window.

    window: (row0, col0, rows, cols) of the grid; views: (true RPC, width, height) of each
    image, the RPC the view was rendered with (not one with injected pointing errors).
    The window is traced in blocks of rows, so memory does not grow with its size.
    """
    r0, c0, nr, nc = window
    count = np.zeros((nr, nc), dtype=np.uint8)
    if not (r0 >= 0 and c0 >= 0 and r0 + nr <= grid.heights.shape[0] and c0 + nc <= grid.heights.shape[1]):
        raise GeometryError(f"window {window} reaches beyond the {grid.heights.shape} height grid")
    if count.size == 0:
        return count
    tracers = [LineOfSightTracer(rpc, width, height, grid, settings=settings, height_range=height_range)
               for rpc, width, height in views]
    to_lonlat = Transformer.from_crs(f"EPSG:{grid.epsg}", "EPSG:4326", always_xy=True)
    block = max(1, _BATCH // nc)  # rows per block
    for b0 in range(0, nr, block):
        rows, cols = np.mgrid[r0 + b0:r0 + min(b0 + block, nr), c0:c0 + nc]
        rows, cols = rows.ravel(), cols.ravel()
        lon, lat = (np.asarray(a) for a in to_lonlat.transform(*grid.xy(rows, cols)))
        for tracer in tracers:
            seen = cells_seen(tracer, rows, cols, lon, lat, tolerance_cells)
            count[b0:b0 + len(rows) // nc] += seen.reshape(-1, nc).astype(np.uint8)
    return count
