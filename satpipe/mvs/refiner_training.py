"""Training the height refiner on the network's own height maps against the truth.

The data are `satpipe infer` output folders of synthetic scenes (their scene.json lists the
views' images, the inferred heights and confidence, and the true heights `gt_heights` that
`satpipe synth` wrote): the refiner learns to undo the blur of these very heights. One
iteration draws `batch` random patches (random view, position, rotation by 90 degrees and
flip) from the training views; the loss is the mean |refined - true| in GSD units over the
pixels where the inferred height is within `max_error_gsd` of the truth (further off, the
fault is the match, not the blur, and no local step can mend it). Each iteration's draw
depends only on the seed and the iteration, so a resumed run is the run uninterrupted.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Literal

import numpy as np
import torch

from satpipe.errors import ConfigError, InputError
from satpipe.mvs.refinement import HeightRefiner, RefinerConfig, refine_block

log = logging.getLogger(__name__)


@dataclass
class RefinerTrainConfig:
    """Everything a refiner training run depends on; saved as RUNDIR/config.toml."""

    runs: list[str] = field(default_factory=list)  # satpipe infer output folders (training)
    val_runs: list[str] = field(default_factory=list)  # the same, for validation
    refiner: RefinerConfig = field(default_factory=RefinerConfig)
    iterations: int = 3000
    batch: int = 8
    patch: int = 64
    lr: float = 1e-3  # Adam; cosine decay to 0 over the iterations
    max_error_gsd: float = 4.0
    seed: int = 0
    threads: int = 0  # torch CPU threads (0: torch's default)
    device: Literal["auto", "cpu", "cuda"] = "auto"
    checkpoint_every: int = 250
    log_every: int = 50

    def validate(self) -> None:
        if not self.runs:
            raise ConfigError("refiner training needs runs: satpipe infer output folders of synthetic scenes")
        if min(self.iterations, self.batch, self.checkpoint_every, self.log_every) < 1 or self.patch < 16:
            raise ConfigError("iterations, batch, checkpoint_every, log_every >= 1 and patch >= 16 are required")
        if not (self.lr > 0 and self.max_error_gsd > 0):
            raise ConfigError("lr and max_error_gsd must be > 0")
        self.refiner.validate()


@dataclass
class ViewMaps:
    """One view's arrays, (h, w) float32 each (NaN where none), and its GSD in metres."""

    image: np.ndarray
    heights: np.ndarray
    confidence: np.ndarray
    truth: np.ndarray
    gsd: float
    name: str


def load_run(folder: str | Path) -> list[ViewMaps]:
    """Every view of an infer output folder that has inferred and true heights."""
    from satpipe.io.raster import open_raster, read_intensity, read_nodata_masked
    from satpipe.io.scene import load_scene
    from satpipe.pipelines.infer import _scene_gsd

    scene = load_scene(folder)
    if "gt_heights" not in scene.products or "heights" not in scene.products:
        raise InputError("not an infer output of a synthetic scene (no heights or gt_heights product)", folder)
    maps = []
    for view in scene.views:
        if view.id not in scene.products["heights"] or view.id not in scene.products["gt_heights"]:
            continue
        with open_raster(view.image) as ds:
            values, valid = read_intensity(ds)
        image = np.where(valid, values, np.nan).astype(np.float32)
        maps.append(ViewMaps(image, read_nodata_masked(scene.product_path("heights", view.id)),
                             read_nodata_masked(scene.product_path("confidence", view.id)),
                             read_nodata_masked(scene.product_path("gt_heights", view.id)), _scene_gsd(scene, view),
                             "/".join([*Path(folder).resolve().parts[-2:], view.id])))
    if not maps:
        raise InputError("no view with both inferred and true heights", folder)
    return maps


def draw_batch(maps: list[ViewMaps], seed: int, iteration: int, batch: int, patch: int) -> dict[str, torch.Tensor]:
    """`batch` random patches -> {"image", "heights", "confidence", "truth": (B, 1, p, p), "gsd": (B,)}."""
    rng = np.random.default_rng([seed, iteration])
    out: dict[str, list] = {"image": [], "heights": [], "confidence": [], "truth": [], "gsd": []}
    for _ in range(batch):
        m = maps[int(rng.integers(len(maps)))]
        h, w = m.heights.shape
        p = min(patch, h, w)
        y, x = int(rng.integers(0, h - p + 1)), int(rng.integers(0, w - p + 1))
        turns, flip = int(rng.integers(4)), bool(rng.integers(2))
        for key in ("image", "heights", "confidence", "truth"):
            a = np.rot90(getattr(m, key)[y:y + p, x:x + p], turns)
            out[key].append(np.ascontiguousarray(a[:, ::-1] if flip else a))
        out["gsd"].append(m.gsd)
    return {**{k: torch.from_numpy(np.stack(v)[:, None]) for k, v in out.items() if k != "gsd"},
            "gsd": torch.tensor(out["gsd"], dtype=torch.float64)}


