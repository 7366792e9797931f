"""`satpipe infer`: tiling, outputs and their geometry, bad input."""

import json
import logging
import subprocess
import sys

import numpy as np
import pytest
import rasterio
import torch

from satpipe.errors import GeometryError, InputError, OutputExistsError
from satpipe.io.pairs import Pair, Source, save_pairs
from satpipe.io.scene import load_scene, save_scene
from satpipe.mvs.inference import plan_tiles
from satpipe.mvs.model import ModelConfig, TSSatMVSNet
from satpipe.mvs.weights_file import default_weights_path, save_weights
from satpipe.pipelines.infer import InferConfig, run_infer
from tests.mvs_testkit import make_rpc, write_scene_folder

SMALL = dict(planes=[16, 8, 4])


@pytest.mark.parametrize("size,tile,overlap", [(100, 32, 8), (96, 96, 16), (250, 64, 32), (20, 64, 16)])
def test_kept_parts_partition_the_image(size, tile, overlap):
    tiles = plan_tiles(size, size + 7, tile, overlap)
    cover = np.zeros((size + 7, size), int)
    for t in tiles:
        x, y, w, h = t.keep
        cover[y:y + h, x:x + w] += 1
        assert t.x0 <= x and x + w <= t.x0 + t.w and t.y0 <= y and y + h <= t.y0 + t.h
        assert t.w % 16 == 0 and t.h % 16 == 0
    assert (cover == 1).all()


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    folder = tmp_path_factory.mktemp("infer_scene")
    write_scene_folder(folder, size=80)
    return folder


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    torch.manual_seed(0)
    return save_weights(TSSatMVSNet(ModelConfig(**SMALL)).eval(), tmp_path_factory.mktemp("w") / "w.pt")


@pytest.mark.slow
def test_outputs_geometry_and_manifest(scene_dir, weights, tmp_path):
    out = tmp_path / "out"
    result = run_infer([scene_dir], out, InferConfig(weights=str(weights), tile=48, overlap=16, device="cpu",
                                                     slope_maps=True))
    scene = load_scene(out)
    assert set(scene.products["heights"]) == {"v0", "v1", "v2"}
    assert "gt_heights" in scene.products  # the input scene's products are kept
    src = load_scene(scene_dir)
    for v in scene.views:
        path = scene.product_path("heights", v.id)
        with rasterio.open(path) as ds:
            assert (ds.width, ds.height) == (80, 80) and ds.dtypes[0] == "float32"
            assert np.isnan(ds.nodata)
            rpc = ds.rpcs
            h = ds.read(1)
        assert abs(rpc.line_off - src.view(v.id).rpc["row_offset"]) < 1e-9
        valid = np.isfinite(h)
        assert valid.mean() > 0.5
        lo, hi = scene.height_range
        assert (h[valid] > lo - 0.1 * (hi - lo)).all() and (h[valid] < hi + 0.1 * (hi - lo)).all()
        with rasterio.open(scene.product_path("confidence", v.id)) as ds:
            c = ds.read(1)
        assert (c[valid] >= 0).all() and (c[valid] <= 1.0 + 1e-6).all()
        assert (out / "slope_direction" / f"{v.id}.tif").exists()
        assert result.info["infer"]["views"][v.id]["tiles"] == 4
    assert (out / "config.toml").exists()
    with pytest.raises(OutputExistsError):
        run_infer([scene_dir], out, InferConfig(weights=str(weights), device="cpu"))


def test_views_that_do_not_overlap(scene_dir, weights, tmp_path, caplog):
    scene = load_scene(scene_dir)
    far = make_rpc(80, 2.5, shift=(5000.0, 0.0)).to_dict()
    scene.views[2].rpc = far
    bad = tmp_path / "bad_scene"
    bad.mkdir()
    save_scene(scene, bad)
    pairs = save_pairs([Pair("v0", [Source("v2")])], tmp_path / "pairs.json")
    with caplog.at_level(logging.WARNING):
        with pytest.raises(GeometryError, match="overlaps none"):
            run_infer([bad], tmp_path / "o1", InferConfig(weights=str(weights), device="cpu", pairs=str(pairs)))
    assert "does not overlap" in caplog.text
    assert not (tmp_path / "o1" / "scene.json").exists()


