"""satpipe evaluate: metrics against hand-computed values, resampling, masks, units, bad input, CLI."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from affine import Affine
from rasterio.crs import CRS

from satpipe.errors import ConfigError, GeometryError, InputError, OutputExistsError
from satpipe.evaluation.grid import Grid, resample_heights, resample_mask
from satpipe.evaluation.metrics import compute_metrics, threshold_key
from satpipe.io.raster import write_raster
from satpipe.pipelines.evaluate import EvaluateConfig, EvaluateInputs, run_evaluate

UTM31 = CRS.from_epsg(32631)
ORIGIN = Affine(1.0, 0.0, 600000.0, 0.0, -1.0, 4800000.0)  # 1 m cells, north-up

NAN = np.nan
# hand-computed case: Δ over cells valid in both = [1, 0, -2, 0.5]
TRUTH = np.array([[10.0, 11.0, 12.0], [13.0, NAN, 15.0]])
ESTIMATE = np.array([[11.0, 11.0, 10.0], [13.5, 20.0, NAN]])


def write_dsm(path: Path, heights, *, crs=UTM31, transform=ORIGIN, nodata=None, units=None) -> Path:
    arr = np.asarray(heights, dtype=np.float32)
    if nodata is not None:
        arr = np.where(np.isnan(arr), nodata, arr).astype(np.float32)
    return write_raster(path, arr, crs=crs, transform=transform, nodata=nodata, units=units)


@dataclass
class CliResult:
    returncode: int
    stdout: str
    stderr: str


@pytest.fixture
def satpipe_cli(capsys):
    """Run the satpipe command line in this process: (returncode, stdout, stderr)."""
    from satpipe.cli import main

    def run(*args) -> CliResult:
        capsys.readouterr()
        try:
            main([str(a) for a in args])
            code = 0
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else 1
        out, err = capsys.readouterr()
        return CliResult(code, out, err)

    return run


# --- metrics -------------------------------------------------------------------------------

def test_metrics_match_hand_computed_values():
    m = compute_metrics(ESTIMATE, TRUTH, thresholds=(0.5, 1.0, 2.5))
    assert m["n_cells"] == 4 and m["n_truth_cells"] == 5
    assert m["mae"] == pytest.approx(3.5 / 4)
    assert m["rmse"] == pytest.approx(math.sqrt(5.25 / 4))
    assert m["median"] == pytest.approx(0.75)  # median of |Δ| = 0, 0.5, 1, 2
    assert m["bias"] == pytest.approx(-0.125)
    # median Δ = 0.25; |Δ − 0.25| = 0.75, 0.25, 2.25, 0.25 -> median 0.5
    assert m["nmad"] == pytest.approx(1.4826 * 0.5)
    # thresholds are inclusive: |Δ| = 0.5 counts at 0.5, |Δ| = 1 at 1.0
    assert m[threshold_key(0.5)] == pytest.approx(50.0)
    assert m[threshold_key(1.0)] == pytest.approx(75.0)
    assert m[threshold_key(2.5)] == pytest.approx(100.0)
    assert m["completeness"] == pytest.approx(80.0)


def test_metrics_with_a_mask():
    area = np.ones(TRUTH.shape, dtype=bool)
    area[0, 2] = False  # drops Δ = −2
    m = compute_metrics(ESTIMATE, TRUTH, area, thresholds=(1.0,))
    assert m["n_cells"] == 3 and m["n_truth_cells"] == 4
    assert m["mae"] == pytest.approx(0.5)
    assert m["bias"] == pytest.approx(0.5)
    assert m["completeness"] == pytest.approx(75.0)


def test_threshold_keys():
    assert threshold_key(1) == "le_1.0" and threshold_key(2.5) == "le_2.5" and threshold_key(7.5) == "le_7.5"


# --- resampling ----------------------------------------------------------------------------

def test_resampling_is_nodata_aware_and_exact_on_shared_cells():
    heights = np.arange(100.0).reshape(10, 10)
    heights[4, 4] = NAN
    src = Grid(UTM31, ORIGIN, (10, 10))
    same = resample_heights(heights, src, Grid(UTM31, ORIGIN @ Affine.translation(2, 3), (4, 4)))
    np.testing.assert_array_equal(same, heights[3:7, 2:6])
    half = resample_heights(heights, src, Grid(UTM31, ORIGIN @ Affine.translation(0.5, 0.5), (10, 10)))
    # a cell centred between four source cells is their mean, and invalid if one is invalid
    assert half[0, 0] == pytest.approx(np.mean(heights[:2, :2]))
    bad = np.argwhere(np.isnan(half))
    inner = {tuple(b) for b in bad if b[0] < 9 and b[1] < 9}
    assert inner == {(3, 3), (3, 4), (4, 3), (4, 4)}
    # cells whose kernel reaches beyond the source's edge are not extrapolated
    assert np.isnan(half[9]).all() and np.isnan(half[:, 9]).all()


def test_resampling_across_crs_and_resolution_keeps_a_plane():
    import pyproj

    # truth: a tilted plane on a 2 m UTM grid; estimate: the same plane on a lon/lat grid
    def plane(x, y):
        return 100.0 + 0.05 * (x - 600000.0) - 0.03 * (y - 4800000.0)

    t_tf = Affine(2.0, 0.0, 600000.0, 0.0, -2.0, 4800000.0)
    to_ll = pyproj.Transformer.from_crs(32631, 4326, always_xy=True)
    to_utm = pyproj.Transformer.from_crs(4326, 32631, always_xy=True)
    lon0, lat0 = to_ll.transform(599950.0, 4800050.0)
    step = 1.0e-5
    e_tf = Affine(step, 0.0, lon0, 0.0, -step, lat0)
    cols, rows = np.meshgrid(np.arange(200) + 0.5, np.arange(200) + 0.5)
    lon, lat = e_tf @ (cols, rows)
    x, y = to_utm.transform(lon, lat)
    est = resample_heights(plane(x, y), Grid(CRS.from_epsg(4326), e_tf, (200, 200)), Grid(UTM31, t_tf, (40, 40)))
    tc, tr = np.meshgrid(np.arange(40) + 0.5, np.arange(40) + 0.5)
    tx, ty = t_tf @ (tc, tr)
    assert np.isfinite(est).all()
    assert np.max(np.abs(est - plane(tx, ty))) < 0.01


def test_mask_resampling_nearest():
    mask = np.zeros((4, 4), dtype=bool)
    mask[1:3, 1:3] = True
    src = Grid(UTM31, ORIGIN, (4, 4))
    fine = resample_mask(mask, src, Grid(UTM31, Affine(0.5, 0, ORIGIN.c, 0, -0.5, ORIGIN.f), (8, 8)))
    assert fine.sum() == 16 and fine[2:6, 2:6].all()


# --- the stage -----------------------------------------------------------------------------

def test_stage_writes_hand_computed_metrics_with_nodata(tmp_path):
    truth = write_dsm(tmp_path / "truth.tif", TRUTH, nodata=-9999.0)
    est = write_dsm(tmp_path / "est.tif", ESTIMATE, nodata=-32768.0)
    out = tmp_path / "eval"
    result = run_evaluate(EvaluateInputs([est], truth), out, EvaluateConfig(thresholds=(1.0, 2.5)))
    saved = json.loads((out / "metrics.json").read_text())
    for m in (result, saved):
        assert m["n_cells"] == 4
        assert m["mae"] == pytest.approx(0.875)
        assert m["le_1.0"] == pytest.approx(75.0) and m["le_2.5"] == pytest.approx(100.0)
        assert m["completeness"] == pytest.approx(80.0)
        assert m["units"]["mae"] == "m" and m["units"]["le_1.0"] == "percent"
    assert saved["rows"][0]["name"] == "est"
    assert (out / "report.md").exists() and (out / "config.toml").exists()
    for rel in saved["figures"].values():
        assert (out / rel).stat().st_size > 1000
    assert "| est |" in (out / "report.md").read_text()


def test_stage_with_mask_file(tmp_path):
    truth = write_dsm(tmp_path / "truth.tif", TRUTH)
    est = write_dsm(tmp_path / "est.tif", ESTIMATE)
    mask = np.ones(TRUTH.shape, dtype=np.uint8)
    mask[0, 2] = 0
    mask_path = write_raster(tmp_path / "mask.tif", mask, crs=UTM31, transform=ORIGIN)
    result = run_evaluate(EvaluateInputs([est], truth, mask=mask_path), tmp_path / "out", EvaluateConfig())
    assert result["n_cells"] == 3 and result["completeness"] == pytest.approx(75.0)
    assert result["bias"] == pytest.approx(0.5)


def test_mask_min_turns_a_view_count_into_a_mask(tmp_path, satpipe_cli):
    # a dsm_views-like count raster: cells seen by fewer than two views are left out
    truth = write_dsm(tmp_path / "truth.tif", TRUTH)
    est = write_dsm(tmp_path / "est.tif", ESTIMATE)
    views = np.array([[3, 2, 1], [2, 3, 0]], dtype=np.uint8)
    views_path = write_raster(tmp_path / "views.tif", views, crs=UTM31, transform=ORIGIN)
    seen = run_evaluate(EvaluateInputs([est], truth, mask=views_path), tmp_path / "a",
                        EvaluateConfig(mask_min=2))
    # truth-valid cells seen twice or more: (0,0) (0,1) (1,0); the estimate has all three
    assert seen["n_cells"] == 3 and seen["completeness"] == pytest.approx(100.0)
    assert seen["bias"] == pytest.approx(0.5) and seen["mask_min"] == 2
    nonzero = run_evaluate(EvaluateInputs([est], truth, mask=views_path), tmp_path / "b", EvaluateConfig())
    assert nonzero["n_cells"] == 4 and nonzero["completeness"] == pytest.approx(100.0)
    cli = satpipe_cli("evaluate", est, truth, "--mask", views_path, "--mask-min", "3", "--out", tmp_path / "c")
    assert cli.returncode == 0, cli.stderr
    assert json.loads((tmp_path / "c" / "metrics.json").read_text())["n_cells"] == 1
    bad = satpipe_cli("evaluate", est, truth, "--mask-min", "2", "--out", tmp_path / "d")
    assert bad.returncode != 0 and "--mask-min needs --mask" in bad.stderr
    assert not (tmp_path / "d").exists()


def test_estimate_grid_and_different_extent(tmp_path):
    # the estimate covers only the left half of the truth, on a grid offset by half a cell
    yy, xx = np.mgrid[0:20, 0:20].astype(float)
    truth = write_dsm(tmp_path / "truth.tif", 50.0 + xx + 2.0 * yy)
    ey, ex = np.mgrid[0:19, 0:9].astype(float)
    est = write_dsm(tmp_path / "est.tif", 50.0 + (ex + 0.5) + 2.0 * (ey + 0.5) + 1.0,
                    transform=ORIGIN @ Affine.translation(0.5, 0.5))
    on_truth = run_evaluate(EvaluateInputs([est], truth), tmp_path / "a", EvaluateConfig())
    on_est = run_evaluate(EvaluateInputs([est], truth), tmp_path / "b", EvaluateConfig(grid="estimate"))
    for m in (on_truth, on_est):
        assert m["bias"] == pytest.approx(1.0, abs=1e-5) and m["nmad"] == pytest.approx(0.0, abs=1e-5)
    # on the truth's grid: cells centred between valid estimate cells, (19 − 1) × (9 − 1) of 400
    assert on_truth["n_cells"] == 18 * 8
    assert on_truth["completeness"] == pytest.approx(100.0 * 18 * 8 / 400)
    assert on_est["n_cells"] == 19 * 9 and on_est["completeness"] == pytest.approx(100.0)


def test_cli_grid_option_picks_the_evaluation_grid(tmp_path, satpipe_cli):
    # the estimate covers the left half of the truth: completeness 50 % on the truth's grid, 100 % on its own
    truth = write_dsm(tmp_path / "truth.tif", np.full((8, 8), 100.0))
    est = write_dsm(tmp_path / "est.tif", np.full((8, 4), 101.0))
    for grid, completeness in (("truth", 50.0), ("estimate", 100.0)):
        out = tmp_path / grid
        proc = satpipe_cli("evaluate", est, truth, "--out", out, "--grid", grid)
        assert proc.returncode == 0, proc.stderr
        saved = json.loads((out / "metrics.json").read_text())
        assert saved["grid"] == grid and saved["completeness"] == pytest.approx(completeness)
    refused = satpipe_cli("evaluate", est, truth, "--out", tmp_path / "gt", "--grid", "gt")
    assert refused.returncode == 2 and "truth" in refused.stderr


def test_several_dsms_make_one_row_each(tmp_path, satpipe_cli):
    truth = write_dsm(tmp_path / "truth.tif", np.full((8, 8), 100.0))
    a = write_dsm(tmp_path / "a.tif", np.full((8, 8), 101.0))
    b = write_dsm(tmp_path / "b.tif", np.full((8, 8), 97.0))
    out = tmp_path / "out"
    proc = satpipe_cli("evaluate", a, b, "--gt", truth, "--out", out, "--names", "ours,theirs", "--thresholds", "2,5")
    assert proc.returncode == 0, proc.stderr
    assert "| ours |" in proc.stdout and "| theirs |" in proc.stdout
    saved = json.loads((out / "metrics.json").read_text())
    rows = {r["name"]: r for r in saved["rows"]}
    assert rows["ours"]["bias"] == pytest.approx(1.0) and rows["theirs"]["bias"] == pytest.approx(-3.0)
    assert rows["ours"]["le_2.0"] == 100.0 and rows["theirs"]["le_2.0"] == 0.0 and rows["theirs"]["le_5.0"] == 100.0
    assert (out / "figures" / "all_cumulative.png").exists()
    assert "mae" not in saved  # with several DSMs the metrics live in the rows only


def test_cli_prints_the_table_and_refuses_to_overwrite(tmp_path, satpipe_cli):
    truth = write_dsm(tmp_path / "truth.tif", TRUTH)
    est = write_dsm(tmp_path / "est.tif", ESTIMATE)
    out = tmp_path / "out"
    first = satpipe_cli("evaluate", est, truth, "--out", out)
    assert first.returncode == 0, first.stderr
    assert "0.875" in first.stdout and "completeness" in first.stdout
    again = satpipe_cli("evaluate", est, truth, "--out", out)
    assert again.returncode == 1 and "--overwrite" in again.stderr
    assert satpipe_cli("evaluate", est, truth, "--out", out, "--overwrite").returncode == 0


# --- bad input: one error line, exit code, nothing written ----------------------------------

def _refused(cli, tmp_path, est, truth, *extra, code=1, says=""):
    out = tmp_path / "refused"
    proc = cli("evaluate", est, truth, "--out", out, *extra)
    assert proc.returncode == code, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert says in lines[0], lines[0]
    assert not out.exists()
    return lines[0]


def test_no_overlap_is_refused(tmp_path, satpipe_cli):
    truth = write_dsm(tmp_path / "truth.tif", np.ones((5, 5)))
    far = write_dsm(tmp_path / "far.tif", np.ones((5, 5)), transform=ORIGIN @ Affine.translation(1000, 0))
    _refused(satpipe_cli, tmp_path, far, truth, says="do not overlap")


def test_all_nodata_and_nan_rasters_are_refused(tmp_path, satpipe_cli):
    truth = write_dsm(tmp_path / "truth.tif", np.ones((5, 5)))
    empty = write_dsm(tmp_path / "empty.tif", np.full((5, 5), NAN), nodata=-9999.0)
    nan = write_dsm(tmp_path / "nan.tif", np.full((5, 5), NAN))
    _refused(satpipe_cli, tmp_path, empty, truth, says="no valid cell")
    _refused(satpipe_cli, tmp_path, nan, truth, says="no valid cell")
    _refused(satpipe_cli, tmp_path, truth, nan, says="truth has no valid cell")


def test_truth_without_crs_is_refused(tmp_path, satpipe_cli):
    truth = write_raster(tmp_path / "truth.tif", np.ones((5, 5), dtype=np.float32))
    est = write_dsm(tmp_path / "est.tif", np.ones((5, 5)))
    _refused(satpipe_cli, tmp_path, est, truth, says="truth has no CRS")


@pytest.mark.parametrize("truth_kw, est_kw", [
    (dict(units="ft"), dict(units="m")),
    (dict(units="ft"), dict()),
    (dict(crs=CRS.from_string("EPSG:32631+6360")), dict(crs=CRS.from_string("EPSG:32631+5703"))),
    (dict(crs=CRS.from_string("EPSG:32631+6360")), dict(units="ft")),
])
def test_different_vertical_units_are_refused(satpipe_cli, tmp_path, truth_kw, est_kw):
    truth = write_dsm(tmp_path / "truth.tif", np.ones((5, 5)), **truth_kw)
    est = write_dsm(tmp_path / "est.tif", np.ones((5, 5)), **est_kw)
    _refused(satpipe_cli, tmp_path, est, truth, says="vertical units differ")


def test_same_non_metre_units_are_converted_to_metres(tmp_path):
    truth = write_dsm(tmp_path / "truth.tif", np.full((5, 5), 100.0), units="ft")
    est = write_dsm(tmp_path / "est.tif", np.full((5, 5), 110.0), units="foot")
    result = run_evaluate(EvaluateInputs([est], truth), tmp_path / "out", EvaluateConfig())
    assert result["bias"] == pytest.approx(10 * 0.3048, rel=1e-6)


def test_unknown_unit_and_usage_errors(tmp_path, satpipe_cli):
    truth = write_dsm(tmp_path / "truth.tif", np.ones((5, 5)), units="furlong")
    est = write_dsm(tmp_path / "est.tif", np.ones((5, 5)))
    _refused(satpipe_cli, tmp_path, est, truth, says="unknown vertical unit")
    good = write_dsm(tmp_path / "good.tif", np.ones((5, 5)))
    _refused(satpipe_cli, tmp_path, est, good, "--thresholds", "1,x", code=2, says="--thresholds")
    _refused(satpipe_cli, tmp_path, est, good, "--thresholds", "-1", code=2, says="positive")
    _refused(satpipe_cli, tmp_path, est, good, "--names", "a,b", code=2, says="--names")
    proc = satpipe_cli("evaluate", est, "--out", tmp_path / "x")
    assert proc.returncode == 2 and "--gt" in proc.stderr


def test_library_errors_are_satpipe_errors(tmp_path):
    truth = write_dsm(tmp_path / "truth.tif", np.ones((5, 5)))
    with pytest.raises(ConfigError):
        EvaluateConfig(max_shift=0).validate()
    with pytest.raises(InputError):
        run_evaluate(EvaluateInputs([tmp_path / "missing.tif"], truth), tmp_path / "o", EvaluateConfig())
    far = write_dsm(tmp_path / "far.tif", np.ones((5, 5)), transform=ORIGIN @ Affine.translation(1000, 0))
    with pytest.raises(GeometryError):
        run_evaluate(EvaluateInputs([far], truth), tmp_path / "o", EvaluateConfig())
    run_evaluate(EvaluateInputs([truth], truth), tmp_path / "o", EvaluateConfig())
    with pytest.raises(OutputExistsError):
        run_evaluate(EvaluateInputs([truth], truth), tmp_path / "o", EvaluateConfig())


def test_a_scene_folder_stands_for_its_dsm_product(tmp_path):
    from satpipe.io.scene import Scene, View, save_scene

    folder = tmp_path / "fused"
    write_dsm(folder / "dsm.tif", ESTIMATE)
    truth = write_dsm(tmp_path / "truth.tif", TRUTH)
    scene = Scene(views=[View(id="v1", image=folder / "dsm.tif", rpc={}, width=3, height=2)],
                  aoi={"type": "Polygon", "coordinates": []}, height_range=(0.0, 100.0),
                  products={"dsm": "dsm.tif"}, root=folder)
    save_scene(scene, folder)
    m = run_evaluate(EvaluateInputs([folder], truth), tmp_path / "out", EvaluateConfig())
    assert m["mae"] == pytest.approx(0.875) and m["estimate"] == str(folder / "dsm.tif")
