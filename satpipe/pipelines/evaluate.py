"""Stage `evaluate`: compare one or more DSMs with a reference (truth) DSM.

Each estimate is put on the truth's grid (or the truth on each estimate's grid), the
metrics of satpipe.evaluation.metrics are computed over the cells valid in both (and inside
an optional mask), optionally after a horizontal registration (satpipe.evaluation.align),
and the results are written as DIR/metrics.json, DIR/report.md, figures under
DIR/figures/ and DIR/config.toml. Everything is computed before anything is written, so a
bad input leaves nothing behind; metrics.json, the completion marker, is written last.
"""

from __future__ import annotations

import logging
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pyproj
from affine import Affine

from satpipe import __version__
from satpipe.config import save_config, to_dict
from satpipe.errors import ConfigError, GeometryError, InputError, OutputExistsError
from satpipe.evaluation.align import Registration, register
from satpipe.evaluation.dsm import Dsm, check_same_vertical_unit, read_dsm
from satpipe.evaluation.grid import Grid, require_overlap, resample_heights, resample_mask
from satpipe.evaluation.metrics import DEFAULT_THRESHOLDS, compute_metrics, metric_units
from satpipe.evaluation.report import Panels, write_cumulative_all, write_figures, write_report
from satpipe.evaluation.table import metrics_table
from satpipe.io.atomic import prepare_output_dir, write_json
from satpipe.io.raster import open_raster

log = logging.getLogger(__name__)

METRICS_FILE = "metrics.json"
REPORT_FILE = "report.md"
FIGURES_DIR = "figures"
SCHEMA = "satpipe.metrics"
SCHEMA_VERSION = 1


@dataclass
class EvaluateConfig:
    """Options of `satpipe evaluate`."""

    thresholds: tuple[float, ...] = DEFAULT_THRESHOLDS  # metres; share of cells with |Δ| <= t
    grid: Literal["truth", "estimate"] = "truth"  # whose grid the comparison happens on
    align: bool = False  # register each estimate horizontally (and in Z) before the metrics
    max_shift: float = 10.0  # registration search half-width, in cells of the evaluation grid
    clip_percentile: float = 98.0  # error map and histogram limits: this percentile of |Δ|
    mask_min: float | None = None  # with a mask: evaluate cells where it is >= this (default: non-zero)
    overwrite: bool = False

    def validate(self) -> None:
        if not self.thresholds:
            raise ConfigError("--thresholds needs at least one value")
        if any(not math.isfinite(t) or t <= 0 for t in self.thresholds):
            raise ConfigError(f"--thresholds must be positive metres, got {list(self.thresholds)}")
        if len(set(self.thresholds)) != len(self.thresholds):
            raise ConfigError(f"--thresholds lists a value twice: {list(self.thresholds)}")
        self.thresholds = tuple(sorted(self.thresholds))
        if not (math.isfinite(self.max_shift) and 0 < self.max_shift <= 1000):
            raise ConfigError(f"--max-shift must be in (0, 1000] cells, got {self.max_shift}")
        if not 50.0 <= self.clip_percentile <= 100.0:
            raise ConfigError(f"clip_percentile must be in [50, 100], got {self.clip_percentile}")
        if self.mask_min is not None and not math.isfinite(self.mask_min):
            raise ConfigError(f"--mask-min must be a finite number, got {self.mask_min}")


@dataclass
class EvaluateInputs:
    """What to compare: estimates (DSM files, or scene folders listing a 'dsm' product) and the truth."""

    estimates: list[Path]
    truth: Path
    names: list[str] | None = None  # one per estimate; default: from the file names
    mask: Path | None = None  # raster: cells that are non-zero (and not nodata) are evaluated

    def __post_init__(self) -> None:
        self.estimates = [Path(p) for p in self.estimates]
        self.truth = Path(self.truth)
        self.mask = None if self.mask is None else Path(self.mask)
        if not self.estimates:
            raise ConfigError("give at least one DSM to evaluate")
        if self.names is not None and len(self.names) != len(self.estimates):
            raise ConfigError(f"--names gives {len(self.names)} name(s) for {len(self.estimates)} DSM(s)")


