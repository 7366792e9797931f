"""DSM-to-DSM figures for the peers benchmark, computed with satpipe evaluate's library.

- ROI completeness: the share of the ROI's ground footprint (a lon/lat polygon) covered by
  valid DSM cells, counted on each DSM's own grid (no resampling).
- Agreement of DSM A with DSM B (B's grid; A resampled by satpipe.evaluation.grid): the
  median offset (median of A − B), then, after subtracting it, median |Δ|, NMAD and the share
  of cells within 1 m (satpipe.evaluation.metrics.compute_metrics), plus the raw figures.
- Registered agreement: satpipe evaluate itself (run_evaluate with align=True) on each pair,
  which also shifts A horizontally; its report and figures stay in the output folder.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pyproj
import rasterio
from rasterio.crs import CRS
from rasterio.features import geometry_mask

from satpipe.evaluation.dsm import read_dsm
from satpipe.evaluation.grid import Grid, resample_heights
from satpipe.evaluation.metrics import compute_metrics
from satpipe.pipelines.evaluate import EvaluateConfig, EvaluateInputs, run_evaluate

THRESHOLD_M = 1.0


def _footprint_in(crs: CRS, footprint_lonlat: list[tuple[float, float]]) -> tuple[np.ndarray, np.ndarray]:
    """The footprint ring's (x, y) in `crs`."""
    to_map = pyproj.Transformer.from_crs(4326, pyproj.CRS.from_wkt(crs.to_wkt()), always_xy=True)
    lon, lat = np.array(footprint_lonlat, dtype=np.float64).T
    x, y = to_map.transform(lon, lat)
    return np.asarray(x), np.asarray(y)


def polygon_area(x: np.ndarray, y: np.ndarray) -> float:
    """Area of a simple polygon (shoelace formula), in the units of x times y."""
    return float(0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def roi_completeness(dsm_path: Path, footprint_lonlat: list[tuple[float, float]],
                     invalidity_path: Path | None = None) -> float:
    """Percent of the footprint's area covered by valid DSM cells, on the DSM's own grid.

    Valid cells whose centres lie inside the footprint, times the cell area, over the
    footprint's area: no resampling, and parts of the footprint outside the DSM count as empty.
    invalidity_path: a raster on the DSM's grid (CARS's invalidity_mask.tif); cells where it
    is not 0 do not count.
    """
    dsm = read_dsm(dsm_path, role="DSM")
    x, y = _footprint_in(dsm.crs, footprint_lonlat)
    polygon = {"type": "Polygon", "coordinates": [list(zip(x.tolist(), y.tolist()))]}
    inside = geometry_mask([polygon], out_shape=dsm.shape, transform=dsm.transform, invert=True)  # (H, W)
    valid = dsm.valid
    if invalidity_path is not None:
        with rasterio.open(invalidity_path) as src:
            if (src.height, src.width) != dsm.shape or src.transform != dsm.transform:
                raise ValueError(f"{invalidity_path} is not on the grid of {dsm_path}")
            valid = valid & (src.read(1) == 0)
    cell_area = abs(dsm.transform.a * dsm.transform.e)
    covered = np.count_nonzero(inside & valid) * cell_area
    return float(100.0 * covered / polygon_area(x, y))


def agreement(a_path: Path, b_path: Path, within: np.ndarray | None = None) -> dict[str, Any]:
    """Figures of DSM A against DSM B on B's grid, raw and after removing the median offset.

    within: (H, W) bool on B's grid; only those cells count (completeness included).
    """
    a, b = read_dsm(a_path, role="estimate"), read_dsm(b_path, role="reference")
    b_grid = Grid(b.crs, b.transform, b.shape)
    a_on_b = resample_heights(a.heights, Grid(a.crs, a.transform, a.shape), b_grid)  # (H, W)
    if within is not None and within.shape != b.heights.shape:
        raise ValueError(f"the mask is {within.shape}, the grid of {b_path} {b.heights.shape}")
    b_heights = b.heights if within is None else np.where(within, b.heights, np.nan)
    raw = compute_metrics(a_on_b, b_heights, thresholds=(THRESHOLD_M,))
    common = np.isfinite(a_on_b) & np.isfinite(b_heights)
    if not common.any():
        return {"n_cells": 0, "raw": raw}
    offset = float(np.median(a_on_b[common] - b_heights[common]))
    centred = compute_metrics(a_on_b - offset, b_heights, thresholds=(THRESHOLD_M,))
    return {"n_cells": int(common.sum()), "median_offset": offset, "raw": raw, "centred": centred}


def registered_agreement(a_paths: list[Path], names: list[str], b_path: Path, outdir: Path) -> list[dict[str, Any]]:
    """satpipe evaluate with registration of each DSM in `a_paths` against `b_path`; its rows."""
    config = EvaluateConfig(align=True, overwrite=True)
    result = run_evaluate(EvaluateInputs(estimates=list(a_paths), truth=b_path, names=names), outdir, config)
    return result["rows"]
