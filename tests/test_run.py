"""`satpipe run`: the chained pipeline on a small synthetic scene, its cache, resume and Dask.

Mechanics use tiny randomly initialised weights (fast, any accuracy); the accuracy test uses
the shipped weights and is skipped while they are absent.
"""

from __future__ import annotations

import fcntl
import json
import os
import shutil
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import rasterio
import torch

from satpipe.errors import ConfigError, InputError, ResourceError
from satpipe.mvs.model import ModelConfig, TSSatMVSNet
from satpipe.mvs.weights_file import default_weights_path, save_weights
from satpipe.pipelines.run import (LOCK_FILE, RunCallbacks, load_run_config, plan_run, run_pipeline)

REPO = Path(__file__).resolve().parents[1]
INFER = {"tile": 64, "overlap": 16, "device": "cpu"}


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    """A folder with a 128 px synthetic scene, tiny weights and a config file using relative paths."""
    from satpipe.pipelines.synth import run_synth
    from satpipe.synth.scene import SceneConfig

    root = tmp_path_factory.mktemp("run")
    run_synth(None, root / "scene", SceneConfig(preset="hills", seed=3, size=128))
    torch.manual_seed(0)
    save_weights(TSSatMVSNet(ModelConfig(planes=[16, 8, 4])).eval(), root / "w.pt")
    (root / "cfg").mkdir()
    (root / "cfg" / "run.toml").write_text(textwrap.dedent("""\
        scene = "../scene"
        truth = "../scene/gt/dsm.tif"

        [infer]
        weights = "../w.pt"
        tile = 64
        overlap = 16
        device = "cpu"

        [fuse_dsm]
        # random weights: views that disagree everywhere; keep what any two agree on
        min_view_share = 0.0
        """))
    (root / "runs").mkdir()
    return root


def _config(root: Path, out: Path, **changes):
    return load_run_config(root / "cfg" / "run.toml", {"out": str(out), **changes})


@pytest.fixture(scope="module")
def baseline(root):
    """One uninterrupted serial run, with the events its callbacks saw."""
    events = {"plan": [], "stage": [], "tiles": {}}
    callbacks = RunCallbacks(
        plan=lambda plan: events["plan"].append([s.name for s in plan]),
        stage=lambda s, e: events["stage"].append((s.name, e)),
        tiles=lambda s, done, total: events["tiles"].setdefault(s.name, []).append((done, total)))
    result = run_pipeline(_config(root, root / "runs" / "base"), callbacks=callbacks)
    return result, events


def _copy(result, root: Path, name: str) -> Path:
    """A copy of a finished run beside it (same depth: the relative paths inside still hold)."""
    dst = root / "runs" / name
    shutil.copytree(result.folder, dst)
    return dst


def _computed(result) -> list[str]:
    return [r.stage for r in result.stages if not r.cached]


@pytest.mark.slow
def test_end_to_end_on_a_synthetic_scene(root, baseline):
    result, events = baseline
    names = ["adjust", "select-views", "infer", "fuse-dsm", "evaluate"]
    assert [r.stage for r in result.stages] == names and _computed(result) == names
    with rasterio.open(result.dsm) as ds:
        assert ds.crs is not None and ds.crs.to_epsg() // 100 in (326, 327)
        dsm = ds.read(1, masked=True)
    scene = json.loads((root / "scene" / "scene.json").read_text())
    lo, hi = scene["height_range"]
    valid = dsm.compressed()
    # any weights: heights come from hypotheses inside the scene's height range
    assert valid.size > 0.5 * dsm.size and lo - 1 <= valid.min() and valid.max() <= hi + 1
    metrics = json.loads((result.folder / "evaluate" / "metrics.json").read_text())
    assert metrics["rows"][0]["completeness"] > 50
    summary = json.loads((result.folder / "summary.json").read_text())
    assert summary["cache"] == {"hits": 0, "computed": 5} and not summary["all_cached"]
    assert summary["dsm"] == "dsm.tif" and all(s["peak_rss_mb"] > 0 for s in summary["stages"])
    assert summary["stages"][2]["figures"]["views"] == 3
    log = (result.folder / "run.log").read_text()
    assert "stage infer: running" in log and "run finished" in log
    saved = load_run_config(result.folder / "config.toml")  # the resolved config reruns as it is
    assert Path(saved.scene) == root / "scene" and Path(saved.infer["weights"]) == root / "w.pt"
    assert events["plan"] == [names]
    assert events["stage"] == [(n, e) for n in names for e in ("start", "done")]
    infer_ticks = events["tiles"]["infer"]
    assert infer_ticks[-1] == (27, 27) and len(infer_ticks) == 27  # 3 views of 3 x 3 tiles
    assert events["tiles"]["fuse-dsm"][-1][0] == events["tiles"]["fuse-dsm"][-1][1]