def _dsm_file(path: Path) -> Path:
    """A DSM file, or the 'dsm' product of a scene folder."""
    if path.is_dir():
        from satpipe.io.scene import load_scene

        return load_scene(path).product_path("dsm")
    return path


def _names(inputs: EvaluateInputs, files: list[Path]) -> list[str]:
    if inputs.names is not None:
        names = [n.strip() for n in inputs.names]
        if any(not n for n in names):
            raise ConfigError("--names has an empty name")
    else:
        names = [f.stem for f in files]
        if len(set(names)) < len(names):
            names = [f"{f.parent.name}/{f.stem}" if f.parent.name else f.stem for f in files]
    if len(set(names)) < len(names):
        names = [f"{n} #{i + 1}" for i, n in enumerate(names)]
    return names


def _stem(name: str, taken: set[str]) -> str:
    """A file-name-safe form of a DSM's name, unique among `taken`."""
    base = re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("._") or "dsm"
    stem, i = base, 1
    while stem in taken:
        i += 1
        stem = f"{base}_{i}"
    taken.add(stem)
    return stem


def _grid(d: Dsm) -> Grid:
    return Grid(d.crs, d.transform, d.shape)


def _read_mask(path: Path, grid: Grid, minimum: float | None = None) -> np.ndarray:
    """The mask on `grid`: True where the mask file is non-zero (or >= `minimum`) and not nodata.

    A threshold turns a count raster into a mask: fuse-dsm's dsm_views.tif with minimum 2
    keeps the cells at least two views see, where stereo can give a height at all.
    """
    with open_raster(path) as ds:
        values = ds.read(1)
        nodata = ds.nodata
        crs, transform = ds.crs, ds.transform
    keep = np.isfinite(values) & (values != 0 if minimum is None else values >= minimum)
    if nodata is not None and not (isinstance(nodata, float) and math.isnan(nodata)):
        keep &= values != nodata
    if crs is None:
        if values.shape != grid.shape:
            raise InputError(f"mask has no CRS and its size {values.shape[1]}x{values.shape[0]} differs from "
                             f"the evaluation grid {grid.shape[1]}x{grid.shape[0]}", path)
        return keep
    return resample_mask(keep, Grid(crs, transform, values.shape), grid)


def _translated(grid: Grid, col: float, row: float) -> Grid:
    """The grid moved by (col, row) of its own cells."""
    return Grid(grid.crs, grid.transform @ Affine.translation(col, row), grid.shape)


def cell_size_m(grid: Grid) -> tuple[float, float]:
    """Ground size (x, y) of one cell in metres (at the grid centre for a geographic CRS)."""
    crs = pyproj.CRS.from_wkt(grid.crs.to_wkt())
    a, e = abs(grid.transform.a), abs(grid.transform.e)
    if crs.is_geographic:
        lon, lat = grid.transform @ (grid.shape[1] / 2, grid.shape[0] / 2)
        geod = crs.get_geod()
        return (geod.inv(lon, lat, lon + a, lat)[2], geod.inv(lon, lat, lon, lat + e)[2])
    factor = crs.axis_info[0].unit_conversion_factor if crs.axis_info else 1.0
    return a * factor, e * factor


def _units(grid: Grid) -> str:
    crs = pyproj.CRS.from_wkt(grid.crs.to_wkt())
    return crs.axis_info[0].unit_name if crs.axis_info else "unknown"


@dataclass
class _Evaluated:
    """One estimate's results, before anything is written."""

    row: dict[str, Any]
    panels: Panels
    stem: str = ""
    figures: dict[str, str] = field(default_factory=dict)