def loss_on(refined: torch.Tensor, batch: dict[str, torch.Tensor], max_error_gsd: float) -> torch.Tensor:
    """Mean |refined - truth| / GSD over the pixels whose input height is within max_error_gsd of the truth."""
    g = batch["gsd"].view(-1, 1, 1, 1).to(refined.dtype)
    h, truth = batch["heights"], batch["truth"]
    use = torch.isfinite(h) & torch.isfinite(truth) & ((h - truth).abs() < max_error_gsd * g)
    if not bool(use.any()):
        return refined.sum() * 0.0
    return ((refined - truth).abs() / g)[use].mean()


@torch.no_grad()
def validate_views(refiner: HeightRefiner, maps: list[ViewMaps], device: torch.device) -> dict[str, Any]:
    """Per-view MAE (metres) before and after refinement, over the pixels with both heights."""
    refiner.eval()
    views, before, after, count = {}, 0.0, 0.0, 0
    for m in maps:
        refined = refine_block(refiner, m.image, m.heights, m.confidence, m.gsd, device)
        ok = np.isfinite(m.heights) & np.isfinite(m.truth)
        e0, e1 = np.abs(m.heights - m.truth)[ok], np.abs(refined - m.truth)[ok]
        views[m.name] = {"mae_before": float(e0.mean()), "mae_after": float(e1.mean())}
        before, after, count = before + float(e0.sum()), after + float(e1.sum()), count + int(ok.sum())
    refiner.train()
    return {"mae_before": before / max(count, 1), "mae_after": after / max(count, 1), "views": views}


def train_refiner(config: RefinerTrainConfig, rundir: str | Path, *, resume: bool = False,
                  on_log: Callable[[dict[str, Any]], None] | None = None) -> dict[str, Any]:
    """Train (or resume) into `rundir`; returns the summary (validation before/after, wall time).

    SIGINT or SIGTERM saves a checkpoint and raises KeyboardInterrupt (continue with `resume`).
    on_log(record) is called with every logged record.
    """
    from satpipe.mvs.train import _append_jsonl, _save_checkpoint, _StopFlag, resolve_device

    rundir = Path(rundir)
    (rundir / "checkpoints").mkdir(parents=True, exist_ok=True)
    device = resolve_device(config.device)
    if config.threads:
        torch.set_num_threads(config.threads)
    torch.manual_seed(config.seed)
    train_maps = [m for run in config.runs for m in load_run(run)]
    val_maps = [m for run in config.val_runs for m in load_run(run)]
    refiner = HeightRefiner(config.refiner).to(device)
    optimizer = torch.optim.Adam(refiner.parameters(), lr=config.lr)
    iteration, wall_before = 0, 0.0
    last = rundir / "checkpoints" / "last.pt"
    if resume:
        if not last.exists():
            raise InputError("nothing to resume: no checkpoints/last.pt in the run folder", rundir)
        state = torch.load(last, map_location=device, weights_only=False)
        refiner.load_state_dict(state["refiner"])
        optimizer.load_state_dict(state["optimizer"])
        iteration, wall_before = int(state["iteration"]), float(state.get("wall_s", 0.0))
    log.info("refiner training: %d training views, %d validation views, device %s", len(train_maps),
             len(val_maps), device)
    t0 = time.time()

    def checkpoint() -> None:
        _save_checkpoint(last, {"refiner": refiner.state_dict(), "optimizer": optimizer.state_dict(), "iteration": iteration,
                     "wall_s": wall_before + time.time() - t0})

    losses: list[float] = []
    t_window = time.time()
    refiner.train()
    with _StopFlag() as flag:
        while iteration < config.iterations and not flag.stop:
            for group in optimizer.param_groups:
                group["lr"] = config.lr * 0.5 * (1 + math.cos(math.pi * iteration / config.iterations))
            batch = {k: v.to(device) for k, v in draw_batch(train_maps, config.seed, iteration, config.batch,
                                                            config.patch).items()}
            refined = refiner(batch["image"], batch["heights"], batch["confidence"], batch["gsd"])
            loss = loss_on(refined, batch, config.max_error_gsd)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            iteration += 1
            losses.append(float(loss.detach()))
            if iteration % config.log_every == 0 or iteration == config.iterations:
                record = {"iteration": iteration, "loss": float(np.mean(losses)),
                          "it_per_s": len(losses) / max(time.time() - t_window, 1e-9)}
                _append_jsonl(rundir / "train_log.jsonl", record)
                log.info("refiner iteration %d loss %.4f", iteration, record["loss"])
                if on_log is not None:
                    on_log(record)
                losses, t_window = [], time.time()
            if iteration % config.checkpoint_every == 0:
                checkpoint()
    checkpoint()
    if flag.stop:
        log.warning("refiner training interrupted at iteration %d; checkpoint saved (resume with --resume)",
                    iteration)
        raise KeyboardInterrupt
    summary: dict[str, Any] = {"iterations": iteration, "wall_s": wall_before + time.time() - t0,
                               "device": str(device)}
    if val_maps:
        summary["validation"] = validate_views(refiner, val_maps, device)
    summary["refiner"] = refiner
    return summary
