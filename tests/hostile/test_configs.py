"""Bad configuration: unknown keys, wrong types, unreadable files, out-of-range values, bad AOIs and heights."""

from __future__ import annotations

import json

import numpy as np
import pytest
from rasterio.transform import from_origin

from tests.mvs_testkit import LAT0, LON0

from .conftest import BBOX_ARGS, assert_fails, assert_no_result, run_cli, write_dsm

#: a minimal valid command line per command, given its inputs; the config file is added to it
COMMANDS = {
    "crop": lambda c: ["crop", *c["views"], *BBOX_ARGS, "--out", c["out"]],
    "adjust": lambda c: ["adjust", c["scene"], "--out", c["out"]],
    "select-views": lambda c: ["select-views", c["scene"], "--out", c["out"]],
    "infer": lambda c: ["infer", c["scene"], "--out", c["out"]],
    "fuse-dsm": lambda c: ["fuse-dsm", c["scene"], "--out", c["out"]],
    "evaluate": lambda c: ["evaluate", c["dsm"], "--gt", c["dsm"], "--out", c["out"]],
    "synth": lambda c: ["synth", "--out", c["out"]],
    "synth dataset": lambda c: ["synth", "dataset", "--out", c["out"]],
}


@pytest.fixture
def inputs(tmp_path, views, good_scene, dsms):
    return {"views": views[:2], "scene": good_scene, "dsm": dsms["truth"], "out": tmp_path / "out"}


def _with_config(command, inputs, config):
    args = COMMANDS[command](inputs)
    return [*args, "--config", config]


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_unknown_key_in_config_file(capsys, tmp_path, inputs, command):
    config = tmp_path / "typo.toml"
    config.write_text("overwirte = true\n")
    outcome = run_cli(capsys, *_with_config(command, inputs, config))
    assert_fails(outcome, 2, "typo.toml", "unknown config key 'overwirte'")
    assert_no_result(inputs["out"])


@pytest.mark.parametrize("command,body,needle", [
    ("crop", "margin = 'wide'\n", "'margin': expected an integer"),
    ("fuse-dsm", "resolution = [1, 2]\n", "'resolution'"),
    ("evaluate", "align = 'yes'\n", "'align': expected true or false"),
    ("infer", "tile = 5.5\n", "'tile': expected an integer"),
    ("synth", "camera = 'pinhole'\n", "'camera'"),
])
def test_wrong_type_in_config_file(capsys, tmp_path, inputs, command, body, needle):
    config = tmp_path / "types.toml"
    config.write_text(body)
    assert_fails(run_cli(capsys, *_with_config(command, inputs, config)), 2, "types.toml", needle)
    assert_no_result(inputs["out"])


@pytest.mark.parametrize("content,needle", [
    (b"margin = [\n", "not valid TOML"),
    (b"\xff\xfe\x00m\x00a\x00r", "not UTF-8"),
    (b"= 3\n", "not valid TOML"),
], ids=["unclosed", "utf16", "no_key"])
def test_unreadable_config_file(capsys, tmp_path, inputs, content, needle):
    config = tmp_path / "bad.toml"
    config.write_bytes(content)
    assert_fails(run_cli(capsys, *_with_config("crop", inputs, config)), 2, "bad.toml", needle)
    assert_no_result(inputs["out"])


def test_missing_config_file(capsys, tmp_path, inputs):
    config = tmp_path / "absent.toml"
    assert_fails(run_cli(capsys, *_with_config("crop", inputs, config)), 2, "absent.toml", "not found")


def test_run_config_unknown_stage_key(capsys, tmp_path, good_scene):
    config = tmp_path / "run.toml"
    config.write_text(f'scene = "{good_scene}"\nout = "{tmp_path / "run"}"\n[infer]\ntiles = 64\n')
    assert_fails(run_cli(capsys, "run", config), 2, "unknown config key 'infer.tiles'")
    assert_no_result(tmp_path / "run")


def test_run_config_unknown_top_key(capsys, tmp_path, good_scene):
    config = tmp_path / "run.toml"
    config.write_text(f'scene = "{good_scene}"\n[fuse]\nresolution = 1.0\n')
    assert_fails(run_cli(capsys, "run", config), 2, "run.toml", "unknown config key 'fuse'")