def _evaluate_one(estimate: Dsm, truth: Dsm, name: str, mask_path: Path | None,
                  config: EvaluateConfig) -> _Evaluated:
    check_same_vertical_unit(truth, estimate)
    est_grid, truth_grid = _grid(estimate), _grid(truth)
    require_overlap(est_grid, truth_grid, "this estimate", f"the truth {truth.path}", estimate.path)
    grid = truth_grid if config.grid == "truth" else est_grid
    pad = int(math.floor(config.max_shift)) + 2 if config.align else 0
    est_padded = resample_heights(estimate.heights, est_grid, grid.padded(pad))  # (H+2p, W+2p)
    h, w = grid.shape
    est_on = est_padded[pad:pad + h, pad:pad + w]
    truth_on = resample_heights(truth.heights, truth_grid, grid)
    area = None if mask_path is None else _read_mask(mask_path, grid, config.mask_min)
    if not np.isfinite(est_on).any() and not (config.align and np.isfinite(est_padded).any()):
        raise GeometryError(f"estimate has no valid cell on the evaluation grid (over the truth {truth.path})",
                            estimate.path)
    if not np.isfinite(truth_on if area is None else np.where(area, truth_on, np.nan)).any():
        raise GeometryError(f"truth has no valid cell on the evaluation grid (over the estimate {estimate.path})"
                            + (" inside the mask" if area is not None else ""), truth.path)
    raw = compute_metrics(est_on, truth_on, area, config.thresholds)
    row: dict[str, Any] = {"name": name, "estimate": str(estimate.path)}
    final_est, final_truth, final_area = est_on, truth_on, area
    if config.align:
        reg = register(est_padded, pad, truth_on, area, config.max_shift)
        final_est, final_truth, final_area = _apply_registration(reg, estimate, truth, grid, truth_on, area,
                                                                 mask_path, config)
        final_est = final_est - reg.z
        row.update(compute_metrics(final_est, final_truth, final_area, config.thresholds))
        row.update(_shift_fields(reg, grid))
        row["unaligned"] = raw
        log.info("%s: registered by %+.3f, %+.3f cells, z %+.3f m", name, reg.col, reg.row, reg.z)
    else:
        row.update(raw)
    if row["n_cells"] == 0:
        raise GeometryError(f"no cell is valid in both the estimate and the truth {truth.path}", estimate.path)
    common = np.isfinite(final_est) & np.isfinite(final_truth)
    if final_area is not None:
        common &= final_area
    delta = np.where(common, final_est - final_truth, np.nan)  # (H, W)
    panels = Panels(name=name, estimate=final_est, truth=final_truth, delta=delta,
                    cell_size_m=cell_size_m(grid), aligned=config.align)
    return _Evaluated(row=row, panels=panels)


def _apply_registration(reg: Registration, estimate: Dsm, truth: Dsm, grid: Grid, truth_on: np.ndarray,
                        area: np.ndarray | None, mask_path: Path | None, config: EvaluateConfig):
    """Estimate, truth and area (H, W) after the XY shift, the moved DSM resampled once from its file.

    On the truth's grid the estimate moves by (col, row); on the estimate's grid the truth
    (and the mask, which belongs to the ground) moves by the opposite amount.
    """
    if config.grid == "truth":
        est = resample_heights(estimate.heights, _grid(estimate), _translated(grid, -reg.col, -reg.row))
        return est, truth_on, area
    moved = _translated(grid, reg.col, reg.row)
    truth_moved = resample_heights(truth.heights, _grid(truth), moved)
    area_moved = None if mask_path is None else _read_mask(mask_path, moved, config.mask_min)
    return resample_heights(estimate.heights, _grid(estimate), grid), truth_moved, area_moved


def _shift_fields(reg: Registration, grid: Grid) -> dict[str, Any]:
    t = grid.transform
    dx, dy = reg.col * t.a, reg.row * t.e  # CRS units, map axes (x east, y north on a north-up grid)
    mx, my = cell_size_m(grid)
    return {
        "shift_x": dx, "shift_y": dy, "shift_xy_unit": _units(grid), "shift_z": reg.z,
        "shift_col": reg.col, "shift_row": reg.row,
        "shift_east_m": reg.col * mx * math.copysign(1.0, t.a),
        "shift_north_m": reg.row * my * math.copysign(1.0, t.e),
        "registration_error": reg.error, "registration_error_unshifted": reg.error_unshifted,
        "shift_at_search_limit": reg.at_search_limit,
    }


