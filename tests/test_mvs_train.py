"""`satpipe train`: a tiny run writes checkpoints, metrics and weights; resume; determinism."""

import json

import pytest
import torch

from satpipe.errors import ConfigError, InputError
from satpipe.mvs.data import DataConfig
from satpipe.mvs.model import ModelConfig, TSSatMVSNet
from satpipe.mvs.train import OptimConfig, TrainConfig, exact_float32_on_cuda, resolve_device
from satpipe.mvs.weights_file import load_weights, save_weights
from satpipe.pipelines.train import run_train
from tests.mvs_testkit import write_scene_folder

TINY_MODEL = dict(planes=[8, 8, 4], feature_channels=16, reg_base=16)


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    root = tmp_path_factory.mktemp("train_scenes")
    write_scene_folder(root / "a", size=64, seed=1)
    write_scene_folder(root / "b", size=64, seed=2)
    return root


def _config(scenes, iterations):
    return TrainConfig(
        data=DataConfig(scenes=[str(scenes / "a")], val_scenes=[str(scenes / "b")], patch=32,
                        crops_per_scene=3, val_crops_per_scene=1),
        model=ModelConfig(**TINY_MODEL), optim=OptimConfig(halve_every=2), iterations=iterations, batch=1,
        seed=3, device="cpu", checkpoint_every=2, log_every=1, keep_every=2)


def _losses(run):
    return [json.loads(line)["loss"] for line in (run / "train_log.jsonl").read_text().splitlines()]


@pytest.mark.slow
def test_train_resume_and_determinism(scenes, tmp_path):
    run = tmp_path / "run"
    summary = run_train(None, run, _config(scenes, 3))
    assert summary["iterations"] == 3
    for name in ("config.toml", "train_log.jsonl", "metrics.jsonl", "weights.pt", "summary.json",
                 "checkpoints/last.pt"):
        assert (run / name).exists(), name
    metrics = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert {"mae", "rmse", "lt_2_5m", "lt_7_5m", "lt_1gsd", "lt_3gsd"} <= set(metrics[-1])
    # resume to 4 iterations == an uninterrupted 4-iteration run
    run_train(None, run, _config(scenes, 4), resume=True)
    straight = tmp_path / "straight"
    run_train(None, straight, _config(scenes, 4))
    assert _losses(run) == pytest.approx(_losses(straight), rel=1e-5)
    model, info = load_weights(run / "weights.pt")
    assert info["iterations"] == 4 and model.config.planes == [8, 8, 4]
    kept, kept_info = load_weights(run / "checkpoints" / "weights_000002.pt")
    assert kept_info["iterations"] == 2


def test_existing_run_and_bad_resume(scenes, tmp_path):
    with pytest.raises(InputError, match="nothing to resume|no config.toml"):
        run_train(None, tmp_path / "none", _config(scenes, 1), resume=True)
    with pytest.raises(ConfigError, match="no training data"):
        run_train(None, tmp_path / "x", TrainConfig())


def test_weights_of_another_architecture_are_refused(tmp_path):
    model = TSSatMVSNet(ModelConfig(**TINY_MODEL))
    path = save_weights(model, tmp_path / "w.pt")
    loaded, _ = load_weights(path)
    assert loaded.architecture_hash() == model.architecture_hash()
    payload = torch.load(path, weights_only=True)
    payload["model_config"]["reg_base"] = 32
    torch.save(payload, tmp_path / "other.pt")
    with pytest.raises(InputError, match="another architecture"):
        load_weights(tmp_path / "other.pt")
    with pytest.raises(InputError, match="not a satpipe"):
        torch.save({"state_dict": {}}, tmp_path / "plain.pt")
        load_weights(tmp_path / "plain.pt")
    with pytest.raises(ConfigError, match="fixed by the weights"):
        load_weights(path, overrides={"reg_base": 8})
    from satpipe.mvs.weights_file import export_weights

    src = save_weights(model, tmp_path / "run.pt", {"data": {"scenes": ["/some/where/train/hills_1"]}})
    _, info = load_weights(export_weights(src, tmp_path / "ship.pt", {"note": "x"}))
    assert info["data"]["scenes"] == ["train/hills_1"] and info["note"] == "x"



