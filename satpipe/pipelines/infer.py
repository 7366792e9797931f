"""`satpipe infer`: per-view height maps of a scene with TS-SatMVSNet.

    DIR/heights/<id>.tif          float32 heights (WGS84 ellipsoid) in the view's geometry, RPC tags, NaN nodata
    DIR/confidence/<id>.tif       float32 probability mass near the estimate (0..1), NaN nodata
    DIR/slope/<id>.tif            optional: slope |max(3x3) - centre| (metres)
    DIR/slope_direction/<id>.tif  optional: slope-direction codes 0..8 (255 nodata)
    DIR/unrefined_heights/<id>.tif with `refine`: the heights before the refiner
    DIR/config.toml               the resolved InferConfig
    DIR/scene.json                written last: the input scene plus products heights/confidence

Each reference view (pairs.json, else every view with all others as sources) is inferred
tile by tile (satpipe.mvs.inference), after a coarse pass at 1/4 resolution over the whole
height range that narrows each tile's search range (`range_prepass`), and with `upsample`
a second pass at N times the resolution blended into the first (satpipe.mvs.upsampled_pass),
and with `refine` the image-guided refiner sharpening the result (satpipe.mvs.refine_pass).
Reference views are independent tasks: with `scheduler` local[:N] or tcp://HOST:PORT they
run on Dask workers (one torch thread each, the model loaded once per worker), writing into
`outdir` on a file system the workers share.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Literal, Sequence

from satpipe.config import save_config
from satpipe.errors import ConfigError, GeometryError, InputError
from satpipe.io.atomic import prepare_output_dir
from satpipe.io.pairs import all_pairs, load_pairs
from satpipe.io.raster import limited_gdal_cache
from satpipe.io.scene import Scene, load_scene, save_scene

log = logging.getLogger(__name__)

#: warn when more than this share of a view's pixels has its likeliest first-stage plane at a
#: limit of the height range (0-0.2 % on synthetic scenes whose range holds the terrain; when
#: the range misses it, 25-30 % at full resolution and 7-8 % in the 1/4 coarse pass)
LIMIT_WARNING = 0.05


@dataclass
class InferConfig:
    """Options of `satpipe infer`."""

    weights: str | None = None  # default: the weights shipped in satpipe/weights
    pairs: str | None = None  # pairs.json (default: every view against all others)
    tile: int = 512
    overlap: int = 64
    device: Literal["auto", "cpu", "cuda"] = "auto"
    threads: int = 0  # torch CPU threads per tile worker (0: torch's default with one worker, else 1)
    tile_workers: int = 0  # tiles inferred at once on CPU (0: one per core, by `threads`; 1 on a Dask worker)
    source_margin: int = 16  # pixels added around each source window
    range_prepass: int = 4  # first infer at 1/N resolution to narrow each tile's height range (0: off)
    #: also infer each view at N times its resolution and blend the two height maps (1: off)
    upsample: int = 1
    #: the two passes are averaged where they differ by at most this many GSD (else the first stands)
    upsample_max_difference_gsd: float = 2.0
    #: the fine pass weighs one half where the first pass's Laplacian reaches this (GSD per
    #: pixel^2), in proportion below: the blur it corrects matters where the surface bends (0: always half)
    upsample_curvature_gsd: float = 0.05
    #: sharpen each view's heights where its image shows the edge (satpipe.mvs.refinement)
    refine: bool = False
    refiner_weights: str | None = None  # default: the refiner shipped in satpipe/weights
    max_sources: int = 0  # 0: all the sources pairs.json lists
    slope_maps: bool = False
    planes: list[int] | None = None  # override the weights' plane counts
    warp_step: int | None = None
    model: dict[str, Any] = field(default_factory=dict)  # other ModelConfig overrides
    memory_gib: float = 0.0  # memory a CPU tile may use (0: what is available); bigger tiles are shrunk
    scheduler: str = "serial"  # where reference views run: serial, local[:N] or tcp://HOST:PORT

    def validate(self) -> None:
        from satpipe.mvs.model import SIZE_MULTIPLE

        if self.tile % SIZE_MULTIPLE or self.tile < 2 * SIZE_MULTIPLE:
            raise ConfigError(f"tile must be a multiple of {SIZE_MULTIPLE} and at least {2 * SIZE_MULTIPLE}, got {self.tile}")
        if not 0 <= self.overlap < self.tile:
            raise ConfigError(f"overlap must be in [0, tile), got {self.overlap}")
        if min(self.source_margin, self.max_sources, self.threads, self.tile_workers, self.memory_gib) < 0:
            raise ConfigError("source_margin, max_sources, threads, tile_workers and memory_gib must be >= 0")
        if self.range_prepass < 0 or self.range_prepass == 1:
            raise ConfigError(f"range_prepass must be 0 (off) or a factor >= 2, got {self.range_prepass}")
        if not 1 <= self.upsample <= 4:
            raise ConfigError(f"upsample must be 1 (off), 2, 3 or 4, got {self.upsample}")
        if not self.upsample_max_difference_gsd > 0:
            raise ConfigError(f"upsample_max_difference_gsd must be > 0, got {self.upsample_max_difference_gsd}")
        if not self.upsample_curvature_gsd >= 0:
            raise ConfigError(f"upsample_curvature_gsd must be >= 0, got {self.upsample_curvature_gsd}")
        from satpipe.pipelines.executor import check_scheduler

        check_scheduler(self.scheduler)


def _scene_gsd(scene: Scene, view) -> float:
    if view.gsd:
        return float(view.gsd)
    if scene.gsd:
        return float(scene.gsd)
    from satpipe.geometry.angles import ground_sampling_distance

    rpc = view.rpc_model()
    alt = sum(scene.height_range) / 2
    lon, lat = rpc.localization((view.width - 1) / 2, (view.height - 1) / 2, alt)
    return float(ground_sampling_distance(rpc, lon, lat, alt))


#: networks already loaded in this process, by (weights, overrides, device)
_MODELS: dict[str, Any] = {}
#: the refiner loaded in this process, by (weights, device)
_REFINERS: dict[str, Any] = {}


def _model_overrides(config: InferConfig) -> dict[str, Any]:
    overrides = dict(config.model)
    if config.planes is not None:
        overrides["planes"] = list(config.planes)
    if config.warp_step is not None:
        overrides["warp_step"] = config.warp_step
    return overrides


def _load_model(config: InferConfig, device):
    """The network of `config` (loaded once per process), BatchNorm folded for inference."""
    import json

    from satpipe.mvs.inference import fuse_batchnorm
    from satpipe.mvs.weights_file import load_weights

    key = json.dumps([config.weights, _model_overrides(config), str(device)], sort_keys=True)
    if key not in _MODELS:
        model, info = load_weights(config.weights, _model_overrides(config), device)
        _MODELS.clear()
        _MODELS[key] = (fuse_batchnorm(model), info)
    return _MODELS[key]


def _load_refiner(config: InferConfig, device):
    """The height refiner of `config` (loaded once per process)."""
    from satpipe.mvs.refinement import load_refiner

    key = f"{config.refiner_weights}|{device}"
    if key not in _REFINERS:
        _REFINERS.clear()
        _REFINERS[key] = load_refiner(config.refiner_weights, device)
    return _REFINERS[key]


def tile_parallelism(config: InferConfig, device) -> tuple[int, int]:
    """(tile workers, torch threads per worker; 0 = torch's setting) of one inference task.

    On CPU, by default, every core the process may use runs a tile of its own on one thread
    (`threads` each when set): tiles are independent, and per-tile parallelism scales better
    than torch's threads inside one tile, where the small warping blocks and grid sampling
    keep the second core partly idle. A Dask worker runs one tile at a time: the cluster
    already runs views side by side. On CUDA one tile at a time.
    """
    import os

    from satpipe.mvs.memory import current_dask_worker

    if device.type != "cpu":
        return 1, config.threads
    if config.tile_workers:
        return config.tile_workers, config.threads or (1 if config.tile_workers > 1 else 0)
    if current_dask_worker() is not None:
        return 1, config.threads
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    threads = config.threads or 1
    return max(1, cores // threads), threads


def _infer_task(task: dict[str, Any], progress=None) -> dict[str, Any]:
    """Infer one reference view (a picklable task, run in this process or on a Dask worker)."""
    import torch

    from satpipe.io.atomic import remove_tree
    from satpipe.mvs.inference import coarse_pass, describe, infer_view
    from satpipe.mvs.refine_pass import refine_view
    from satpipe.mvs.train import resolve_device
    from satpipe.mvs.upsampled_pass import upsampled_pass

    config: InferConfig = task["config"]
    if config.threads:
        torch.set_num_threads(config.threads)
    device = resolve_device(config.device)
    model, _ = _load_model(config, device)
    workers, threads = tile_parallelism(config, device)
    with limited_gdal_cache():  # the tiles' windows and outputs, not whole images, in GDAL's cache
        out = Path(task["out"])
        paths = task["paths"]
        coarse = None
        if config.range_prepass:
            work = out / ".prepass" / task["ref"].id
            try:
                coarse = coarse_pass(model, task["ref"], task["sources"], task["height_range"], task["gsd"],
                                     config.range_prepass, work, tile=config.tile, device=device,
                                     memory_limit_gib=config.memory_gib, tile_workers=workers,
                                     worker_threads=threads)
            finally:
                remove_tree(work)
        slopes = {"out_slope": out / paths["slope"] if "slope" in paths else None,
                  "out_slope_direction": out / paths["slope_direction"] if "slope_direction" in paths else None}
        options = dict(tile=config.tile, overlap=config.overlap, source_margin=config.source_margin, device=device,
                       memory_limit_gib=config.memory_gib, tile_workers=workers, worker_threads=threads)
        fine, refine = config.upsample > 1, config.refine
        work = out / ".passes" / task["ref"].id
        final_h, final_c = out / paths["heights"], out / paths["confidence"]
        try:
            if fine or refine:  # earlier passes go to the work folder, the last one to the outputs
                work.mkdir(parents=True, exist_ok=True)
            # the heights the refiner starts from are kept (unrefined_heights: fusion's consistency test)
            unrefined = (out / paths["unrefined_heights"], work / "unrefined_confidence.tif") if refine else None
            first_out = ({"out_heights": work / "heights.tif", "out_confidence": work / "confidence.tif"} if fine
                         else {"out_heights": unrefined[0], "out_confidence": unrefined[1]} if refine
                         else {"out_heights": final_h, "out_confidence": final_c, **slopes})
            result = infer_view(model, task["ref"], task["sources"], task["height_range"], task["gsd"],
                                coarse=coarse, progress=progress, **first_out, **options)
            if fine:
                first = result

                def fine_progress(k: int, n: int) -> None:
                    if progress is not None:
                        progress(first.tiles + k, first.tiles + n)

                blend_out = ((*unrefined, None, None) if refine else
                             (final_h, final_c, slopes["out_slope"], slopes["out_slope_direction"]))
                result = upsampled_pass(model, task["ref"], task["sources"], task["height_range"], task["gsd"],
                                        config.upsample, first, work, blend_out[0], blend_out[1], coarse=coarse,
                                        progress=fine_progress, max_difference_gsd=config.upsample_max_difference_gsd,
                                        curvature_gsd=config.upsample_curvature_gsd, out_slope=blend_out[2],
                                        out_slope_direction=blend_out[3], **options)
            if refine:
                refiner, _ = _load_refiner(config, device)
                result = refine_view(refiner, task["ref"], task["gsd"], result, final_h, final_c, **slopes,
                                     device=device)
        finally:
            if fine or refine:
                remove_tree(work)
    return describe(result)


def run_infer(inputs: Sequence[str | Path], outdir: str | Path, config: InferConfig | None = None, *,
              overwrite: bool = False, progress: Callable[[int, int], None] | None = None) -> Scene:
    """Infer every reference view of the scene folder inputs[0] into `outdir`; returns the output Scene.

    progress(done, total) is called as tiles finish (as views finish on a Dask scheduler).
    """
    from satpipe.mvs.inference import ViewInput, overlapping_sources, plan_tiles
    from satpipe.mvs.train import resolve_device
    from satpipe.pipelines.executor import make_executor, scheduler_kind

    config = config or InferConfig()
    config.validate()
    inputs = list(inputs)
    if len(inputs) != 1:
        raise ConfigError(f"infer takes one scene folder, got {len(inputs)}")
    scene = inputs[0] if isinstance(inputs[0], Scene) else load_scene(inputs[0])
    pairs = load_pairs(config.pairs, scene.view_ids) if config.pairs else all_pairs(scene.view_ids)
    if len(scene.views) < 2:
        raise InputError("a scene needs at least two views for stereo", scene.root)
    device = resolve_device(config.device)
    kind, workers = scheduler_kind(config.scheduler)
    if device.type == "cuda" and kind == "local" and workers != 1:
        log.warning("--scheduler %s: every local Dask worker loads the network and a tile onto the same GPU "
                    "(local:1 or serial if it runs out of memory)", config.scheduler)
    # refuses bad weights before anything is written; where workers infer, checked on the CPU
    _, info = _load_model(config, device if kind == "serial" else resolve_device("cpu"))
    refiner_info = _load_refiner(config, resolve_device("cpu"))[1] if config.refine else None
    from satpipe.mvs.inference import check_matchable

    named = {pair.reference for pair in pairs} | {s.id for pair in pairs for s in pair.sources}
    with limited_gdal_cache():
        for view in scene.views:  # an empty or flat image gives one clear error, not NaN heights
            if view.id in named:
                check_matchable(view.image)
    out = prepare_output_dir(outdir, overwrite=overwrite)
    save_config(config, out / "config.toml")
    lo, hi = scene.height_range
    views = {v.id: ViewInput(v.id, v.image, v.rpc_model(), v.width, v.height) for v in scene.views}
    names = (["heights", "confidence"] + (["slope", "slope_direction"] if config.slope_maps else [])
             + (["unrefined_heights"] if config.refine else []))
    tasks = []
    for pair in pairs:
        ref = views[pair.reference]
        wanted = [s.id for s in pair.sources][: config.max_sources or None]
        seen = overlapping_sources(ref.rpc, (ref.width, ref.height),
                                   [(s, views[s].rpc, views[s].width, views[s].height) for s in wanted], lo, hi)
        for s in wanted:
            if s not in seen:
                log.warning("view %s does not overlap reference %s over heights [%.0f, %.0f]; left out", s, ref.id,
                            lo, hi)
        if not seen:
            raise GeometryError(f"reference view {ref.id!r} overlaps none of its sources "
                                f"({', '.join(wanted)}) over heights [{lo:.0f}, {hi:.0f}] m", scene.root)
        tasks.append({"config": config, "ref": ref, "sources": [views[s] for s in seen], "height_range": (lo, hi),
                      "gsd": _scene_gsd(scene, scene.view(ref.id)), "out": str(out),
                      "paths": {name: f"{name}/{ref.id}.tif" for name in names}, "seen": seen,
                      "tiles": sum(len(plan_tiles(ref.width * f, ref.height * f, config.tile, config.overlap))
                                   for f in sorted({1, config.upsample}))})
    total = sum(t["tiles"] for t in tasks)
    done = [0]
    with make_executor(config.scheduler) as executor:
        if executor.distributed:
            def view_done(index: int, _result) -> None:
                done[0] += tasks[index]["tiles"]
                if progress is not None:
                    progress(done[0], total)

            results = executor.map(_infer_task, tasks, on_done=view_done)
        else:
            results = []
            for task in tasks:
                base = done[0]

                def tile_done(k: int, _n: int, base=base) -> None:
                    if progress is not None:
                        progress(base + k, total)

                results.append(_infer_task(task, tile_done))
                done[0] = base + task["tiles"]
    from satpipe.io.atomic import remove_tree

    remove_tree(out / ".prepass")
    remove_tree(out / ".passes")
    products: dict[str, dict[str, str]] = {name: {} for name in names}
    report = {}
    for task, result in zip(tasks, results):
        vid = task["ref"].id
        if result["valid_fraction"] == 0:
            raise GeometryError(f"no valid height for view {vid!r}: its sources do not see it", scene.root)
        if result["at_range_limit"] > LIMIT_WARNING:
            log.warning("for %.0f%% of the pixels of view %s the best match lies at a limit of the height range "
                        "[%.0f, %.0f] m: the range probably misses the terrain", 100 * result["at_range_limit"], vid,
                        lo, hi)
        for name in names:
            products[name][vid] = str((out / task["paths"][name]).resolve())  # save_scene makes it relative
        report[vid] = {"sources": task["seen"], **result}
    result_scene = dataclasses.replace(
        scene, products={**scene.products, **products},
        info={**scene.info, "infer": {"weights": str(config.weights or "default"), "weights_info": info,
                                      "refiner": None if refiner_info is None else {
                                          "weights": str(config.refiner_weights or "default"), "info": refiner_info},
                                      "device": str(device), "views": report}})
    save_scene(result_scene, out)
    return result_scene