def test_wrong_weights_and_cli_errors(scene_dir, tmp_path):
    junk = tmp_path / "junk.pt"
    torch.save({"hello": 1}, junk)
    with pytest.raises(InputError, match="not a satpipe"):
        run_infer([scene_dir], tmp_path / "o", InferConfig(weights=str(junk), device="cpu"))
    res = subprocess.run([sys.executable, "-m", "satpipe.cli", "infer", str(scene_dir), "--out", str(tmp_path / "c"),
                          "--weights", str(junk)], capture_output=True, text=True)
    assert res.returncode == 1 and "not a satpipe" in res.stderr and "Traceback" not in res.stderr
    res = subprocess.run([sys.executable, "-m", "satpipe.cli", "infer", str(scene_dir), "--out", str(tmp_path / "c"),
                          "--tile", "50"], capture_output=True, text=True)
    assert res.returncode == 2 and "multiple of 16" in res.stderr


@pytest.mark.slow
def test_shipped_weights_recover_the_terrain(tmp_path, caplog):
    """The shipped network on a synthetic scene it never saw: heights near the truth; a wrong range warns."""
    if not default_weights_path().exists():
        pytest.skip("no shipped weights yet")
    from satpipe.pipelines.synth import run_synth
    from satpipe.synth.scene import SceneConfig

    folder = tmp_path / "scene"
    run_synth(None, folder, SceneConfig(preset="hills", seed=777, size=192, gsd=2.3))
    out = tmp_path / "ok"
    run_infer([folder], out, InferConfig(tile=192, device="cpu", max_sources=2))
    scene = load_scene(out)
    ref = scene.views[1].id
    with rasterio.open(scene.product_path("heights", ref)) as ds:
        h = ds.read(1)
    with rasterio.open(scene.product_path("gt_heights", ref)) as ds:
        gt = ds.read(1)
    ok = np.isfinite(h) & np.isfinite(gt)
    assert ok.mean() > 0.9
    assert np.median(np.abs(h - gt)[ok]) < 2.3  # one GSD
    shifted = load_scene(folder)
    lo, hi = shifted.height_range
    shifted.height_range = (hi + 200.0, hi + 500.0)  # entirely above the terrain
    moved = tmp_path / "shifted"
    moved.mkdir()
    save_scene(shifted, moved)
    with caplog.at_level(logging.WARNING):
        run_infer([moved], tmp_path / "bad", InferConfig(tile=192, device="cpu", max_sources=1))
    assert "range probably misses the terrain" in caplog.text
    info = json.loads((tmp_path / "bad" / "scene.json").read_text())["info"]["infer"]["views"]
    assert max(v["at_range_limit"] for v in info.values()) > 0.05
    good = json.loads((out / "scene.json").read_text())["info"]["infer"]["views"]
    assert max(v["at_range_limit"] for v in good.values()) < 0.01


@pytest.mark.slow
def test_ground_no_source_images_gets_no_height(tmp_path):
    """A fore view images ground beyond the other views' footprints: no height there, not a guess.

    Checked against the truth: where the reference's true ground point falls outside every
    source image, the shipped network finds the nearest height some source still sees;
    the first-stage coverage test (model.coverage_planes) leaves those pixels empty.
    """
    if not default_weights_path().exists():
        pytest.skip("no shipped weights yet")
    from satpipe.pipelines.synth import run_synth
    from satpipe.synth.scene import SceneConfig

    folder = tmp_path / "scene"
    run_synth(None, folder, SceneConfig(preset="hills", seed=778, size=192, gsd=2.3))
    scene = load_scene(folder)
    ref, srcs = scene.views[0], scene.views[1:]
    with rasterio.open(scene.product_path("gt_heights", ref.id)) as ds:
        gt = ds.read(1).astype(np.float64)
    rows, cols = np.nonzero(np.isfinite(gt))
    lon, lat = ref.rpc_model().localization(cols.astype(float), rows.astype(float), gt[rows, cols])
    imaged = np.zeros(gt.shape, bool)  # the true ground point lies inside some source image
    for s in srcs:
        c, r = s.rpc_model().projection(lon, lat, gt[rows, cols])
        inside = (c >= -0.5) & (c <= s.width - 0.5) & (r >= -0.5) & (r <= s.height - 0.5)
        imaged[rows[inside], cols[inside]] = True
    outside = np.isfinite(gt) & ~imaged
    assert outside.sum() > 500  # a band along the scene's edge
    pairs = save_pairs([Pair(ref.id, [Source(s.id) for s in srcs])], tmp_path / "pairs.json")
    valid = {}
    for name, planes in (("tested", 3), ("untested", -1)):
        out = tmp_path / name
        run_infer([folder], out, InferConfig(tile=192, device="cpu", pairs=str(pairs),
                                             model={"coverage_planes": planes}))
        with rasterio.open(load_scene(out).product_path("heights", ref.id)) as ds:
            h = ds.read(1)
        valid[name] = np.isfinite(h)
        if name == "tested":
            err = np.abs(h - gt)[valid[name] & imaged]
            assert np.median(err) < 1.0
    assert valid["untested"][outside].mean() > 0.4  # without the test: 57 % of them hold a guess
    assert valid["tested"][outside].mean() < 0.05  # with it: 0.6 %
    assert valid["tested"][imaged].mean() > 0.97  # 98.1 %


