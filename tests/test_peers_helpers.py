"""bench/peers helpers (completeness, agreement, process-tree measurement, peer configs) on small
synthetic inputs; none of the peers needs to be installed."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

import numpy as np
import pyproj
import pytest
import rasterio
from affine import Affine

from satpipe.io.raster import write_raster
from satpipe.pipelines.crop import rpc_text
from tests.mvs_testkit import make_rpc

PEERS = Path(__file__).resolve().parents[1] / "bench" / "peers"


def _load(name: str) -> ModuleType:
    """bench/peers/<name>.py, imported as peers_<name> so that its plain name clashes with nothing.

    run.py puts bench/peers on sys.path to import its siblings; the path is restored after.
    """
    spec = importlib.util.spec_from_file_location(f"peers_{name}", PEERS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    saved_path = list(sys.path)
    try:
        spec.loader.exec_module(module)
    finally:
        sys.path[:] = saved_path
    return module


compare, measure, peer_configs, peers_run = _load("compare"), _load("measure"), _load("peer_configs"), _load("run")
agreement, polygon_area, roi_completeness = compare.agreement, compare.polygon_area, compare.roi_completeness
run_measured = measure.run_measured
cars_config, constant_dem, s2p_config = peer_configs.cars_config, peer_configs.constant_dem, peer_configs.s2p_config

EPSG = 32631
X0, Y0 = 500000.0, 4800000.0  # top-left corner of the test grids (UTM 31N)


def _dsm(path: Path, heights: np.ndarray, cell: float = 1.0, x0: float = X0, y0: float = Y0) -> Path:
    return write_raster(path, heights.astype(np.float32), crs=f"EPSG:{EPSG}",
                        transform=Affine(cell, 0, x0, 0, -cell, y0), nodata=float("nan"))


def _lonlat(xy: list[tuple[float, float]]) -> list[tuple[float, float]]:
    to_ll = pyproj.Transformer.from_crs(EPSG, 4326, always_xy=True)
    return [tuple(to_ll.transform(x, y)) for x, y in xy]


def test_polygon_area_of_a_rectangle():
    x = np.array([0.0, 4.0, 4.0, 0.0])
    y = np.array([0.0, 0.0, 3.0, 3.0])
    assert polygon_area(x, y) == pytest.approx(12.0)


def test_roi_completeness_counts_holes_and_the_part_outside_the_dsm(tmp_path):
    heights = np.full((100, 100), 50.0)
    heights[:, :20] = np.nan  # the left fifth is a hole
    path = _dsm(tmp_path / "dsm.tif", heights)
    # footprint: the left half of the DSM, widened by 50 m to the west (outside the DSM)
    ring = _lonlat([(X0 - 50, Y0), (X0 + 50, Y0), (X0 + 50, Y0 - 100), (X0 - 50, Y0 - 100)])
    # valid inside: columns 20..49 of 100 rows = 3000 m², over 100 m x 100 m
    assert roi_completeness(path, ring) == pytest.approx(30.0, abs=0.5)


def test_roi_completeness_leaves_out_cells_an_invalidity_mask_marks(tmp_path):
    path = _dsm(tmp_path / "dsm.tif", np.full((40, 40), 10.0))
    invalid = np.zeros((40, 40), dtype=np.uint8)
    invalid[:10] = 3
    mask = write_raster(tmp_path / "invalidity_mask.tif", invalid, crs=f"EPSG:{EPSG}",
                        transform=Affine(1.0, 0, X0, 0, -1.0, Y0))
    ring = _lonlat([(X0, Y0), (X0 + 40, Y0), (X0 + 40, Y0 - 40), (X0, Y0 - 40)])
    assert roi_completeness(path, ring) == pytest.approx(100.0, abs=1.0)
    assert roi_completeness(path, ring, mask) == pytest.approx(75.0, abs=1.0)


def test_agreement_removes_the_median_offset(tmp_path):
    rng = np.random.default_rng(0)
    b = 100.0 + rng.normal(0.0, 5.0, (60, 60))
    noise = rng.normal(0.0, 0.2, (60, 60))
    a = b + 0.8 + noise
    a[:5] = np.nan
    result = agreement(_dsm(tmp_path / "a.tif", a), _dsm(tmp_path / "b.tif", b))
    assert result["n_cells"] == 55 * 60
    assert result["median_offset"] == pytest.approx(0.8, abs=0.02)
    assert result["raw"]["median"] == pytest.approx(0.8, abs=0.05)
    assert result["centred"]["median"] == pytest.approx(0.6745 * 0.2, abs=0.02)
    assert result["centred"]["nmad"] == pytest.approx(0.2, abs=0.02)
    assert result["centred"]["le_1.0"] == pytest.approx(100.0)


def test_run_measured_sees_a_grandchild_and_the_exit_code(tmp_path):
    code = ("import subprocess, sys, time; "
            "p = subprocess.Popen([sys.executable, '-c', "
            "'b = bytearray(200 * 1024 * 1024); import time; time.sleep(1.0)']); "
            "p.wait(); sys.exit(3)")
    m = run_measured([sys.executable, "-c", code], tmp_path / "log.txt", interval=0.05)
    assert m.returncode == 3
    assert not m.timed_out
    assert m.peak_rss_tree_mib > 190  # the grandchild's 200 MiB, seen through the tree
    assert m.max_rss_single_mib > 190
    assert m.wall_s >= 1.0


def test_run_measured_kills_past_the_timeout(tmp_path):
    m = run_measured([sys.executable, "-c", "import time; time.sleep(30)"], tmp_path / "log.txt",
                     timeout_s=0.5, interval=0.05)
    assert m.timed_out
    assert m.returncode != 0
    assert m.wall_s < 10


def test_constant_dem_covers_the_footprint_and_is_not_flat(tmp_path):
    ring = [(5.44, 43.26), (5.45, 43.26), (5.45, 43.25), (5.44, 43.25)]
    path = constant_dem(tmp_path / "dem.tif", ring, 180.0)
    with rasterio.open(path) as ds:
        heights = ds.read(1)
        left, bottom, right, top = ds.bounds
        assert ds.crs.to_epsg() == 4326
    assert left < 5.44 and right > 5.45 and bottom < 43.25 and top > 43.26
    assert heights.min() == pytest.approx(179.99, abs=1e-3)
    assert heights.max() == pytest.approx(180.01, abs=1e-3)
    assert np.ptp(heights, axis=0).max() == 0  # constant along each column: a west-east ramp


def test_peer_configs_set_what_the_comparison_needs(tmp_path):
    images = [tmp_path / "ref.tif", tmp_path / "other.tif"]
    cfg = s2p_config(images, {"x": 1, "y": 2, "w": 3, "h": 4}, tmp_path / "out",
                     {"out_dir": "elsewhere", "tile_size": 300, "roi": {"x": 9}}, 0.5, 2)
    assert cfg["images"][0]["img"] == str(images[0]) and cfg["roi"] == {"x": 1, "y": 2, "w": 3, "h": 4}
    assert cfg["disp_range_method"] == "sift" and cfg["exogenous_dem"] is None and cfg["tile_size"] == 300
    assert "full_img" not in cfg and cfg["out_dir"] == str(tmp_path / "out")
    assert s2p_config(images, None, tmp_path, {}, 2.1, 1)["full_img"] is True

    ring = _lonlat([(X0, Y0), (X0 + 40, Y0), (X0 + 40, Y0 - 40)])
    cars = cars_config({"ref": images[0], "other": images[1]}, [("ref", "other")], ring, tmp_path / "dem.tif",
                       tmp_path / "out", EPSG, 2)
    roi = cars["input"]["roi"]
    assert roi["crs"]["properties"]["name"] == f"EPSG:{EPSG}"
    x, y = roi["features"][0]["geometry"]["coordinates"][0][1]
    assert (x, y) == (pytest.approx(X0 + 40, abs=1e-3), pytest.approx(Y0, abs=1e-3))
    assert cars["output"]["geoid"] is False and "resolution" not in cars["output"]
    assert cars["input"]["initial_elevation"]["geoid"] is None
    assert cars["input"]["pairing"] == [["ref", "other"]]


def test_a_scene_whose_sidecar_has_units_is_refused_for_the_peers(tmp_path):
    rpc = make_rpc(32, 2.0)
    image = write_raster(tmp_path / "images" / "v0.tif", np.zeros((32, 32), np.uint16), rpc=rpc)
    sidecar = image.with_suffix(".rpc")
    sidecar.write_text(rpc_text(rpc))
    peers_run._check_rpc_readable_by_peers(image)  # GDAL reads the sidecar; plain numbers pass
    with_units = [line + (" pixels" if line.startswith(("LINE_OFF", "SAMP_OFF")) else "")
                  for line in rpc_text(rpc).splitlines()]
    sidecar.write_text("\n".join(with_units) + "\n")
    with pytest.raises(RuntimeError, match="not a number"):
        peers_run._check_rpc_readable_by_peers(image)


def test_agreement_within_a_mask_counts_only_its_cells(tmp_path):
    b = np.full((40, 40), 100.0)
    a = b + 0.5
    a[:, :10] += 4.0  # wrong by 4.5 m in the first ten columns
    a[:10, 10:] = np.nan  # a hole outside them
    within = np.zeros((40, 40), dtype=bool)
    within[:, 10:] = True  # the cells two views see
    whole = agreement(_dsm(tmp_path / "a.tif", a), _dsm(tmp_path / "b.tif", b))["raw"]
    seen = agreement(_dsm(tmp_path / "a.tif", a), _dsm(tmp_path / "b.tif", b), within)["raw"]
    assert whole["mae"] == pytest.approx((400 * 4.5 + 900 * 0.5) / 1300)
    assert seen["mae"] == pytest.approx(0.5)
    assert whole["completeness"] == pytest.approx(100 * 1300 / 1600)
    assert seen["completeness"] == pytest.approx(100 * 900 / 1200)
