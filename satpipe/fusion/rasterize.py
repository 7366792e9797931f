"""3-D points -> DSM cells: per-cell height (median, mean, max or Gaussian-weighted), count, spread.

Each point falls in exactly one cell (satpipe.fusion.tiles.DSMGrid.cell_of). The count and
the spread (population standard deviation) always describe the points inside the cell.
The Gaussian aggregate gives a cell that holds at least one point the weighted mean of the
points in its neighbourhood of `radius` cells, with weights exp(-d² / 2σ²) from each point
to the cell centre; cells without points stay empty, so the count and the height agree.

The median and the mean are taken of heights moved to the cell centre (`centre`): a point
lies anywhere in its cell, and on a slope its height differs from the centre's by the
slope times its offset. The offsets follow the beat between the views' pixel grids and
the DSM grid, so without the move a sloped DSM shows that beat as faint stripes (moiré)
in a hillshade. Each point is moved along the gradient of a first median (or mean) DSM.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from satpipe.errors import ConfigError
from satpipe.fusion.tiles import DSMGrid, GridWindow

AGGREGATES = ("median", "mean", "max", "gaussian")


@dataclass
class CellRasters:
    """Rasters of one grid window; NaN where a cell holds no point."""

    height: np.ndarray  # (rows, cols) float32
    count: np.ndarray  # (rows, cols) int64
    std: np.ndarray  # (rows, cols) float32


def rasterize(grid: DSMGrid, window: GridWindow, x: np.ndarray, y: np.ndarray, z: np.ndarray, *,
              aggregate: str = "median", gaussian_sigma: float = 0.5, gaussian_radius: int = 1,
              centre: bool = True) -> CellRasters:
    """Aggregate points (x, y, z: (N,) float64, CRS metres) into the cells of `window`.

    Points outside the window are ignored. gaussian_sigma is in cells, gaussian_radius in
    whole cells (the neighbourhood is (2r+1) x (2r+1) cells). centre: median and mean of
    the heights moved to the cell centres (see the module's notes); count and std always
    describe the points as they are.
    """
    if aggregate not in AGGREGATES:
        raise ConfigError(f"aggregate {aggregate!r} is not one of {', '.join(AGGREGATES)}")
    rows, cols = window.shape
    n_cells = rows * cols
    col, row = grid.cell_of(x, y)
    col -= window.col0
    row -= window.row0
    z = np.asarray(z, dtype=np.float64)
    inside = (col >= 0) & (col < cols) & (row >= 0) & (row < rows) & np.isfinite(z)
    col, row, zi = col[inside], row[inside], z[inside]
    cell = row * cols + col  # (M,) flat cell index
    count = np.bincount(cell, minlength=n_cells)  # (rows*cols,)
    height = np.full(n_cells, np.nan)
    std = np.full(n_cells, np.nan)
    has = count > 0
    mean = np.full(n_cells, np.nan)
    mean[has] = np.bincount(cell, weights=zi, minlength=n_cells)[has] / count[has]
    dev = zi - mean[cell]
    std[has] = np.sqrt(np.bincount(cell, weights=dev * dev, minlength=n_cells)[has] / count[has])
    if aggregate in ("median", "mean"):
        height = _median(zi, cell, count) if aggregate == "median" else mean
        if centre and zi.size:
            u = (np.asarray(x, dtype=np.float64)[inside] - grid.x_min) / grid.resolution - window.col0
            v = (grid.y_max - np.asarray(y, dtype=np.float64)[inside]) / grid.resolution - window.row0
            zc = zi + _centre_offsets(height.reshape(rows, cols), row, col, u, v)
            height = (_median(zc, cell, count) if aggregate == "median"
                      else np.bincount(cell, weights=zc, minlength=n_cells) / np.maximum(count, 1))
            height[~has] = np.nan
    elif aggregate == "max":
        top = np.full(n_cells, -np.inf)
        np.maximum.at(top, cell, zi)
        height[has] = top[has]
    else:
        height = _gaussian(grid, window, x, y, z, count, gaussian_sigma, gaussian_radius)
    shape = (rows, cols)
    return CellRasters(height.reshape(shape).astype(np.float32), count.reshape(shape),
                       std.reshape(shape).astype(np.float32))


def _median(z: np.ndarray, cell: np.ndarray, count: np.ndarray) -> np.ndarray:
    """(n_cells,) median of the heights z (M,) of each cell (NaN where a cell has none)."""
    out = np.full(count.size, np.nan)
    has = count > 0
    zs = z[np.lexsort((z, cell))]  # (M,) heights sorted by cell, then height
    n = count[has]
    first = np.cumsum(n) - n  # where each non-empty cell's run starts in zs
    out[has] = 0.5 * (zs[first + (n - 1) // 2] + zs[first + n // 2])
    return out


def _centre_offsets(height: np.ndarray, row: np.ndarray, col: np.ndarray, u: np.ndarray,
                    v: np.ndarray) -> np.ndarray:
    """(M,) height change moving each point from (u, v) to its cell's centre (col + 0.5, row + 0.5).

    height: (rows, cols) a first DSM of the window; its central-difference gradient (per
    cell) is taken at the point's cell. No move where the gradient is unknown (a hole next
    to the cell, or a window one cell wide).
    """
    if min(height.shape) < 2:
        return np.zeros(u.shape)
    d_row, d_col = np.gradient(height)  # metres per cell, NaN next to empty cells
    move = d_col[row, col] * (col + 0.5 - u) + d_row[row, col] * (row + 0.5 - v)
    return np.where(np.isfinite(move), move, 0.0)


def _gaussian(grid: DSMGrid, window: GridWindow, x, y, z, count, sigma: float, radius: int) -> np.ndarray:
    """(rows*cols,) Gaussian-weighted mean heights of the points around each cell centre."""
    if not sigma > 0:
        raise ConfigError(f"gaussian sigma must be > 0 cells, got {sigma}")
    if radius < 0:
        raise ConfigError(f"gaussian radius must be >= 0 cells, got {radius}")
    rows, cols = window.shape
    res = grid.resolution
    col, row = grid.cell_of(x, y)
    col -= window.col0
    row -= window.row0
    ok = np.isfinite(z)
    # point position in cell units within the window: cell centres sit at integer + 0.5
    u = (np.asarray(x, dtype=np.float64) - grid.x_min) / res - window.col0
    v = (grid.y_max - np.asarray(y, dtype=np.float64)) / res - window.row0
    wsum = np.zeros(rows * cols)
    zsum = np.zeros(rows * cols)
    for dr in range(-radius, radius + 1):
        for dc in range(-radius, radius + 1):
            c = col + dc
            r = row + dr
            inside = ok & (c >= 0) & (c < cols) & (r >= 0) & (r < rows)
            d2 = (u[inside] - (c[inside] + 0.5)) ** 2 + (v[inside] - (r[inside] + 0.5)) ** 2
            w = np.exp(-0.5 * d2 / (sigma * sigma))
            flat = r[inside] * cols + c[inside]
            wsum += np.bincount(flat, weights=w, minlength=rows * cols)
            zsum += np.bincount(flat, weights=w * z[inside], minlength=rows * cols)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = zsum / wsum
    out[count == 0] = np.nan
    return out