@pytest.mark.slow
def test_dask_scheduler_gives_the_same_heights(scene_dir, weights, tmp_path):
    calls = []
    cfg = dict(weights=str(weights), tile=48, overlap=16, device="cpu", threads=1, max_sources=1)
    a = run_infer([scene_dir], tmp_path / "serial", InferConfig(**cfg), progress=lambda d, t: calls.append((d, t)))
    assert calls[-1][0] == calls[-1][1] == 12 and len(calls) == 12
    b = run_infer([scene_dir], tmp_path / "dask", InferConfig(**cfg, scheduler="local:2"))
    for vid in ("v0", "v1", "v2"):
        with rasterio.open(a.product_path("heights", vid)) as da, rasterio.open(b.product_path("heights", vid)) as db:
            assert np.array_equal(da.read(1), db.read(1), equal_nan=True)


def test_tile_ranges_from_a_coarse_map():
    from satpipe.mvs.inference import tile_ranges

    tiles = plan_tiles(256, 128, 128, 0)
    coarse = np.full((32, 64), np.nan, np.float32)
    coarse[:, :24] = np.linspace(1000, 1040, 24)[None, :]  # left tile: 1000-1040 m, right tile: no data
    ranges = tile_ranges(coarse, 4, tiles, (500.0, 2000.0), 2.0)
    (lo, hi), right = ranges
    assert 940 < lo < 1000 and 1040 < hi < 1100 and right == (500.0, 2000.0)  # widened, not the scene's
    flat = np.full((32, 64), 1200.0, np.float32)
    lo, hi = tile_ranges(flat, 4, tiles[:1], (500.0, 2000.0), 2.0)[0]
    assert hi - lo >= 32.0 - 1e-9 and lo < 1200 < hi  # at least 16 GSD wide


def test_decimated_view_keeps_its_geometry(scene_dir, tmp_path):
    from satpipe.mvs.inference import ViewInput, write_decimated

    v = load_scene(scene_dir).views[1]
    small = write_decimated(ViewInput(v.id, v.image, v.rpc_model(), v.width, v.height), 4, tmp_path / "s.tif")
    assert (small.width, small.height) == (20, 20)
    lon, lat = v.rpc_model().localization(41.5, 13.5, 1000.0)  # full-res (41.5, 13.5) = small (10, 3)
    c, r = small.rpc.projection(lon, lat, 1000.0)
    assert abs(c - 10.0) < 1e-9 and abs(r - 3.0) < 1e-9
    with rasterio.open(v.image) as ds:
        block = ds.read(1)[12:16, 40:44].astype(np.float64).mean()
    with rasterio.open(small.image) as ds:
        assert abs(ds.read(1)[3, 10] - block) < 1e-3