def test_average_weights(tmp_path):
    from satpipe.mvs.weights_file import average_weights

    files = []
    for i, value in enumerate((0.01, 0.03)):
        model = TSSatMVSNet(ModelConfig(**TINY_MODEL))
        for p in model.parameters():
            torch.nn.init.constant_(p, value)
        files.append(save_weights(model, tmp_path / f"w{i}.pt", {"iterations": 10 * (i + 1)}))
    mean, info = load_weights(average_weights(files, tmp_path / "mean.pt"))
    assert all(torch.allclose(p, torch.full_like(p, 0.02)) for p in mean.parameters())
    assert info["averaged"] == [f"{tmp_path.name}/w0.pt", f"{tmp_path.name}/w1.pt"]
    other = save_weights(TSSatMVSNet(ModelConfig(**{**TINY_MODEL, "reg_base": 32})), tmp_path / "other.pt")
    with pytest.raises(InputError, match="another architecture"):
        average_weights([files[0], other], tmp_path / "bad.pt")
    assert not (tmp_path / "bad.pt").exists()

def test_cli_usage_errors(tmp_path):
    import subprocess
    import sys

    res = subprocess.run([sys.executable, "-m", "satpipe.cli", "train"], capture_output=True, text=True)
    assert res.returncode == 2 and "CONFIG_FILE" in res.stderr
    bad = tmp_path / "bad.toml"
    bad.write_text("iterations = 10\n[model]\nplanes = [64, 30, 8]\n[data]\nscenes = ['x']\n")
    res = subprocess.run([sys.executable, "-m", "satpipe.cli", "train", str(bad), "--out", str(tmp_path / "r")],
                         capture_output=True, text=True)
    assert res.returncode == 2 and "multiples of 4" in res.stderr and "Traceback" not in res.stderr


def test_init_weights_starts_from_a_weights_file(scenes, tmp_path):
    import dataclasses

    from satpipe.mvs.train import train

    start = TSSatMVSNet(ModelConfig(**TINY_MODEL))
    for p in start.parameters():  # a start no random initialisation would give
        torch.nn.init.constant_(p, 0.01)
    path = save_weights(start, tmp_path / "start.pt", {"iterations": 7})
    # a warm-up this long keeps the one step's learning rate near zero: the weights written
    # after it are those the run started from
    config = dataclasses.replace(_config(scenes, 1), init_weights=str(path), keep_every=0,
                                 optim=OptimConfig(halve_every=2, warmup=10**6))
    losses = []
    for name, init in (("a", str(path)), ("b", str(path)), ("c", "")):
        run_train(None, tmp_path / name, dataclasses.replace(config, init_weights=init))
        losses.append(_losses(tmp_path / name)[0])
    assert losses[0] == pytest.approx(losses[1], rel=1e-6)  # deterministic from the file

    def largest_departure_from_start(run: str) -> float:
        model, _ = load_weights(tmp_path / run / "weights.pt")
        return max(float((p.detach() - 0.01).abs().max()) for p in model.parameters())

    assert largest_departure_from_start("a") < 1e-4
    assert largest_departure_from_start("c") > 0.05  # a fresh start is a random initialisation
    other = save_weights(TSSatMVSNet(ModelConfig(**{**TINY_MODEL, "reg_base": 32})), tmp_path / "other.pt")
    with pytest.raises(InputError, match="another architecture"):
        train(dataclasses.replace(config, init_weights=str(other)), tmp_path / "d")
    with pytest.raises(ConfigError, match="no such weights file"):
        dataclasses.replace(config, init_weights=str(tmp_path / "missing.pt")).validate()


def test_learning_rate_schedule():
    assert [OptimConfig(halve_every=3).factor(i) for i in range(7)] == [1, 1, 1, 0.5, 0.5, 0.5, 0.25]
    warm = OptimConfig(halve_every=4, warmup=2)
    assert [warm.factor(i) for i in range(5)] == [0.5, 1, 1, 1, 0.5]
    with pytest.raises(ConfigError):
        OptimConfig(warmup=-1).validate()


def test_devices_resolve_and_cuda_keeps_float32_exact():
    assert resolve_device("cpu").type == "cpu"
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match="no CUDA device"):
            resolve_device("cuda")
    conv, matmul = torch.backends.cudnn.conv, torch.backends.cuda.matmul
    before = conv.fp32_precision, matmul.fp32_precision
    try:
        exact_float32_on_cuda()
        assert (conv.fp32_precision, matmul.fp32_precision) == ("ieee", "ieee")
    finally:
        conv.fp32_precision, matmul.fp32_precision = before


def test_auto_falls_back_to_the_cpu_when_a_listed_gpu_does_not_run(monkeypatch, caplog):
    if torch.cuda.is_available():
        pytest.skip("a working CUDA device is present")
    from satpipe.mvs import train

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)  # listed, but this build cannot run it
    train._cuda_runs.cache_clear()
    try:
        with caplog.at_level("WARNING"):
            assert resolve_device("auto").type == "cpu"
            assert resolve_device("auto").type == "cpu"
    finally:
        train._cuda_runs.cache_clear()
    assert caplog.text.count("does not run") == 1
