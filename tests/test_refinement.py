"""The image-guided height refiner: the network, its weights, the tiled pass, training, the infer option."""

import os
import signal

import numpy as np
import pytest
import rasterio
import torch

from satpipe.errors import ConfigError, InputError
from satpipe.io.raster import write_raster
from satpipe.io.scene import Scene, View, load_scene, save_scene
from satpipe.mvs.inference import ViewInput, ViewResult
from satpipe.mvs.refine_pass import refine_view
from satpipe.mvs.refinement import HeightRefiner, RefinerConfig, load_refiner, refine_block, save_refiner
from satpipe.mvs.refiner_training import RefinerTrainConfig, draw_batch, load_run, train_refiner
from tests.mvs_testkit import make_rpc

pytestmark = pytest.mark.filterwarnings("ignore::rasterio.errors.NotGeoreferencedWarning")


def _random_refiner(seed=0, image_input="intensity") -> HeightRefiner:
    torch.manual_seed(seed)
    refiner = HeightRefiner(RefinerConfig(image_input=image_input))
    torch.nn.init.normal_(refiner.out.weight, std=0.05)  # not the identity it starts as
    return refiner.eval()


def _blocks(size: int, seed: int, gsd: float = 2.0):
    """(image, true heights, blurred heights): bright raised blocks on a gentle slope, the heights
    blurred like the network's (Gaussian, sigma 1.5 px)."""
    from scipy.ndimage import gaussian_filter

    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:size, 0:size].astype(float)
    truth = 500.0 + 0.05 * x * gsd
    image = 300.0 + 20.0 * rng.standard_normal((size, size))
    for _ in range(size * size // 200):
        r, c = rng.integers(0, size - 8, 2)
        h, w = rng.integers(5, 12, 2)
        truth[r:r + h, c:c + w] += 8.0
        image[r:r + h, c:c + w] += 400.0
    return image.astype(np.float32), truth.astype(np.float32), gaussian_filter(truth, 1.5).astype(np.float32)


def test_a_new_refiner_is_the_identity_and_keeps_nodata():
    image, _, blurred = _blocks(48, 0)
    blurred[5, 7] = np.nan
    out = refine_block(HeightRefiner(), image, blurred, np.full_like(blurred, 0.5), 2.0)
    assert np.isnan(out[5, 7])
    ok = np.isfinite(blurred)
    assert np.allclose(out[ok], blurred[ok])


def test_refined_heights_stay_within_their_neighbourhood():
    from scipy.ndimage import maximum_filter, minimum_filter

    refiner = _random_refiner()
    torch.nn.init.normal_(refiner.out.weight, std=5.0)  # wild steps: the clamp must hold them
    image, _, blurred = _blocks(48, 1)
    out = refine_block(refiner, image, blurred, np.full_like(blurred, 0.5), 2.0)
    assert not np.allclose(out, blurred)
    assert (out >= minimum_filter(blurred.astype(float), 5, mode="nearest") - 1e-9).all()
    assert (out <= maximum_filter(blurred.astype(float), 5, mode="nearest") + 1e-9).all()


@pytest.mark.parametrize("image_input", ["intensity", "gradient", "none"])
def test_the_margin_covers_what_a_pixel_depends_on(image_input):
    from scipy.ndimage import gaussian_filter

    refiner = _random_refiner(3, image_input)
    m = refiner.config.margin()
    n, c = 2 * m + 21, m + 10
    rng = np.random.default_rng(2)
    image = rng.uniform(100, 900, (n, n))
    heights = 500.0 + gaussian_filter(rng.standard_normal((n, n)) * 200.0, 2.0)  # bends everywhere: no clamp binds
    conf = np.full((n, n), 0.5)
    base = refine_block(refiner, image, heights, conf, 2.0)[c, c]

    def moved(d: int) -> float:
        h, img = heights.copy(), image.copy()
        h[c - d - 1, :] += 50.0  # rows and columns d + 1 pixels from the centre
        img[:, c + d + 1] += 500.0
        return abs(refine_block(refiner, img, h, conf, 2.0)[c, c] - base)

    assert moved(m) < 1e-4  # float32 rounding at most
    assert moved(m // 3) > 1e-3  # the test can fail: nearer changes do move it


def _view(folder, size, seed, gsd=2.0):
    """One view's rasters (image, heights, confidence, truth) written under `folder`."""
    image, truth, blurred = _blocks(size, seed, gsd)
    rpc = make_rpc(size, gsd)
    paths = {name: folder / f"{name}_{seed}.tif" for name in ("image", "heights", "confidence", "truth")}
    write_raster(paths["image"], image, rpc=rpc)
    blurred[3:6, 10:12] = np.nan
    write_raster(paths["heights"], blurred, nodata=float("nan"))
    write_raster(paths["confidence"], np.where(np.isfinite(blurred), 0.8, np.nan).astype(np.float32),
                 nodata=float("nan"))
    write_raster(paths["truth"], truth, nodata=float("nan"))
    return rpc, paths


def test_the_tiled_pass_equals_the_whole_image_and_writes_slopes(tmp_path):
    refiner = _random_refiner()
    rpc, paths = _view(tmp_path, 100, 4)
    ref = ViewInput("v0", paths["image"], rpc, 100, 100)
    first = ViewResult(paths["heights"], paths["confidence"], 0.9, 0.0, 1, 10.0, 1.0)
    result = refine_view(refiner, ref, 2.0, first, tmp_path / "h.tif", tmp_path / "c.tif",
                         out_slope=tmp_path / "s.tif", block=37, strip_rows=23)  # pieces must not show
    with rasterio.open(paths["image"]) as ds:
        image = ds.read(1).astype(np.float64)
    with rasterio.open(paths["heights"]) as ds:
        heights = ds.read(1).astype(np.float64)
    m = refiner.config.margin()  # the whole image, with the pass's margin of NaN beyond its edges
    pad = [np.pad(a, m, constant_values=np.nan) for a in (image, heights, np.where(np.isfinite(heights), 0.8, np.nan))]
    whole = refine_block(refiner, *pad, 2.0)[m:-m, m:-m]
    with rasterio.open(tmp_path / "h.tif") as ds:
        got = ds.read(1)
        assert ds.rpcs is not None
    assert np.allclose(got, whole, atol=1e-4, equal_nan=True)
    assert np.isnan(got[4, 10]) and result.valid_fraction == pytest.approx(1 - 6 / 100 ** 2)
    with rasterio.open(tmp_path / "s.tif") as ds:
        s = ds.read(1)
    assert s[50, 50] == pytest.approx(np.max(got[49:52, 49:52]) - got[50, 50], abs=1e-4)


def _run_folder(folder, seeds, size=64):
    """An infer-like output folder: scene.json listing images, heights, confidence and gt_heights."""
    folder.mkdir(parents=True, exist_ok=True)
    views, products = [], {"heights": {}, "confidence": {}, "gt_heights": {}}
    for seed in seeds:
        rpc, paths = _view(folder, size, seed)
        vid = f"v{seed}"
        views.append(View(id=vid, image=paths["image"], rpc=rpc.to_dict(), width=size, height=size, gsd=2.0))
        for name, key in (("heights", "heights"), ("confidence", "confidence"), ("gt_heights", "truth")):
            products[name][vid] = str(paths[key])
    aoi = {"type": "Polygon", "coordinates": [[[0, 0], [1, 0], [1, 1], [0, 1], [0, 0]]]}
    save_scene(Scene(views=views, aoi=aoi, height_range=(400.0, 600.0), gsd=2.0, products=products), folder)
    return folder


def test_training_learns_to_sharpen_blurred_steps_and_resumes_exactly(tmp_path):
    train_dir, val_dir = _run_folder(tmp_path / "train", [10, 11, 12]), _run_folder(tmp_path / "val", [20])
    assert len(load_run(train_dir)) == 3
    a, b = draw_batch(load_run(train_dir), 0, 5, 4, 32), draw_batch(load_run(train_dir), 0, 5, 4, 32)
    assert torch.equal(a["heights"].nan_to_num(), b["heights"].nan_to_num())  # a draw depends on seed and iteration
    config = RefinerTrainConfig(runs=[str(train_dir)], val_runs=[str(val_dir)], iterations=300, batch=4, patch=32,
                                lr=3e-3, threads=1, log_every=100, checkpoint_every=100,
                                refiner=RefinerConfig(channels=8))
    summary = train_refiner(config, tmp_path / "run")
    val = summary["validation"]
    assert val["mae_after"] < 0.8 * val["mae_before"]
    def interrupt(record):
        if record["iteration"] == 200:
            os.kill(os.getpid(), signal.SIGINT)

    with pytest.raises(KeyboardInterrupt):
        train_refiner(config, tmp_path / "resumed", on_log=interrupt)
    resumed = train_refiner(config, tmp_path / "resumed", resume=True)
    for k, v in summary["refiner"].state_dict().items():
        assert torch.allclose(v, resumed["refiner"].state_dict()[k], atol=1e-6)


def test_refiner_weights_round_trip_and_bad_files_are_refused(tmp_path):
    refiner = _random_refiner()
    path = save_refiner(refiner, tmp_path / "r.pt", {"iterations": 7})
    loaded, info = load_refiner(path)
    assert info["iterations"] == 7
    for k, v in refiner.state_dict().items():
        assert torch.equal(v, loaded.state_dict()[k])
    (tmp_path / "junk.pt").write_bytes(b"not a pickle")
    with pytest.raises(InputError, match="junk.pt"):
        load_refiner(tmp_path / "junk.pt")
    torch.save({"format": "something else"}, tmp_path / "other.pt")
    with pytest.raises(InputError, match="format tag"):
        load_refiner(tmp_path / "other.pt")
    with pytest.raises(InputError, match="not found"):
        load_refiner(tmp_path / "missing.pt")
    with pytest.raises(ConfigError, match="odd"):
        RefinerConfig(image_window=4).validate()


def test_the_shipped_refiner_loads():
    refiner, info = load_refiner()
    assert info["iterations"] > 0 and refiner.config.margin() <= 32


@pytest.mark.slow
def test_infer_with_the_refiner(tmp_path):
    from satpipe.mvs.model import ModelConfig, TSSatMVSNet
    from satpipe.mvs.weights_file import save_weights
    from satpipe.pipelines.infer import InferConfig, run_infer
    from tests.mvs_testkit import write_scene_folder

    scene_dir = write_scene_folder(tmp_path / "scene", size=64).root
    torch.manual_seed(0)
    weights = save_weights(TSSatMVSNet(ModelConfig(planes=[16, 8, 4])).eval(), tmp_path / "w.pt")
    refiner = save_refiner(_random_refiner(), tmp_path / "r.pt")
    common = dict(weights=str(weights), tile=48, overlap=16, device="cpu", max_sources=1, slope_maps=True)
    plain = load_scene(run_infer([scene_dir], tmp_path / "plain", InferConfig(**common)).root)
    for upsample in (1, 2):
        out = tmp_path / f"refined{upsample}"
        scene = load_scene(run_infer([scene_dir], out, InferConfig(**common, upsample=upsample, refine=True,
                                                                  refiner_weights=str(refiner))).root)
        assert not (out / ".passes").exists()
        assert scene.info["infer"]["refiner"]["weights"] == str(refiner)
        v = scene.views[0].id
        with rasterio.open(scene.product_path("heights", v)) as a, rasterio.open(plain.product_path("heights", v)) as b:
            refined, before = a.read(1), b.read(1)
        assert np.isfinite(refined).sum() == np.isfinite(before).sum() or upsample == 2
        assert not np.allclose(refined, before, equal_nan=True)
        assert scene.product_path("slope", v).exists()


def test_train_refiner_command_and_its_errors(tmp_path, capsys):
    from satpipe.cli import main

    def code(*args: str) -> int:
        try:
            main(list(args))
        except SystemExit as exc:
            return int(exc.code or 0)
        return 0

    _run_folder(tmp_path / "run", [30])
    (tmp_path / "r.toml").write_text('runs = ["run"]\niterations = 6\nbatch = 2\npatch = 32\nthreads = 1\n'
                                     "log_every = 3\n")
    out = str(tmp_path / "out")
    assert code("train-refiner", str(tmp_path / "r.toml"), "--out", out) == 0
    assert (tmp_path / "out" / "summary.json").exists()
    assert load_refiner(tmp_path / "out" / "weights.pt")[1]["runs"][0].endswith("/run")
    # a second run into the same folder needs --resume or --overwrite
    assert code("train-refiner", str(tmp_path / "r.toml"), "--out", out) != 0
    assert "--resume" in capsys.readouterr().err
    assert code("train-refiner", "--resume", "--out", out, "--iterations", "9") == 0
    assert load_refiner(tmp_path / "out" / "weights.pt")[1]["iterations"] == 9
    (tmp_path / "bad.toml").write_text("iterations = 5\n")
    assert code("train-refiner", str(tmp_path / "bad.toml"), "--out", str(tmp_path / "bad")) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "runs" in err[0]
    assert not (tmp_path / "bad" / "weights.pt").exists()