@pytest.mark.slow
def test_second_identical_run_reuses_every_stage(root, baseline):
    result, _ = baseline
    folder = _copy(result, root, "again")
    start = time.perf_counter()
    again = run_pipeline(_config(root, folder))
    seconds = time.perf_counter() - start
    assert _computed(again) == [] and all(r.cached for r in again.stages)
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["all_cached"] and summary["cache"] == {"hits": 5, "computed": 0}
    assert seconds < 0.1 * result.wall_seconds, (seconds, result.wall_seconds)
    assert (folder / "dsm.tif").read_bytes() == result.dsm.read_bytes()


@pytest.mark.slow
def test_changing_the_fusion_resolution_reruns_only_fusion_and_evaluation(root, baseline):
    result, _ = baseline
    folder = _copy(result, root, "coarser")
    config = _config(root, folder)
    config.fuse_dsm = {"resolution": 4.0}
    changed = run_pipeline(config)
    assert _computed(changed) == ["fuse-dsm", "evaluate"]
    with rasterio.open(changed.dsm) as ds:
        assert ds.res == (4.0, 4.0)


@pytest.mark.slow
def test_force_recomputes_from_a_stage_on_with_the_same_bytes(root, baseline):
    result, _ = baseline
    folder = _copy(result, root, "forced")
    forced = run_pipeline(_config(root, folder), force="infer")
    assert _computed(forced) == ["infer", "fuse-dsm", "evaluate"]
    assert forced.dsm.read_bytes() == result.dsm.read_bytes()


@pytest.mark.slow
def test_weights_are_part_of_the_infer_key(root, baseline):
    result, _ = baseline
    folder = result.folder
    same = root / "same_weights.pt"
    shutil.copyfile(root / "w.pt", same)
    config = _config(root, folder)
    config.infer = {**config.infer, "weights": str(same)}
    assert all(s.cached for s in plan_run(config))  # same contents elsewhere: still cached
    torch.manual_seed(1)
    other = save_weights(TSSatMVSNet(ModelConfig(planes=[16, 8, 4])).eval(), root / "other.pt")
    config.infer = {**config.infer, "weights": str(other)}
    plan = plan_run(config)
    assert [s.name for s in plan if s.cached] == ["adjust", "select-views"]


_KILL_ON_SECOND_HEIGHTS_MAP = """
import os, signal, sys
from pathlib import Path
from satpipe.io import atomic
seen = []
def hook(final):
    final = Path(final)
    if final.parent.name == "heights":
        seen.append(final.name)
        if len(seen) == 2:
            os.kill(os.getpid(), signal.SIGKILL)
atomic.set_fault_hook(hook)
from satpipe.cli import main
main(sys.argv[1:])
"""


@pytest.mark.slow
def test_a_run_killed_during_infer_resumes_to_the_same_dsm(root, baseline, tmp_path):
    result, _ = baseline
    folder = _copy(result, root, "killed")
    script = tmp_path / "killer.py"
    script.write_text(_KILL_ON_SECOND_HEIGHTS_MAP)
    proc = subprocess.run([sys.executable, str(script), "run", str(root / "cfg" / "run.toml"), "--out", str(folder),
                           "--force", "infer"], capture_output=True, text=True, cwd=REPO, timeout=300)
    assert proc.returncode == -9, proc.stderr
    # killed inside infer: earlier stages complete, infer and later not, no finished-run files
    assert (folder / "adjust" / ".stage.json").exists() and not (folder / "infer" / ".stage.json").exists()
    assert not (folder / "fuse-dsm" / ".stage.json").exists()
    assert not (folder / "summary.json").exists() and not (folder / "dsm.tif").exists()
    assert (folder / "infer" / "heights" / "v0.tif").exists()  # the first view was written before the kill
    resumed = run_pipeline(_config(root, folder))
    assert _computed(resumed) == ["infer", "fuse-dsm", "evaluate"]
    assert resumed.dsm.read_bytes() == result.dsm.read_bytes()


