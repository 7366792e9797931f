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

from satpipe.config import load_config, save_config, to_dict
from satpipe.errors import ConfigError, InputError, OutputExistsError
from satpipe.io.atomic import prepare_output_dir, write_json

SUMMARY = "summary.json"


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
    if resume:
        if not (out / "config.toml").exists():
            raise InputError("cannot resume: no config.toml in the run folder", out)
        saved = load_config(RefinerTrainConfig, out / "config.toml")
        if config is not None:
            a, b = to_dict(saved), to_dict(config)
            changed = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k) and k not in ("iterations", "device"))
            if changed:
                raise ConfigError(f"the config differs from the run's saved config in {', '.join(changed)} "
                                  "(only 'iterations' and 'device' may change on --resume)")
            saved = dataclasses.replace(saved, iterations=config.iterations, device=config.device)
        config = saved
        (out / SUMMARY).unlink(missing_ok=True)
    else:
        config = config or RefinerTrainConfig()
        config.validate()
        if (out / "checkpoints" / "last.pt").exists() and not overwrite:
            raise OutputExistsError("already holds a training run (use --resume to continue it, or --overwrite)",
                                    out)
        prepare_output_dir(out, overwrite=overwrite, marker=SUMMARY)
        (out / "train_log.jsonl").unlink(missing_ok=True)
        (out / "checkpoints" / "last.pt").unlink(missing_ok=True)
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
