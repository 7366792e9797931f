"""The training loop: RMSprop, step-halved learning rate, checkpoints, resume, validation.

One iteration = one batch of random crops (satpipe.mvs.data). An epoch is one pass over the
training crops of the data config; validation runs at the end of every epoch (and of the
run) on fixed crops and is appended to metrics.jsonl. Checkpoints (model, optimizer,
scheduler, iteration, best validation) go to checkpoints/last.pt every `checkpoint_every`
iterations, on SIGINT/SIGTERM and at the end; `resume` continues from there with the same
batches as an uninterrupted run would have drawn (the data randomness depends only on
seed, epoch and position).
"""

from __future__ import annotations

import functools
import json
import logging
import math
import os
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Literal

import numpy as np
import torch

from satpipe.errors import ConfigError, InputError
from satpipe.io.atomic import atomic_path
from satpipe.mvs.data import CropDataset, DataConfig, build_groups, collate
from satpipe.mvs.losses import total_loss
from satpipe.mvs.model import ModelConfig, TSSatMVSNet
from satpipe.mvs.weights_file import load_weights, save_weights

log = logging.getLogger(__name__)


@dataclass
class OptimConfig:
    lr: float = 1e-3
    halve_every: int = 4000  # iterations between learning-rate halvings
    warmup: int = 0  # iterations of linear learning-rate warm-up (RMSprop's first steps are large)
    alpha: float = 0.9  # RMSprop smoothing
    weight_decay: float = 0.0
    grad_clip: float = 10.0  # max gradient norm (0: off)

    def validate(self) -> None:
        if self.lr <= 0 or self.halve_every < 1 or not 0 < self.alpha < 1 or self.grad_clip < 0 or self.warmup < 0:
            raise ConfigError("optim: lr > 0, halve_every >= 1, 0 < alpha < 1, grad_clip >= 0 and warmup >= 0 "
                              "are required")

    def factor(self, iteration: int) -> float:
        """The learning rate at `iteration` as a multiple of lr: warm-up, then halved every halve_every."""
        ramp = min(1.0, (iteration + 1) / self.warmup) if self.warmup else 1.0
        return ramp * 0.5 ** (iteration // self.halve_every)


@dataclass
class TrainConfig:
    """Everything a training run depends on; saved as RUNDIR/config.toml."""

    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    iterations: int = 20000
    batch: int = 2
    seed: int = 0
    device: Literal["auto", "cpu", "cuda"] = "auto"
    threads: int = 0  # torch CPU threads (0: torch's default)
    checkpoint_every: int = 100
    keep_every: int = 0  # also keep weights files checkpoints/weights_<iteration>.pt (0: never)
    log_every: int = 10
    max_val_batches: int = 0  # 0: the whole validation set
    init_weights: str = ""  # a weights file to start from (fine-tuning); "": random initialisation

    def validate(self) -> None:
        if self.iterations < 1 or self.batch < 1 or self.checkpoint_every < 1 or self.log_every < 1:
            raise ConfigError("iterations, batch, checkpoint_every and log_every must be >= 1")
        if self.keep_every < 0:
            raise ConfigError("keep_every must be >= 0")
        if self.init_weights and not Path(self.init_weights).is_file():
            raise ConfigError(f"init_weights: no such weights file: {self.init_weights}")
        self.data.validate()
        self.model.validate()
        self.optim.validate()


def resolve_device(name: str) -> torch.device:
    """The torch device of a config's `device` ("auto", "cpu", "cuda"); on CUDA, float32 kept exact."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() and _cuda_runs() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise ConfigError("device 'cuda' was asked for but no CUDA device is available")
    device = torch.device(name)
    if device.type == "cuda":
        exact_float32_on_cuda()
    return device


@functools.cache
def _cuda_runs() -> bool:
    """Whether a CUDA kernel runs: a GPU this torch build has no kernels for is listed but fails.

    Asked once per process (every view's task resolves the device), so it warns once."""
    try:
        return (torch.ones(1, device="cuda") + 1).item() == 2.0
    except Exception as exc:  # torch raises RuntimeError or AssertionError by build and driver
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:160]
        log.warning("a CUDA device is listed but does not run (%s); using the CPU", first)
        return False


def exact_float32_on_cuda() -> None:
    """No TF32 in convolutions and matrix products (torch's default for cuDNN convolutions).

    TF32 keeps 10 bits of mantissa: the height correction, a convolution of heights counted
    in GSD above the range's bottom, would then move a height by up to 5e-4 of its value
    (0.1 GSD at 200 GSD), and results would drift from the CPU's by 1e-3.
    """
    torch.backends.cudnn.conv.fp32_precision = "ieee"
    torch.backends.cuda.matmul.fp32_precision = "ieee"


def batch_to(batch: dict[str, Any], device: torch.device) -> dict[str, Any]:
    out = dict(batch)
    out["images"] = [t.to(device) for t in batch["images"]]
    out["masks"] = [t.to(device) for t in batch["masks"]]
    out["rpcs"] = [r.to(device) for r in batch["rpcs"]]
    for k in ("height_range", "gsd", "gt", "valid"):
        out[k] = batch[k].to(device)
    return out


def relative_truth(batch: dict[str, Any]) -> torch.Tensor:
    """GT heights in GSD units above the sample's lowest height, (B, 1, H, W) float32."""
    lo = batch["height_range"][:, 0].view(-1, 1, 1, 1)
    g = batch["gsd"].view(-1, 1, 1, 1)
    return ((batch["gt"].to(torch.float64) - lo) / g).to(torch.float32)


def height_metrics(errors: np.ndarray, gsd: np.ndarray) -> dict[str, float]:
    """Absolute errors (metres) and each pixel's GSD -> MAE, RMSE, threshold shares (%)."""
    if errors.size == 0:
        return {"pixels": 0}
    return {
        "pixels": int(errors.size),
        "mae": float(errors.mean()),
        "rmse": float(np.sqrt((errors ** 2).mean())),
        "median": float(np.median(errors)),
        "lt_2_5m": float((errors < 2.5).mean() * 100),
        "lt_7_5m": float((errors < 7.5).mean() * 100),
        "lt_1gsd": float((errors < gsd).mean() * 100),
        "lt_3gsd": float((errors < 3 * gsd).mean() * 100),
    }


@torch.no_grad()
def evaluate(model: TSSatMVSNet, loader, device: torch.device, max_batches: int = 0) -> dict[str, float]:
    """Final-stage height errors against the truth over a loader's valid pixels."""
    model.eval()
    errs, gsds = [], []
    for i, batch in enumerate(loader):
        if max_batches and i >= max_batches:
            break
        batch = batch_to(batch, device)
        out = model(batch["images"], batch["rpcs"], batch["height_range"], batch["gsd"], batch["masks"])
        err = (out["height"] - batch["gt"].to(torch.float64)).abs()
        valid = batch["valid"]
        errs.append(err[valid].cpu().numpy())
        gsds.append(batch["gsd"].view(-1, 1, 1, 1).expand_as(err)[valid].cpu().numpy())
    model.train()
    return height_metrics(np.concatenate(errs) if errs else np.zeros(0),
                          np.concatenate(gsds) if gsds else np.zeros(0))


def start_from(model: TSSatMVSNet, path: str | os.PathLike, device: torch.device) -> None:
    """Load a weights file's parameters into `model` (same architecture) before training starts.

    The optimizer, schedule and iteration count start afresh: this is fine-tuning, not resume.
    """
    source, info = load_weights(path, device=device)
    if source.architecture_hash() != model.architecture_hash():
        raise InputError("init_weights: weights of another architecture than this config's model", path)
    model.load_state_dict(source.state_dict())
    log.info("starting from the weights in %s (%s iterations)", path, info.get("iterations", "?"))


def _save_checkpoint(path: Path, state: dict[str, Any]) -> None:
    with atomic_path(path) as tmp:
        torch.save(state, tmp)


def _append_jsonl(path: Path, record: dict[str, Any]) -> None:
    with open(path, "a", encoding="utf-8") as f:
        f.write(json.dumps(record) + "\n")


class _StopFlag:
    """Set by SIGINT/SIGTERM: the loop saves a checkpoint at the next iteration and stops."""

    def __init__(self):
        self.stop = False
        self._old = {}

    def __enter__(self):
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                self._old[sig] = signal.signal(sig, self._handle)
            except ValueError:  # not the main thread
                pass
        return self

    def _handle(self, signum, frame):
        self.stop = True

    def __exit__(self, *exc):
        for sig, old in self._old.items():
            signal.signal(sig, old)


def _progress(total: int, start: int):
    """A rich progress bar on a terminal, else None (log lines instead)."""
    if not sys.stderr.isatty():
        return None
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    bar = Progress(TextColumn("train"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                   TextColumn("{task.fields[info]}"), transient=False)
    bar.start()
    bar.add_task("train", total=total, completed=start, info="")
    return bar


def train(config: TrainConfig, rundir: str | os.PathLike, *, resume: bool = False,
          on_log: Callable[[dict[str, Any]], None] | None = None) -> dict[str, Any]:
    """Run (or resume) training into `rundir`; returns the final summary (also in summary.json)."""
    rundir = Path(rundir)
    ckpt_dir = rundir / "checkpoints"
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    device = resolve_device(config.device)
    if config.threads:
        torch.set_num_threads(config.threads)
    torch.manual_seed(config.seed)
    np.random.seed(config.seed % (1 << 32))
    torch.use_deterministic_algorithms(True, warn_only=True)

    train_groups = build_groups(config.data, "train")
    val_groups = build_groups(config.data, "val")
    dc = config.data
    per_group = [min(dc.crops_per_scene, max(1, (g.images[0].shape[0] * g.images[0].shape[1]) // dc.patch ** 2))
                 for g in train_groups]
    train_set = CropDataset(train_groups, sum(per_group), seed=config.seed, patch=dc.patch, views=dc.views,
                            augment=True, min_valid=dc.min_valid, tight_range_prob=dc.tight_range_prob,
                            source_size=dc.source_size)
    val_loader = None
    if val_groups:
        n_val = sum(min(dc.val_crops_per_scene, max(1, (g.images[0].shape[0] * g.images[0].shape[1]) // dc.patch ** 2))
                    for g in val_groups)
        val_set = CropDataset(val_groups, n_val, seed=config.seed + 7919, patch=dc.patch, views=dc.views,
                              augment=False, min_valid=dc.min_valid, tight_range_prob=0.0,
                              source_size=dc.source_size)
        val_loader = torch.utils.data.DataLoader(val_set, batch_size=config.batch, shuffle=False,
                                                 collate_fn=collate, num_workers=0)
    per_epoch = max(1, len(train_set) // config.batch)
    log.info("training: %d crops per epoch (%d iterations), %d validation crops, device %s",
             len(train_set), per_epoch, len(val_loader.dataset) if val_loader else 0, device)

    model = TSSatMVSNet(config.model).to(device)
    optimizer = torch.optim.RMSprop(model.parameters(), lr=config.optim.lr, alpha=config.optim.alpha,
                                    weight_decay=config.optim.weight_decay)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, config.optim.factor)
    iteration = 0
    best = math.inf
    wall_before = 0.0
    if config.init_weights and not resume:
        start_from(model, config.init_weights, device)
    if resume:
        last = ckpt_dir / "last.pt"
        if not last.exists():
            raise InputError("nothing to resume: no checkpoints/last.pt in the run folder", rundir)
        state = torch.load(last, map_location=device, weights_only=False)
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        iteration = int(state["iteration"])
        best = float(state.get("best_mae", math.inf))
        wall_before = float(state.get("wall_s", 0.0))
        log.info("resumed at iteration %d", iteration)

    def checkpoint(name: str = "last.pt") -> None:
        _save_checkpoint(ckpt_dir / name, {
            "model": model.state_dict(), "optimizer": optimizer.state_dict(),
            "scheduler": scheduler.state_dict(), "iteration": iteration, "best_mae": best,
            "wall_s": wall_before + (time.time() - t_start), "model_config": config.model.__dict__,
        })

    def validate_now(epoch: int) -> None:
        nonlocal best
        if val_loader is None:
            return
        metrics = evaluate(model, val_loader, device, config.max_val_batches)
        record = {"iteration": iteration, "epoch": epoch, **metrics}
        _append_jsonl(rundir / "metrics.jsonl", record)
        log.info("validation at iteration %d: %s", iteration, {k: round(v, 3) for k, v in metrics.items()})
        if metrics.get("pixels") and metrics["mae"] < best:
            best = metrics["mae"]
            torch.save(model.state_dict(), ckpt_dir / "best_model.pt")

    t_start = time.time()
    model.train()
    bar = _progress(config.iterations, iteration)
    window: list[dict[str, float]] = []
    t_window = time.time()
    stopped = False
    try:
        with _StopFlag() as flag:
            while iteration < config.iterations:
                epoch, pos = divmod(iteration, per_epoch)
                train_set.epoch = epoch
                order = torch.randperm(len(train_set), generator=torch.Generator().manual_seed(config.seed * 1000003 + epoch))
                for b in range(pos, per_epoch):
                    if iteration >= config.iterations or flag.stop:
                        break
                    idx = order[b * config.batch:(b + 1) * config.batch].tolist()
                    batch = batch_to(collate([train_set[i] for i in idx]), device)
                    out = model(batch["images"], batch["rpcs"], batch["height_range"], batch["gsd"],
                                batch["masks"])
                    loss, parts = total_loss([s["height"] for s in out["stages"]], relative_truth(batch),
                                             batch["valid"], slope_loss=config.model.slope_loss,
                                             temperature=config.model.slope_temperature)
                    optimizer.zero_grad(set_to_none=True)
                    loss.backward()
                    if config.optim.grad_clip:
                        torch.nn.utils.clip_grad_norm_(model.parameters(), config.optim.grad_clip)
                    optimizer.step()
                    scheduler.step()
                    iteration += 1
                    window.append(parts)
                    if iteration % config.log_every == 0 or iteration == config.iterations:
                        dt = time.time() - t_window
                        rec = {"iteration": iteration, "epoch": epoch, "lr": optimizer.param_groups[0]["lr"],
                               "it_per_s": len(window) / max(dt, 1e-9),
                               **{k: float(np.mean([w[k] for w in window])) for k in window[0]}}
                        _append_jsonl(rundir / "train_log.jsonl", rec)
                        if bar is not None:
                            bar.update(bar.task_ids[0], completed=iteration,
                                       info=f"loss {rec['loss']:.3f}  {rec['it_per_s']:.2f} it/s")
                        else:
                            log.info("iteration %d loss %.4f (height %.4f slope %.4f) %.2f it/s", iteration,
                                     rec["loss"], rec["height"], rec["slope"], rec["it_per_s"])
                        if on_log is not None:
                            on_log(rec)
                        window, t_window = [], time.time()
                    if iteration % config.checkpoint_every == 0:
                        checkpoint()
                    if config.keep_every and iteration % config.keep_every == 0:
                        save_weights(model, ckpt_dir / f"weights_{iteration:06d}.pt", {"iterations": iteration})
                if flag.stop:
                    stopped = True
                    break
                if iteration % per_epoch == 0 or iteration >= config.iterations:
                    validate_now(epoch)
    finally:
        if bar is not None:
            bar.stop()
    checkpoint()
    if stopped:
        log.warning("training interrupted at iteration %d; checkpoint saved (resume with --resume)", iteration)
        raise KeyboardInterrupt
    summary = {"iterations": iteration, "best_val_mae": None if math.isinf(best) else best,
               "wall_s": wall_before + (time.time() - t_start), "device": str(device)}
    best_path = ckpt_dir / "best_model.pt"
    if best_path.exists():
        model.load_state_dict(torch.load(best_path, map_location=device, weights_only=True))
    summary["model"] = model
    return summary