@pytest.mark.slow
def test_local_dask_cluster_gives_the_serial_dsm(root, baseline):
    result, _ = baseline
    dask_run = run_pipeline(_config(root, root / "runs" / "dask", scheduler="local:2"))
    assert _computed(dask_run) == ["adjust", "select-views", "infer", "fuse-dsm", "evaluate"]
    for view in ("v0", "v1", "v2"):
        path = Path("infer") / "heights" / f"{view}.tif"
        assert (dask_run.folder / path).read_bytes() == (result.folder / path).read_bytes()
    assert dask_run.dsm.read_bytes() == result.dsm.read_bytes()


@pytest.mark.slow
def test_accuracy_with_the_shipped_weights(root, tmp_path):
    """The shipped network on an unseen synthetic scene: the DSM near the exact truth."""
    if not default_weights_path().exists():
        pytest.skip("the shipped weights (satpipe/weights/ts_satmvsnet.pt) are not there yet")
    config = _config(root, tmp_path / "shipped")
    config.infer = {"tile": 128, "device": "cpu"}
    result = run_pipeline(config)
    row = result.metrics["rows"][0]
    assert row["median"] < 2.5  # median |Δ| under about one GSD (2.1 m)
    assert row["completeness"] > 80


def test_paths_in_a_file_are_relative_to_it_and_on_the_command_line_to_the_cwd(tmp_path, monkeypatch):
    (tmp_path / "conf").mkdir()
    (tmp_path / "conf" / "a.toml").write_text('images = ["../data/x.tif"]\ntruth = "t.tif"\n'
                                             '[crop]\nwindow = [0, 0, 10, 10]\ndem = "dem.tif"\n')
    monkeypatch.chdir(tmp_path)
    run = load_run_config("conf/a.toml")
    assert run.images == [str(tmp_path / "data" / "x.tif")] and run.truth == str(tmp_path / "conf" / "t.tif")
    assert run.crop["dem"] == str(tmp_path / "conf" / "dem.tif")
    assert run.out == str(tmp_path / "runs" / "a")  # default: runs/<config name> in the working directory
    run = load_run_config("conf/a.toml", {"truth": "other.tif", "out": "r"}, {"bbox": (1, 2, 3, 4)})
    assert run.truth == str(tmp_path / "other.tif") and run.out == str(tmp_path / "r")
    assert run.crop["bbox"] == [1, 2, 3, 4] and "window" not in run.crop  # a command-line AOI replaces the file's
    run = load_run_config("conf/a.toml", {}, {"geojson": "aoi.geojson", "height_range": (10.0, 20.0)})
    assert run.crop["geojson"] == str(tmp_path / "aoi.geojson") and "window" not in run.crop
    assert run.crop["height_range"] == [10.0, 20.0] and "dem" not in run.crop  # and so does a height source
    run = load_run_config("conf/a.toml", {}, {"dem": "other_dem.tif"})
    assert run.crop["dem"] == str(tmp_path / "other_dem.tif") and run.crop["window"] == [0, 0, 10, 10]
    run = load_run_config("conf/a.toml", {"scene": "s"})  # so does a starting point
    assert run.scene == str(tmp_path / "s") and run.images == []


def test_inconsistent_runs_are_refused(root, tmp_path):
    with pytest.raises(ConfigError, match="not both"):
        plan_run(load_run_config(None, {"scene": str(root / "scene"), "images": ["a.tif"], "out": "x"}))
    with pytest.raises(ConfigError, match="give the images"):
        plan_run(load_run_config(None, {"out": "x"}))
    with pytest.raises(ConfigError, match="not a stage of this run"):
        plan_run(load_run_config(None, {"scene": str(root / "scene"), "out": "x"}), force="evaluate")
    with pytest.raises(ConfigError, match="only adjust and select-views"):
        load_run_config(None, {"scene": str(root / "scene"), "skip": ["infer"]})
    with pytest.raises(InputError, match="truth DSM not found"):
        plan_run(load_run_config(None, {"scene": str(root / "scene"), "truth": str(tmp_path / "no.tif")}))
    bad = tmp_path / "bad.toml"
    bad.write_text('scene = "s"\n[infer]\ntile = "big"\n')
    with pytest.raises(ConfigError, match="infer.tile"):
        plan_run(load_run_config(bad))


def test_a_busy_run_folder_is_refused(root, tmp_path):
    folder = tmp_path / "busy"
    folder.mkdir()
    fd = os.open(folder / LOCK_FILE, os.O_RDWR | os.O_CREAT)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        with pytest.raises(ResourceError, match="another satpipe run"):
            run_pipeline(_config(root, folder))
    finally:
        os.close(fd)


