"""`satpipe train-refiner`: train the image-guided height refiner into a run folder.

    RUNDIR/config.toml         the resolved RefinerTrainConfig (paths absolute)
    RUNDIR/train_log.jsonl     loss and speed every `log_every` iterations
    RUNDIR/checkpoints/last.pt resumable state
    RUNDIR/weights.pt          the refiner in the shippable format
    RUNDIR/summary.json        written last: per-view MAE before and after on the validation runs
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from satpipe.config import load_config, save_config
from satpipe.io.atomic import write_json
from satpipe.pipelines.train import SUMMARY, resolve_run_config


def load_refiner_train_config(path: str | Path, overrides: dict[str, Any] | None = None):
    """A RefinerTrainConfig from TOML, run folders resolved against the file's folder."""
    from satpipe.mvs.refiner_training import RefinerTrainConfig

    config = load_config(RefinerTrainConfig, path, overrides)
    base = Path(path).resolve().parent

    def fix(paths: list[str]) -> list[str]:
        return [str((base / p).resolve()) for p in paths]

    return dataclasses.replace(config, runs=fix(config.runs), val_runs=fix(config.val_runs))


def run_train_refiner(outdir: str | Path, config=None, *, resume: bool = False,
                      overwrite: bool = False) -> dict[str, Any]:
    """Train with `config` into `outdir` (with `resume`, the folder's own config; `iterations`
    and `device` may differ from it); returns the summary."""
    from satpipe.mvs.refinement import save_refiner
    from satpipe.mvs.refiner_training import RefinerTrainConfig, train_refiner

    out = Path(outdir)
    config = resolve_run_config(out, config, RefinerTrainConfig, resume=resume, overwrite=overwrite,
                                logs=("train_log.jsonl",))
    config.validate()
    save_config(config, out / "config.toml")
    result = train_refiner(config, out, resume=resume)
    refiner = result.pop("refiner")
    info = {"iterations": result["iterations"], "wall_s": round(result["wall_s"], 1), "seed": config.seed,
            "runs": ["/".join(Path(p).parts[-2:]) for p in config.runs],
            "validation": {k: v for k, v in result.get("validation", {}).items() if k != "views"}}
    save_refiner(refiner, out / "weights.pt", info)
    write_json(out / SUMMARY, {**result, "weights": "weights.pt"})
    return result