@pytest.mark.slow
def test_range_prepass_narrows_the_search(weights, tmp_path):
    folder = tmp_path / "scene"
    write_scene_folder(folder, size=128, n_views=2, height_range=(500.0, 1500.0))
    cfg = dict(weights=str(weights), tile=64, overlap=16, device="cpu")
    wide = run_infer([folder], tmp_path / "a", InferConfig(**cfg, range_prepass=0)).info["infer"]["views"]["v0"]
    narrow = run_infer([folder], tmp_path / "b", InferConfig(**cfg, range_prepass=4)).info["infer"]["views"]["v0"]
    assert wide["search_range_m"] == pytest.approx(1000.0)
    assert narrow["search_range_m"] < 1000.0 and narrow["valid_fraction"] > 0.5
    assert not (tmp_path / "b" / ".prepass").exists()


@pytest.mark.filterwarnings("ignore::rasterio.errors.NotGeoreferencedWarning")
@pytest.mark.parametrize("kind,which", [("nan", "v0"), ("constant", "v0"), ("nodata", "v2"), ("constant", "v1")])
def test_flat_or_empty_image_gives_one_error_line(scene_dir, weights, tmp_path, kind, which):
    """An all-NaN, all-nodata or constant reference or source: one line naming the file, exit 1."""
    import shutil

    folder = tmp_path / "scene"
    shutil.copytree(scene_dir, folder)
    path = folder / "images" / f"{which}.tif"
    with rasterio.open(path) as ds:
        profile, rpcs = ds.profile, ds.rpcs
    if kind == "nan":
        profile.update(dtype="float32")
        data = np.full((80, 80), np.nan, np.float32)
    elif kind == "nodata":
        profile.update(nodata=0)
        data = np.zeros((80, 80), np.uint16)
    else:
        data = np.full((80, 80), 1234, np.uint16)
    with rasterio.open(path, "w", **profile) as ds:
        ds.rpcs = rpcs
        ds.write(data, 1)
    res = subprocess.run([sys.executable, "-m", "satpipe.cli", "infer", str(folder), "--out", str(tmp_path / "o"),
                          "--weights", str(weights), "--tile", "48", "--overlap", "16", "--device", "cpu"],
                         capture_output=True, text=True)
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert res.returncode == 1 and len(lines) == 1 and "Traceback" not in res.stderr, res.stderr
    assert f"{which}.tif" in lines[0]
    assert ("constant image" in lines[0]) if kind == "constant" else ("no valid pixel" in lines[0])
    assert not (tmp_path / "o" / "scene.json").exists()


def test_tile_workers_give_the_same_heights_in_tile_order(scene_dir, weights, tmp_path):
    cfg = dict(weights=str(weights), tile=48, overlap=16, device="cpu", threads=1, max_sources=1, range_prepass=0)
    a = run_infer([scene_dir], tmp_path / "one", InferConfig(**cfg, tile_workers=1))
    calls = []
    b = run_infer([scene_dir], tmp_path / "three", InferConfig(**cfg, tile_workers=3),
                  progress=lambda d, t: calls.append((d, t)))
    assert [d for d, _ in calls] == list(range(1, 13)) and {t for _, t in calls} == {12}
    for vid in ("v0", "v1", "v2"):
        for product in ("heights", "confidence"):
            with rasterio.open(a.product_path(product, vid)) as da, rasterio.open(b.product_path(product, vid)) as db:
                assert np.array_equal(da.read(1), db.read(1), equal_nan=True)


def test_a_failing_tile_stops_the_workers_and_leaves_no_result(scene_dir, weights, tmp_path, monkeypatch):
    import satpipe.mvs.inference as inference

    forward, calls = inference._forward_tile, []

    def failing(*args, **kwargs):
        calls.append(1)
        if len(calls) == 3:
            raise RuntimeError("tile 3 broke")
        return forward(*args, **kwargs)

    monkeypatch.setattr(inference, "_forward_tile", failing)
    cfg = InferConfig(weights=str(weights), tile=48, overlap=16, device="cpu", max_sources=1, range_prepass=0,
                      tile_workers=2, pairs=str(save_pairs([Pair("v0", [Source("v1")])], tmp_path / "p.json")))
    with pytest.raises(RuntimeError, match="tile 3 broke"):
        run_infer([scene_dir], tmp_path / "o", cfg)
    assert not (tmp_path / "o" / "scene.json").exists()
    assert not (tmp_path / "o" / "heights" / "v0.tif").exists()
    assert len(calls) <= 4  # the queued tiles were dropped