def _finite_or_none(value: Any) -> Any:
    """JSON-safe values: non-finite floats become None, containers are walked."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _finite_or_none(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_finite_or_none(v) for v in value]
    return value


def _units_block(thresholds, aligned: bool, grid_units: str) -> dict[str, str]:
    units = metric_units(thresholds)
    if aligned:
        units.update(
            shift_x=f"{grid_units}, along the CRS x axis (east on a north-up grid)",
            shift_y=f"{grid_units}, along the CRS y axis (north on a north-up grid)",
            shift_z="m, median of (shifted estimate − truth); subtracted from the estimate",
            shift_col="cells, + toward increasing column", shift_row="cells, + toward increasing row",
            shift_east_m="m on the ground", shift_north_m="m on the ground",
            registration_error="m, trimmed mean |Δ − median Δ| (smallest 90 %)",
            registration_error_unshifted="m, as registration_error with no shift",
        )
    return units


def run_evaluate(inputs: EvaluateInputs, outdir: str | Path, config: EvaluateConfig | None = None) -> dict[str, Any]:
    """Evaluate every estimate against the truth; return the content of metrics.json."""
    config = config or EvaluateConfig()
    outdir = Path(outdir)
    if (outdir / METRICS_FILE).exists() and not config.overwrite:
        raise OutputExistsError(f"already holds a result ({METRICS_FILE}); use --overwrite to replace it", outdir)
    if outdir.exists() and not outdir.is_dir():
        raise OutputExistsError("exists and is not a folder", outdir)
    truth = read_dsm(inputs.truth, role="truth")
    files = [_dsm_file(p) for p in inputs.estimates]
    names = _names(inputs, files)
    results = [_evaluate_one(read_dsm(f, role="estimate"), truth, n, inputs.mask, config)
               for f, n in zip(files, names)]

    prepare_output_dir(outdir, overwrite=config.overwrite, marker=METRICS_FILE)
    figures_dir = outdir / FIGURES_DIR
    taken: set[str] = set()
    for r in results:
        r.stem = _stem(r.row["name"], taken)
        paths = write_figures(r.panels, figures_dir, r.stem, config.thresholds, config.clip_percentile)
        r.figures = {k: p.relative_to(outdir).as_posix() for k, p in paths.items()}
        r.row["figures"] = dict(r.figures)
    overview = None
    if len(results) > 1:
        path = write_cumulative_all([(r.row["name"], r.panels.delta) for r in results],
                                    figures_dir / "all_cumulative.png", config.thresholds)
        overview = path.relative_to(outdir).as_posix()
    rows = [r.row for r in results]
    table = metrics_table(rows, config.thresholds)
    xy_units = sorted({r["shift_xy_unit"] for r in rows if "shift_xy_unit" in r})
    grid_units = xy_units[0] if len(xy_units) == 1 else "CRS units given by each row's shift_xy_unit"
    notes = [
        "Δ = estimate − truth, in metres, over cells valid in both (and inside the mask, if any); "
        f"≤t: share of those cells with |Δ| ≤ t; completeness: share of the truth-valid cells with a valid estimate.",
        f"Evaluation grid: the {config.grid}'s grid; estimates resampled bilinearly where grids differ.",
    ]
    if config.align:
        notes.append("Aligned rows: the estimate shifted by (col, row) cells toward increasing column and row, "
                     "then the Z offset (median Δ) subtracted; the unaligned row above it is the same DSM as given.")
    write_report(outdir / REPORT_FILE, truth=str(truth.path), table=table, rows=rows,
                 figures={r.row["name"]: r.figures for r in results}, overview=overview, notes=notes)
    save_config(config, outdir / "config.toml")
    manifest: dict[str, Any] = {
        "schema": SCHEMA, "version": SCHEMA_VERSION, "satpipe": __version__,
        "truth": str(truth.path), "mask": None if inputs.mask is None else str(inputs.mask),
        "mask_min": None if inputs.mask is None else config.mask_min,
        "grid": config.grid, "aligned": config.align, "thresholds": list(config.thresholds),
        "conventions": {
            "delta": "estimate − truth (metres)",
            "le_t": "percent of evaluated cells with |delta| <= t metres",
            "completeness": "percent of truth-valid cells (inside the mask) with a valid estimate",
            "shift": "aligned(r, c) = estimate(r − shift_row, c − shift_col) − shift_z",
        },
        "units": _units_block(config.thresholds, config.align, grid_units),
        "config": to_dict(config),
        "report": REPORT_FILE,
        "rows": rows,
    }
    if len(rows) == 1:
        manifest.update({k: v for k, v in rows[0].items() if k not in manifest})
    manifest = _finite_or_none(manifest)
    write_json(outdir / METRICS_FILE, manifest)
    manifest["table"] = table
    return manifest