@pytest.mark.parametrize("args,needle", [
    (["crop", "{v0}", "{v1}", *BBOX_ARGS, "--margin", "-3"], "--margin must be >= 0"),
    (["crop", "{v0}", "{v1}", "--out", "{out}", *BBOX_ARGS, "--window", "0", "0", "8", "8"],
     "one of --bbox, --geojson, --window, not several"),
    (["infer", "{scene}", "--tile", "50"], "tile must be a multiple of 16"),
    (["infer", "{scene}", "--tile", "64"], "overlap must be in [0, tile"),
    (["fuse-dsm", "{scene}", "--resolution", "-1"], "must be > 0 metres"),
    (["fuse-dsm", "{scene}", "--heights", "{scene}/gt/heights", "--scheduler", "carrier-pigeon"], "expected serial, local[:N] or tcp://"),
    (["evaluate", "{dsm}", "--gt", "{dsm}", "--thresholds", "one,two"], "--thresholds must be numbers"),
    (["evaluate", "{dsm}", "--gt", "{dsm}", "--thresholds", "-1"], "positive metres"),
    (["select-views", "{scene}", "--n-views", "1"], "n_views must be >= 2"),
    (["adjust", "{scene}", "--min-tie-points", "-1"], "min_tie_points must be >= 3"),
    (["synth", "--size", "0"], "size must be in"),
    (["synth", "--lat", "95", "--size", "64"], "latitude must be within [-90, 90]"),
    (["synth", "dataset", "--n", "0"], "n must be at least 1"),
], ids=["crop_margin", "crop_no_aoi", "infer_tile", "infer_overlap", "fuse_resolution", "fuse_scheduler",
        "evaluate_thresholds", "evaluate_negative", "select_n", "adjust_ties", "synth_size", "synth_lat",
        "dataset_n"])
def test_value_out_of_range(capsys, tmp_path, inputs, args, needle):
    subst = {"v0": inputs["views"][0], "v1": inputs["views"][1], "scene": inputs["scene"], "dsm": inputs["dsm"],
             "out": inputs["out"]}
    argv = [a.format(**subst) if isinstance(a, str) else a for a in args]
    if "--out" not in argv:
        argv += ["--out", inputs["out"]]
    assert_fails(run_cli(capsys, *argv), 2, needle)
    assert_no_result(inputs["out"])


@pytest.mark.parametrize("heights,needle", [
    (["1200", "900"], "empty or inverted"),
    (["500", "500"], "empty or inverted"),
    (["-1e9", "1e9"], "beyond the Earth's surface heights"),
    (["90000", "120000"], "beyond the Earth's surface heights"),
    (["nan", "100"], "empty or inverted"),
])
def test_bad_height_range(capsys, tmp_path, views, heights, needle):
    out = tmp_path / "out"
    outcome = run_cli(capsys, "crop", *views, *BBOX_ARGS, "--height-range", *heights, "--out", out)
    assert_fails(outcome, 1, needle)
    assert_no_result(out)


@pytest.mark.parametrize("bbox,needle", [
    ((LON0 + 1.0, LAT0 + 1.0, LON0 + 1.001, LAT0 + 1.001), "lies outside"),
    ((179.9, LAT0, -179.9, LAT0 + 0.1), "antimeridian"),
    ((LON0, LAT0 + 3e-4, LON0 + 3e-4, LAT0), "inverted"),
    ((LON0, 89.9, LON0 + 1, 95.0), "latitude outside [-90, 90]"),
], ids=["outside_all_views", "antimeridian", "inverted", "beyond_pole"])
def test_bad_aoi_box(capsys, tmp_path, views, bbox, needle):
    out = tmp_path / "out"
    outcome = run_cli(capsys, "crop", *views, "--bbox", *map(str, bbox), "--out", out)
    assert_fails(outcome, 1, needle)
    assert_no_result(out)