def test_tile_parallelism_defaults(monkeypatch):
    from satpipe.pipelines.infer import tile_parallelism

    monkeypatch.setattr("os.sched_getaffinity", lambda pid: {0, 1, 2, 3}, raising=False)
    cpu, cuda = torch.device("cpu"), torch.device("cuda")
    assert tile_parallelism(InferConfig(), cpu) == (4, 1)  # a tile per core, one thread each
    assert tile_parallelism(InferConfig(threads=2), cpu) == (2, 2)
    assert tile_parallelism(InferConfig(threads=8), cpu) == (1, 8)
    assert tile_parallelism(InferConfig(tile_workers=3), cpu) == (3, 1)
    assert tile_parallelism(InferConfig(tile_workers=1), cpu) == (1, 0)  # torch's own threads
    assert tile_parallelism(InferConfig(threads=2), cuda) == (1, 2)
    with pytest.raises(Exception, match="tile_workers"):
        InferConfig(tile_workers=-1).validate()


def test_fewer_tile_workers_where_memory_holds_fewer_tiles():
    from satpipe.mvs.inference import Tile, _fit_memory
    from satpipe.mvs.memory import SAFETY, tile_peak_bytes

    def plan(size):
        return [Tile(0, 0, size, size, (0, 0, size, size))], [(0.0, 1.0)], [[(0, 0, size, size)]]

    planes = [16, 8, 4]
    need = SAFETY * tile_peak_bytes(256, 256, planes, [256 * 256])
    planned, workers = _fit_memory(256, plan, plan(256), planes, 2.5 * need / (1 << 30), "img.tif", 4)
    assert planned[0][0].w == 256 and workers == 2
    _, workers = _fit_memory(256, plan, plan(256), planes, 0.0, "img.tif", 1)
    assert workers == 1


def test_each_refined_stage_searches_its_own_range_scale(scene_dir, tmp_path, monkeypatch):
    import satpipe.mvs.model as model_module

    torch.manual_seed(0)
    weights = save_weights(TSSatMVSNet(ModelConfig(**SMALL, range_scale=[2.0, 1.25])).eval(), tmp_path / "w.pt")
    seen, original = [], model_module.refined_hypotheses

    def recording(*args, **kwargs):
        seen.append((args[5], kwargs["range_scale"]))  # (planes: 8 at stage 2, 4 at stage 3, scale)
        return original(*args, **kwargs)

    monkeypatch.setattr(model_module, "refined_hypotheses", recording)
    run_infer([scene_dir], tmp_path / "out", InferConfig(weights=str(weights), tile=48, overlap=16, device="cpu",
                                                         range_prepass=0))
    assert set(seen) == {(8, 2.0), (4, 1.25)}
    seen.clear()  # the infer config's [model] table wins over the weights' own setting
    run_infer([scene_dir], tmp_path / "out2", InferConfig(weights=str(weights), tile=48, overlap=16, device="cpu",
                                                          range_prepass=0, model={"range_scale": 1.5}))
    assert set(seen) == {(8, 1.5), (4, 1.5)}


def test_the_second_stage_reaches_the_first_stages_quantiles_when_asked(scene_dir, weights, tmp_path, monkeypatch):
    import satpipe.mvs.model as model_module

    reached, original = [], model_module.refined_hypotheses

    def recording(*args, **kwargs):
        reached.append((args[5], kwargs["extent"] is not None))  # (planes, an extent given)
        return original(*args, **kwargs)

    monkeypatch.setattr(model_module, "refined_hypotheses", recording)
    cfg = dict(weights=str(weights), tile=48, overlap=16, device="cpu", range_prepass=0, max_sources=1)
    run_infer([scene_dir], tmp_path / "off", InferConfig(**cfg))
    assert set(reached) == {(8, False), (4, False)}
    reached.clear()
    run_infer([scene_dir], tmp_path / "on", InferConfig(**cfg, model={"range_quantile": 0.05}))
    assert set(reached) == {(8, True), (4, False)}  # stage 2 only
    with pytest.raises(Exception, match="range_quantile"):
        ModelConfig(range_quantile=0.5).validate()