def test_cli_dry_run_prints_the_plan_and_writes_nothing(root, tmp_path):
    out = tmp_path / "dry"
    proc = subprocess.run([sys.executable, "-m", "satpipe.cli", "run", str(root / "cfg" / "run.toml"), "--out",
                           str(out), "--dry-run"], capture_output=True, text=True, cwd=REPO, timeout=120)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    for name in ("adjust", "select-views", "infer", "fuse-dsm", "evaluate"):
        assert any(line.split()[:2] == [name, "to"] for line in lines), proc.stdout
    assert f"{out}/fuse-dsm/dsm.tif" in proc.stdout and "0 stage(s) cached, 5 to compute" in proc.stdout
    assert not out.exists()
    proc = subprocess.run([sys.executable, "-m", "satpipe.cli", "run", str(root / "cfg" / "run.toml"), "--out",
                           str(out), "--force", "crop", "--dry-run"], capture_output=True, text=True, cwd=REPO,
                          timeout=120)
    assert proc.returncode == 2 and "not a stage of this run" in proc.stderr and "Traceback" not in proc.stderr


@pytest.mark.slow
def test_cli_run_from_images_with_a_window(root, tmp_path):
    """The full chain from crop: images and AOI on the command line, the rest from flags."""
    images = [str(root / "scene" / "images" / f"v{i}.tif") for i in range(3)]
    out = tmp_path / "from_images"
    proc = subprocess.run([sys.executable, "-m", "satpipe.cli", "run", *images, "--window", "16", "16", "96", "96",
                           "--weights", str(root / "w.pt"), "--out", str(out), "-q"],
                          capture_output=True, text=True, cwd=REPO, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == f"DSM: {out / 'dsm.tif'}"  # -q: only the DSM path
    summary = json.loads((out / "summary.json").read_text())
    assert [s["stage"] for s in summary["stages"]] == ["crop", "adjust", "select-views", "infer", "fuse-dsm"]
    with rasterio.open(out / "dsm.tif") as ds:
        assert np.isfinite(ds.read(1, masked=True).compressed()).all()


def test_cli_run_from_images_alone(root, tmp_path):
    """Images and nothing else: the AOI is the ground the views share, the height range where they match."""
    images = [str(root / "scene" / "images" / f"v{i}.tif") for i in range(3)]
    out = tmp_path / "images_only"
    proc = subprocess.run([sys.executable, "-m", "satpipe.cli", "-q", "run", *images, "--weights", str(root / "w.pt"),
                           "--out", str(out)], capture_output=True, text=True, cwd=REPO, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == f"DSM: {out / 'dsm.tif'}"  # -q before the command: as after it
    crop = json.loads((out / "crop" / "scene.json").read_text())
    assert crop["info"]["crop"]["aoi_from"] == "overlap"
    assert crop["info"]["crop"]["height_range_from"] == "matches", crop["info"]
    with rasterio.open(out / "dsm.tif") as ds:
        assert np.isfinite(ds.read(1, masked=True).compressed()).size > 0


@pytest.mark.parametrize("name", ["pleiades", "zy3", "worldview"])
def test_ready_made_configs_are_valid(name):
    """Every table of pipelines/<name>.toml builds its stage's config."""
    from satpipe.pipelines.run import STAGES, _stage_config

    run = load_run_config(REPO / "pipelines" / f"{name}.toml")
    assert run.out == str(Path.cwd() / "runs" / name)
    if name != "pleiades":  # images and the AOI come from the command line
        assert not run.images
        run = load_run_config(REPO / "pipelines" / f"{name}.toml", {"images": ["a.tif"]}, {"bbox": (0, 0, 1, 1)})
    for stage in STAGES:
        _stage_config(stage, run)


def test_scene_input_key_follows_the_files_the_scene_lists(tmp_path):
    from satpipe.pipelines.synth import run_synth
    from satpipe.synth.scene import SceneConfig

    scene = tmp_path / "scene"
    run_synth(None, scene, SceneConfig(size=64, seed=5))
    run = load_run_config(None, {"scene": str(scene), "out": str(tmp_path / "r")})
    keys = [s.key for s in plan_run(run)]
    (scene / "notes.txt").write_text("not part of the scene")
    assert [s.key for s in plan_run(run)] == keys  # a file the scene does not list changes nothing
    image = scene / "images" / "v1.tif"
    with rasterio.open(image, "r+") as ds:
        pixels = ds.read(1)
        pixels[0, 0] += 1
        ds.write(pixels, 1)
    assert all(a != b for a, b in zip(keys, [s.key for s in plan_run(run)]))
