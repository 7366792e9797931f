"""Weights files: the network's parameters with the architecture they belong to.

A weights file is a torch pickle of plain data: {"format", "model_config", "architecture",
"architecture_hash", "state_dict", "info"}. Loading rebuilds the network from the stored
model config with this version's code and refuses the file when the rebuilt architecture
hash differs (weights of another architecture, or from a version whose modules changed),
instead of failing deep inside torch or silently producing nonsense.
"""

from __future__ import annotations

import dataclasses
import os
from importlib import resources
from pathlib import Path
from typing import Any

import torch

from satpipe.config import from_dict
from satpipe.errors import ConfigError, InputError
from satpipe.io.atomic import atomic_path
from satpipe.mvs.model import ModelConfig, TSSatMVSNet

FORMAT = "satpipe.ts_satmvsnet.weights/1"
DEFAULT_NAME = "ts_satmvsnet.pt"


def default_weights_path() -> Path:
    """The weights shipped in the package (satpipe/weights/ts_satmvsnet.pt)."""
    return Path(str(resources.files("satpipe") / "weights" / DEFAULT_NAME))


def save_weights(model: TSSatMVSNet, path: str | os.PathLike, info: dict[str, Any] | None = None) -> Path:
    """Write a weights file atomically (float32 tensors, CPU)."""
    state = {k: v.detach().to("cpu").clone() for k, v in model.state_dict().items()}
    payload = {
        "format": FORMAT,
        "model_config": dataclasses.asdict(model.config),
        "architecture": model.architecture(),
        "architecture_hash": model.architecture_hash(),
        "state_dict": state,
        "info": dict(info or {}),
    }
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)
    return Path(path)


def read_weights(path: str | os.PathLike) -> dict[str, Any]:
    """The raw payload of a weights file, checked for its format."""
    path = Path(path)
    if not path.exists():
        if path == default_weights_path():
            raise InputError("the package's default weights are missing (reinstall satpipe or pass --weights)",
                             path)
        raise InputError("weights file not found", path)
    return read_payload(path, FORMAT, "TS-SatMVSNet")


def read_payload(path: Path, fmt: str, kind: str) -> dict[str, Any]:
    """The torch pickle of plain data at `path`, refused unless its "format" is `fmt`."""
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for a bad pickle
        raise InputError(f"not a readable weights file ({type(exc).__name__}: {str(exc)[:120]})", path) from None
    if not isinstance(payload, dict) or payload.get("format") != fmt:
        raise InputError(f"not a satpipe {kind} weights file (format tag missing)", path)
    return payload


def load_weights(path: str | os.PathLike | None = None, overrides: dict[str, Any] | None = None,
                 device: str | torch.device = "cpu") -> tuple[TSSatMVSNet, dict[str, Any]]:
    """Build the network of a weights file (default: the shipped one) and load its parameters.

    overrides: ModelConfig fields to change for inference (planes, warp_step, ...); fields
    that change the architecture are refused. Returns (model in eval mode, info).
    """
    path = Path(path) if path is not None else default_weights_path()
    payload = read_weights(path)
    stored = payload.get("model_config") or {}
    if not isinstance(stored, dict):
        raise InputError("weights of another architecture: the stored model config is not a table", path)
    try:
        config = from_dict(ModelConfig, stored)
    except ConfigError as exc:
        raise InputError(f"weights of another architecture: {exc}", path) from None
    if overrides:
        from satpipe.mvs.model import ARCH_FIELDS

        bad = sorted(set(overrides) & set(ARCH_FIELDS))
        if bad:
            raise ConfigError(f"{bad[0]!r} is fixed by the weights and cannot be changed at inference")
        config = from_dict(ModelConfig, {**dataclasses.asdict(config), **overrides})
    model = TSSatMVSNet(config)
    if model.architecture_hash() != payload.get("architecture_hash"):
        raise InputError(
            f"weights of another architecture (file {payload.get('architecture_hash')}, this satpipe builds "
            f"{model.architecture_hash()} for that config): retrain or use matching weights", path)
    try:
        model.load_state_dict(payload["state_dict"], strict=True)
    except (RuntimeError, KeyError) as exc:
        raise InputError(f"weights of another architecture ({str(exc).splitlines()[0][:160]})", path) from None
    bad = [name for name, t in model.state_dict().items() if t.is_floating_point() and not torch.isfinite(t).all()]
    if bad:
        raise InputError(f"weights hold NaN or infinite values (first in {bad[0]}): a diverged or corrupt training",
                         path)
    info = payload.get("info")
    return model.to(device).eval(), dict(info) if isinstance(info, dict) else {}


def export_weights(src: str | os.PathLike, dst: str | os.PathLike, info: dict[str, Any] | None = None) -> Path:
    """Copy a weights file for shipping: same parameters, data paths shortened to their last two parts."""
    model, stored = load_weights(src)
    merged = {**stored, **(info or {})}
    data = dict(merged.get("data") or {})
    for key in ("whu_tlc", "scenes", "val_scenes"):
        if key in data:
            data[key] = ["/".join(Path(p).parts[-2:]) for p in data[key]]
    if data:
        merged["data"] = data
    return save_weights(model, dst, merged)


def average_weights(sources: list[str | os.PathLike], dst: str | os.PathLike,
                    info: dict[str, Any] | None = None) -> Path:
    """The mean of several weights files of one architecture (stochastic weight averaging).

    Checkpoints of one run late in training scatter around a minimum (on the synthetic
    validation scenes their height bias swung between -0.15 and +0.2 m from one checkpoint to
    the next); their mean sits nearer its centre. Floating-point parameters and buffers
    (batch-norm statistics included) are averaged; integer buffers are the first file's.
    """
    if not sources:
        raise ConfigError("average_weights needs at least one weights file")
    loaded = [load_weights(p) for p in sources]
    model, first_info = loaded[0]
    for other, _ in loaded[1:]:
        if other.architecture_hash() != model.architecture_hash():
            raise InputError("weights of another architecture cannot be averaged with the first file", sources[0])
    states = [m.state_dict() for m, _ in loaded]
    mean = {k: (sum(s[k] for s in states) / len(states)) if v.is_floating_point() else v
            for k, v in states[0].items()}
    model.load_state_dict(mean)
    merged = {**first_info, "averaged": ["/".join(Path(p).parts[-2:]) for p in sources], **(info or {})}
    return save_weights(model, dst, merged)