@pytest.mark.parametrize("geometry,needle", [
    ({"type": "Polygon", "coordinates": [[[179.99, 10], [-179.99, 10], [-179.99, 10.01], [179.99, 10.01]]]},
     "crosses the antimeridian"),
    ({"type": "Point", "coordinates": [LON0, LAT0]}, "not a polygon"),
    ({"type": "Polygon", "coordinates": [[[LON0, LAT0], [LON0 + 1e-4, LAT0]]]}, "fewer than 3 vertices"),
    ({"type": "Polygon", "coordinates": [[["east", "north"], [1, 2], [3, 4]]]}, "not [lon, lat] pairs"),
    ({"type": "FeatureCollection", "features": []}, "holds 0 polygons"),
], ids=["antimeridian", "point", "two_vertices", "strings", "no_features"])
def test_bad_aoi_geojson(capsys, tmp_path, views, geometry, needle):
    aoi = tmp_path / "aoi.geojson"
    aoi.write_text(json.dumps(geometry))
    out = tmp_path / "out"
    outcome = run_cli(capsys, "crop", *views, "--geojson", aoi, "--out", out)
    assert_fails(outcome, 1, "aoi.geojson", needle)
    assert_no_result(out)


def _dem(path, heights, **kwargs):
    geo = from_origin(LON0 - 0.01, LAT0 + 0.01, 1e-4, 1e-4)
    return write_dsm(path, heights, **{"crs": "EPSG:4326", "transform": geo, **kwargs})


@pytest.mark.parametrize("make,needle", [
    (lambda p: write_dsm(p, np.full((200, 200), 1000.0), crs=None), "DEM has no CRS"),
    (lambda p: _dem(p, np.full((200, 200), -9999.0)), "no valid heights"),
    (lambda p: _dem(p, np.full((200, 200), 40000.0)), "beyond the Earth's surface heights"),
    (lambda p: write_dsm(p, np.full((50, 50), 1000.0), crs="EPSG:4326",
                         transform=from_origin(LON0 + 5, LAT0 + 5, 1e-4, 1e-4)), "does not cover the AOI"),
], ids=["no_crs", "all_nodata", "feet_or_worse", "elsewhere"])
def test_bad_dem(capsys, tmp_path, views, make, needle):
    dem = make(tmp_path / "dem.tif")
    out = tmp_path / "out"
    outcome = run_cli(capsys, "crop", *views, *BBOX_ARGS, "--dem", dem, "--out", out)
    assert_fails(outcome, 1, "dem.tif", needle)
    assert_no_result(out)


def test_run_with_images_and_scene(capsys, tmp_path, views, good_scene):
    outcome = run_cli(capsys, "run", views[0], "--scene", good_scene, "--out", tmp_path / "run")
    assert_fails(outcome, 2, "not both")
    assert_no_result(tmp_path / "run")


def test_run_input_not_found(capsys, tmp_path):
    outcome = run_cli(capsys, "run", "--scene", tmp_path / "nowhere", "--out", tmp_path / "run")
    assert_fails(outcome, 1, "nowhere", "not found")
    assert_no_result(tmp_path / "run")


def test_demo_without_real_data(capsys, tmp_path):
    outcome = run_cli(capsys, "demo", "--real", "--data", tmp_path / "nothing", "--out", tmp_path / "demo")
    assert_fails(outcome, 1, "no Pléiades triplet found", "nothing")
    assert_no_result(tmp_path / "demo")


def test_train_resume_without_a_run(capsys, tmp_path):
    outcome = run_cli(capsys, "train", "--resume", "--out", tmp_path / "run")
    assert_fails(outcome, 1, "cannot resume")
    assert_no_result(tmp_path / "run")


@pytest.mark.parametrize("body,code,needle", [
    ("iterationz = 3\n", 2, "unknown config key 'iterationz'"),
    ("iterations = 2\n", 2, "no training data"),
    ('iterations = 2\n[data]\nscenes = ["{missing}"]\n', 1, "no scene.json here"),
    ('iterations = 2\n[data]\npatch = 40\n', 2, "data.patch must be a multiple of 16"),
], ids=["unknown_key", "no_data", "missing_scene", "patch"])
def test_bad_training_config(capsys, tmp_path, body, code, needle):
    config = tmp_path / "train.toml"
    config.write_text(body.format(missing=tmp_path / "missing"))
    out = tmp_path / "run"
    assert_fails(run_cli(capsys, "train", config, "--out", out), code, needle)
    assert not (out / "weights.pt").exists() and not (out / "summary.json").exists()
