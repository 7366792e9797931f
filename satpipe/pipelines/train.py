"""`satpipe train`: train TS-SatMVSNet into a run folder.

    RUNDIR/config.toml         the resolved TrainConfig (data paths absolute)
    RUNDIR/train_log.jsonl     loss, learning rate and speed every `log_every` iterations
    RUNDIR/metrics.jsonl       validation metrics at the end of every epoch
    RUNDIR/checkpoints/        last.pt (resumable), best_model.pt
    RUNDIR/weights.pt          the best (else last) weights in the shippable format
    RUNDIR/summary.json        written last: the run is complete when it exists
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path
from typing import Any, Sequence

from satpipe.config import load_config, save_config, to_dict
from satpipe.errors import ConfigError, InputError, OutputExistsError
from satpipe.io.atomic import prepare_output_dir, write_json

log = logging.getLogger(__name__)

SUMMARY = "summary.json"


def _absolute_paths(config, base: Path):
    data = config.data

    def fix(paths):
        return [str((base / p).resolve()) if not Path(p).is_absolute() else p for p in paths]

    init = config.init_weights
    if init and not Path(init).is_absolute():
        init = str((base / init).resolve())
    return dataclasses.replace(config, init_weights=init, data=dataclasses.replace(
        data, whu_tlc=fix(data.whu_tlc), scenes=fix(data.scenes), val_scenes=fix(data.val_scenes)))


def load_train_config(path: str | Path | None, overrides: dict[str, Any] | None = None):
    """A TrainConfig from TOML, data paths resolved against the file's folder."""
    from satpipe.mvs.train import TrainConfig

    config = load_config(TrainConfig, path, overrides)
    base = Path(path).resolve().parent if path is not None else Path.cwd()
    return _absolute_paths(config, base)


def resolve_run_config(out: Path, config, config_cls, *, resume: bool, overwrite: bool, logs: tuple[str, ...]):
    """The config a training run into `out` uses, the folder made ready for it.

    With `resume`: the folder's own config.toml, whose `iterations` and `device` alone a given
    config may change. Else a fresh run: refused where a run already is (unless `overwrite`,
    which clears its logs and checkpoints).
    """
    if resume:
        saved_path = out / "config.toml"
        if not saved_path.exists():
            raise InputError("cannot resume: no config.toml in the run folder", out)
        saved = load_config(config_cls, saved_path)
        if config is not None:
            a, b = to_dict(saved), to_dict(config)
            diff = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k) and k not in ("iterations", "device"))
            if diff:
                raise ConfigError(f"the config differs from the run's saved config in {', '.join(diff)} "
                                  "(only 'iterations' and 'device' may change on --resume)")
            saved = dataclasses.replace(saved, iterations=config.iterations, device=config.device)
        (out / SUMMARY).unlink(missing_ok=True)
        return saved
    config = config or config_cls()
    config.validate()
    if (out / "checkpoints" / "last.pt").exists() and not overwrite:
        raise OutputExistsError("already holds a training run (use --resume to continue it, or --overwrite)", out)
    prepare_output_dir(out, overwrite=overwrite, marker=SUMMARY)
    if overwrite:
        for name in logs:
            (out / name).unlink(missing_ok=True)
        for p in (out / "checkpoints").glob("*.pt"):
            p.unlink()
    return config


def run_train(inputs: Sequence[str | Path] | None, outdir: str | Path, config=None, *,
              resume: bool = False, overwrite: bool = False) -> dict[str, Any]:
    """Train with `config` (a TrainConfig) into `outdir`; returns the run summary.

    inputs: unused (data folders are named in the config). With `resume`, the run folder's
    own config.toml is used; a given config may differ from it only in `iterations` and `device`.
    """
    from satpipe.mvs.train import TrainConfig, train
    from satpipe.mvs.weights_file import save_weights

    if inputs:
        raise ConfigError("train takes its data from the config (data.whu_tlc, data.scenes), not from inputs")
    out = Path(outdir)
    config = resolve_run_config(out, config, TrainConfig, resume=resume, overwrite=overwrite,
                                logs=("train_log.jsonl", "metrics.jsonl"))
    config.validate()
    save_config(config, out / "config.toml")
    result = train(config, out, resume=resume)
    model = result.pop("model")
    info = {
        "iterations": result["iterations"], "wall_s": round(result["wall_s"], 1),
        "best_val_mae_m": result["best_val_mae"], "seed": config.seed, "device": result["device"],
        "data": {"whu_tlc": config.data.whu_tlc, "scenes": config.data.scenes,
                 "val_scenes": config.data.val_scenes, "patch": config.data.patch},
    }
    save_weights(model, out / "weights.pt", info)
    summary = {**result, "weights": "weights.pt", "architecture_hash": model.architecture_hash()}
    write_json(out / SUMMARY, summary)
    log.info("training done: %d iterations, best validation MAE %s m; weights in %s",
             result["iterations"], result["best_val_mae"], out / "weights.pt")
    return summary
