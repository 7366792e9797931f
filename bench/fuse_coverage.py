"""Why DSM cells are missing: footprints, inference masks and the consistency check, cell by cell.

For a finished `satpipe run` on a scene with a truth DSM (e.g. from `satpipe synth`), every
truth cell centre is placed at its true height and projected into every view. For each cell:

- imaged: views whose image holds the projection (pixel centres -0.5 .. size-0.5);
- by_sources: of the views that image it, those whose own sources (pairs.json) also image
  it, so that inference can give that view a height there (its `covered` mask);
- heights: views whose height map has a height at the projection (nearest pixel);
- fused again from the run's height maps with the run's fuse-dsm settings (current code),
  without the consistency check (--min-views 0) and with --fill-holes 4, each put on the
  truth's grid as `satpipe evaluate` does.

Each missing cell of the run's DSM gets the first cause that explains it: no view images it
(the truth is larger than what the views see), one view only, no height map there
(inference), a height map but no point after the consistency check, or none of these.
Completeness is also given by distance to the truth grid's edge.

    .venv/bin/python bench/fuse_coverage.py RUN [RUN ...] [--truth FILE] [--json FILE]
    .venv/bin/python bench/fuse_coverage.py --from-json FILE    # the tables again from saved figures
    .venv/bin/python bench/fuse_coverage.py --per-view RUN      # each height map's wrong share, 2 vs 3 views

RUN is a run folder (RUN/infer/scene.json, RUN/select-views/pairs.json, RUN/fuse-dsm/);
the truth defaults to the run's own (RUN/config.toml, `truth`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
import tomllib
from pathlib import Path

import numpy as np

from satpipe.config import from_dict
from satpipe.evaluation.metrics import compute_metrics
from satpipe.fusion.config import FuseDsmConfig
from satpipe.geometry.crs import GroundTransformer
from satpipe.geometry.rpc import RPCModel
from satpipe.io.pairs import load_pairs
from satpipe.io.raster import read_nodata_masked
from satpipe.io.scene import load_scene
from satpipe.pipelines.fuse_dsm import run_fuse_dsm

#: fusions compared: (name, FuseDsmConfig changes from the run's own settings)
VARIANTS = (("run's settings", {}), ("no consistency check", {"min_views": 0}), ("fill holes 4", {"fill_holes": 4}))

#: a height-map height this far from the truth (m) counts as wrong in the per-view table
WRONG_M = 5.0

#: distance-to-edge bands (cells) of the completeness profile
EDGE_BANDS = ((0, 10), (10, 20), (20, 40), (40, 80), (80, None))


@dataclasses.dataclass
class Truth:
    heights: np.ndarray  # (rows, cols) float64, NaN = none
    x: np.ndarray  # (rows, cols) cell-centre eastings
    y: np.ndarray  # (rows, cols) cell-centre northings
    crs_wkt: str
    transform: object


def read_truth(path: Path) -> Truth:
    import rasterio

    with rasterio.open(path) as ds:
        z = ds.read(1, masked=True).astype(np.float64).filled(np.nan)
        cols, rows = np.meshgrid(np.arange(ds.width) + 0.5, np.arange(ds.height) + 0.5)
        x, y = ds.transform * (cols, rows)
        return Truth(z, np.asarray(x), np.asarray(y), ds.crs.to_wkt(), ds.transform)


def on_truth_grid(path: Path, truth: Truth) -> np.ndarray:
    """(rows, cols) float64 heights of the DSM at `path` on the truth's grid, NaN where none
    (satpipe evaluate's own resampling, so the figures match its metrics)."""
    from rasterio.crs import CRS

    from satpipe.evaluation.dsm import read_dsm
    from satpipe.evaluation.grid import Grid, resample_heights

    dsm = read_dsm(path)
    src = Grid(dsm.crs, dsm.transform, dsm.shape)
    dst = Grid(CRS.from_wkt(truth.crs_wkt), truth.transform, truth.heights.shape)
    return resample_heights(dsm.heights, src, dst)


def view_coverage(run: Path, truth: Truth) -> dict[str, np.ndarray]:
    """(rows, cols) int counts of views imaging each truth cell, covered by their sources, with a height."""
    scene = load_scene(run / "infer")
    pairs = {p.reference: [s.id for s in p.sources] for p in load_pairs(run / "select-views" / "pairs.json")}
    transformer = GroundTransformer(truth.crs_wkt)
    ok = np.isfinite(truth.heights)
    xs, ys, zs = truth.x[ok], truth.y[ok], truth.heights[ok]
    imaged = {}
    proj = {}
    for view in scene.views:
        rpc = RPCModel.from_dict(view.rpc)
        lon, lat = transformer.to_lonlat(xs, ys, lon_centre=rpc.lon_offset)
        c, r = rpc.projection(lon, lat, zs)
        proj[view.id] = (c, r)
        imaged[view.id] = (c >= -0.5) & (c < view.width - 0.5) & (r >= -0.5) & (r < view.height - 0.5)
    n_imaged = np.zeros(xs.shape, np.int64)
    n_sources = np.zeros(xs.shape, np.int64)
    n_heights = np.zeros(xs.shape, np.int64)
    for view in scene.views:
        n_imaged += imaged[view.id]
        sources = pairs.get(view.id, [])
        by_source = np.zeros(xs.shape, bool)
        for s in sources:
            by_source |= imaged[s]
        n_sources += imaged[view.id] & by_source
        if view.id in (scene.products.get("heights") or {}):
            hm = read_nodata_masked(scene.product_path("heights", view.id))
            c, r = proj[view.id]
            ci = np.clip(np.rint(c).astype(np.int64), 0, view.width - 1)
            ri = np.clip(np.rint(r).astype(np.int64), 0, view.height - 1)
            n_heights += imaged[view.id] & np.isfinite(hm[ri, ci])
    out = {}
    for name, flat in (("imaged", n_imaged), ("by_sources", n_sources), ("heights", n_heights)):
        full = np.zeros(truth.heights.shape, np.int64)
        full[ok] = flat
        out[name] = full
    return out


def per_view_errors(run: Path, truth_path: Path | None) -> list[tuple[str, int, int, float, float]]:
    """Per view: cells 2 / 3 views image (this one among them), and the share of its height map
    wrong by more than WRONG_M there: [(view, cells by 2, cells by 3, wrong by 2 (%), wrong by 3 (%))]."""
    run = run.resolve()
    truth = read_truth(truth_path or Path(tomllib.loads((run / "config.toml").read_text())["truth"]))
    scene = load_scene(run / "infer")
    transformer = GroundTransformer(truth.crs_wkt)
    ok = np.isfinite(truth.heights)
    xs, ys, zs = truth.x[ok], truth.y[ok], truth.heights[ok]
    imaged, error = {}, {}
    for view in scene.views:
        rpc = RPCModel.from_dict(view.rpc)
        lon, lat = transformer.to_lonlat(xs, ys, lon_centre=rpc.lon_offset)
        c, r = rpc.projection(lon, lat, zs)
        imaged[view.id] = (c >= -0.5) & (c < view.width - 0.5) & (r >= -0.5) & (r < view.height - 0.5)
        hm = read_nodata_masked(scene.product_path("heights", view.id))
        ci = np.clip(np.rint(c).astype(np.int64), 0, view.width - 1)
        ri = np.clip(np.rint(r).astype(np.int64), 0, view.height - 1)
        error[view.id] = np.abs(hm[ri, ci] - zs)
    n = sum(imaged.values())
    rows = []
    for vid in imaged:
        shares = []
        for k in (2, 3):
            m = imaged[vid] & (n == k) & np.isfinite(error[vid])
            shares.append((int(m.sum()), 100.0 * float(np.mean(error[vid][m] > WRONG_M)) if m.any() else float("nan")))
        rows.append((vid, shares[0][0], shares[1][0], shares[0][1], shares[1][1]))
    return rows


def refused(run: Path, work: Path, **changes) -> tuple[Path, dict]:
    """The run's fusion again with some settings changed; returns (its dsm.tif, its manifest)."""
    saved = run / "fuse-dsm" / "config.toml"
    values = tomllib.loads(saved.read_text()) if saved.exists() else {}
    config = from_dict(FuseDsmConfig, values)
    config = dataclasses.replace(config, overwrite=True, points="none", scheduler="serial", **changes)
    manifest = run_fuse_dsm(run / "infer", work, config)
    return work / "dsm.tif", manifest


def edge_distance(shape: tuple[int, int]) -> np.ndarray:
    """(rows, cols) cells from each cell to the nearest edge of the grid (0 on the border)."""
    rows, cols = shape
    r = np.arange(rows)[:, None]
    c = np.arange(cols)[None, :]
    return np.minimum(np.minimum(r, rows - 1 - r), np.minimum(c, cols - 1 - c))


def analyse(run: Path, truth_path: Path | None) -> dict:
    run = run.resolve()
    if truth_path is None:
        truth_path = Path(tomllib.loads((run / "config.toml").read_text())["truth"])
    truth = read_truth(truth_path)
    cover = view_coverage(run, truth)
    ok = np.isfinite(truth.heights)
    stereo = ok & (cover["imaged"] >= 2)
    dsms = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, changes in VARIANTS:
            path, manifest = refused(run, Path(tmp) / name.replace(" ", "_"), **changes)
            dsms[name] = (on_truth_grid(path, truth), manifest)
    kept = np.isfinite(dsms["run's settings"][0])
    loose = np.isfinite(dsms["no consistency check"][0])
    missing = ok & ~kept
    causes = [
        ("no view images it", cover["imaged"] == 0),
        ("one view images it", cover["imaged"] == 1),
        ("imaged twice or more, < 2 views covered by their sources", (cover["imaged"] >= 2) & (cover["by_sources"] < 2)),
        ("covered, < 2 height maps have a height", (cover["by_sources"] >= 2) & (cover["heights"] < 2)),
        ("removed by the consistency check", (cover["heights"] >= 2) & loose),
    ]
    left = missing.copy()
    rows = []
    for name, where in causes:
        n = int((left & where).sum())
        rows.append((name, n))
        left &= ~where
    rows.append(("other (no point even without the check)", int(left.sum())))
    dist = edge_distance(truth.heights.shape)
    bands = []
    for lo, hi in EDGE_BANDS:
        band = ok & (dist >= lo) & (dist < (hi if hi is not None else 10 ** 9))
        bands.append((f"{lo}-{hi if hi is not None else 'end'}", int(band.sum()),
                      100.0 * (kept & band).sum() / max(band.sum(), 1),
                      100.0 * (loose & band).sum() / max(band.sum(), 1),
                      100.0 * ((cover["imaged"] >= 2) & band).sum() / max(band.sum(), 1),
                      100.0 * ((cover["imaged"] >= 3) & band).sum() / max(band.sum(), 1)))
    imaged_hist = [int(((cover["imaged"] == n) & ok).sum()) for n in range(4)]
    variants = []
    for name, (heights, manifest) in dsms.items():
        whole = compute_metrics(heights, truth.heights)
        seen2 = compute_metrics(heights, truth.heights, area=stereo)
        variants.append({"variant": name, "mae": whole["mae"], "rmse": whole["rmse"], "median": whole["median"],
                         "completeness": whole["completeness"], "completeness_2_views": seen2["completeness"],
                         "completeness_seen": 100.0 * manifest["completeness_seen"]})
    return {"run": str(run), "truth": str(truth_path), "cells": int(ok.sum()), "missing": int(missing.sum()),
            "completeness": 100.0 * kept[ok].mean(), "completeness_no_check": 100.0 * loose[ok].mean(),
            "causes": rows, "bands": bands, "imaged_hist": imaged_hist, "variants": variants}


def print_report(res: dict) -> None:
    print(f"\n{res['run']}  (truth {res['truth']})")
    print(f"cells {res['cells']}, missing {res['missing']}, completeness {res['completeness']:.2f} % "
          f"(without the consistency check {res['completeness_no_check']:.2f} %)")
    print("truth cells imaged by 0/1/2/3 views: " + " / ".join(str(n) for n in res["imaged_hist"]))
    print("\n| first cause of a missing cell | cells | share of missing (%) |\n|---|---:|---:|")
    for name, n in res["causes"]:
        print(f"| {name} | {n} | {100.0 * n / max(res['missing'], 1):.1f} |")
    print("\n| cells from the edge | cells | complete (%) | without check (%) | imaged by >= 2 (%) | by 3 (%) |")
    print("|---|---:|---:|---:|---:|---:|")
    for band, n, c, c0, i2, i3 in res["bands"]:
        print(f"| {band} | {n} | {c:.2f} | {c0:.2f} | {i2:.2f} | {i3:.2f} |")
    print("\n| fusion | MAE (m) | RMSE (m) | median abs (m) | completeness (%) | where >= 2 views image it (%) "
          "| completeness_seen (%) |\n|---|---:|---:|---:|---:|---:|---:|")
    for v in res["variants"]:
        print(f"| {v['variant']} | {v['mae']:.3f} | {v['rmse']:.3f} | {v['median']:.3f} | {v['completeness']:.2f} "
              f"| {v['completeness_2_views']:.2f} | {v['completeness_seen']:.2f} |")


def scene_name(res: dict) -> str:
    """The run folder's parent name (e.g. hills_s7_g2.1), else the run folder's name."""
    run = Path(res["run"])
    return run.parent.name if run.name == "run" else run.name


def print_summary(results: list[dict]) -> None:
    """One row per run: where the truth's cells are seen, why cells are missing, and the fusions' figures."""
    print("\n| scene | truth cells | imaged by 0 / 1 / 2 / 3 views (%) | missing (%) | of which: no view, "
          "one view, consistency check, other (%) |\n|---|---:|---|---:|---|")
    for res in results:
        n = res["cells"]
        hist = " / ".join(f"{100.0 * k / n:.1f}" for k in res["imaged_hist"])
        causes = dict(res["causes"])
        other = sum(v for k, v in causes.items() if k not in (
            "no view images it", "one view images it", "removed by the consistency check"))
        parts = [causes["no view images it"], causes["one view images it"], causes["removed by the consistency check"],
                 other]
        shares = ", ".join(f"{100.0 * k / max(res['missing'], 1):.0f}" for k in parts)
        print(f"| {scene_name(res)} | {n} | {hist} | {100.0 * res['missing'] / n:.2f} | {shares} |")
    print("\n| scene | fusion | MAE (m) | RMSE (m) | median abs (m) | completeness (%) "
          "| where >= 2 views image it (%) | completeness_seen (%) |\n|---|---|---:|---:|---:|---:|---:|---:|")
    for res in results:
        for v in res["variants"]:
            print(f"| {scene_name(res)} | {v['variant']} | {v['mae']:.3f} | {v['rmse']:.3f} | {v['median']:.3f} "
                  f"| {v['completeness']:.2f} | {v['completeness_2_views']:.2f} | {v['completeness_seen']:.2f} |")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="*", type=Path)
    ap.add_argument("--from-json", type=Path, default=None, help="print the tables of a saved --json file")
    ap.add_argument("--truth", type=Path, default=None)
    ap.add_argument("--json", type=Path, default=None, help="also write the figures here")
    ap.add_argument("--per-view", action="store_true",
                    help="only the share of each height map that is wrong where two or three views see the cell")
    args = ap.parse_args(argv)
    if args.per_view:
        for run in args.runs:
            print(f"\n{run}: height maps where two or three views image the cell (wrong: |error| > {WRONG_M:g} m)")
            print("\n| view | cells, 2 views | cells, 3 views | wrong, 2 views (%) | wrong, 3 views (%) |"
                  "\n|---|---:|---:|---:|---:|")
            for vid, n2, n3, w2, w3 in per_view_errors(run, args.truth):
                print(f"| {vid} | {n2} | {n3} | {w2:.1f} | {w3:.1f} |")
        return 0
    if args.from_json:
        results = json.loads(args.from_json.read_text())
    elif args.runs:
        results = [analyse(r, args.truth) for r in args.runs]
    else:
        ap.error("give run folders or --from-json")
    for res in results:
        print_report(res)
    if len(results) > 1:
        print_summary(results)
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
