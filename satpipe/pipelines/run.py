"""`satpipe run`: crop -> adjust -> select-views -> infer -> fuse-dsm -> evaluate, cached on disk.

Each stage runs in its own folder under the run folder. Its key hashes its inputs (file
contents for the first stage, the key of the stage it reads for the others), its resolved
config (with the contents of the files it names, such as the weights) and the package
version; a folder whose manifest holds the same key is reused. A stage becomes complete
only when its manifest is renamed into place, so a run killed at any moment resumes from
the last complete stage. `summary.json`, written last, marks a finished run.

Relative paths in a run config file are relative to the folder holding that file; relative
paths given on the command line are relative to the working directory. Both are made
absolute before the run, and the resolved config is saved as RUN/config.toml.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

from satpipe import __version__
from satpipe.config import from_dict, load_config, save_config, to_dict
from satpipe.errors import ConfigError, InputError, ResourceError
from satpipe.io.atomic import atomic_path, write_json
from satpipe.mvs.allocator import release_freed_memory
from satpipe.pipelines.cache import (MANIFEST, StageRecord, hash_file, hash_inputs, invalidate, is_complete, mark_complete,
                                     read_manifest, stage_key)

log = logging.getLogger(__name__)

STAGES = ("crop", "adjust", "select-views", "infer", "fuse-dsm", "evaluate")
SKIPPABLE = ("adjust", "select-views")
SUMMARY_FILE = "summary.json"
LOG_FILE = "run.log"
CONFIG_FILE = "config.toml"
DSM_FILE = "dsm.tif"
LOCK_FILE = ".run.lock"
#: config keys that never change a stage's result, left out of its key
_NOT_IN_KEY = {"overwrite", "scheduler", "device"}
#: keys of each stage table that name files: resolved like the run's paths, hashed by content in keys
PATH_KEYS = {"crop": ("geojson", "dem"), "infer": ("weights", "pairs"),
             "fuse_dsm": ("heights_dir", "confidence_dir")}
#: crop keys that give the area of interest (one of them)
AOI_KEYS = {"bbox", "geojson", "window"}
#: crop keys that give the height range (one of them)
HEIGHT_KEYS = {"height_range", "dem"}
#: the run's own keys that name files or folders
_RUN_PATHS = ("out", "scene", "truth", "mask")
#: torch threads of each inference task unless the infer table says otherwise (see docs/pipeline.md)
DEFAULT_INFER_THREADS = 1


@dataclass
class RunConfig:
    """A whole run: inputs, the stages to skip, and each stage's own options (TOML tables)."""

    out: str | None = None  # the run folder; default runs/<config file stem>, else "run"
    images: list[str] = field(default_factory=list)  # source images: the run starts with crop
    scene: str | None = None  # or an existing scene folder (e.g. from satpipe synth): no crop
    truth: str | None = None  # a truth (or reference) DSM: the run ends with evaluate
    mask: str | None = None  # evaluate only where this raster is non-zero
    skip: list[str] = field(default_factory=list)  # stages left out: adjust, select-views
    scheduler: str = "serial"  # where inference views and fusion tiles run: serial, local[:N], tcp://HOST:PORT
    crop: dict[str, Any] = field(default_factory=dict)
    adjust: dict[str, Any] = field(default_factory=dict)
    select_views: dict[str, Any] = field(default_factory=dict)
    infer: dict[str, Any] = field(default_factory=dict)
    fuse_dsm: dict[str, Any] = field(default_factory=dict)
    evaluate: dict[str, Any] = field(default_factory=dict)

    def validate(self) -> None:
        """Checks that hold for a file alone (the inputs may still come from the command line)."""
        from satpipe.pipelines.executor import check_scheduler

        unknown = sorted(set(self.skip) - set(SKIPPABLE))
        if unknown:
            raise ConfigError(f"skip: only adjust and select-views can be skipped, not {unknown[0]!r}")
        check_scheduler(self.scheduler)

    def check_inputs(self) -> None:
        """The run has exactly one starting point."""
        if bool(self.images) == bool(self.scene):
            raise ConfigError("give either images (to crop) or an existing scene folder, not both"
                              if self.images else "give the images to crop, or an existing scene folder (--scene)")
        if self.mask and not self.truth:
            raise ConfigError("a mask needs a truth DSM to evaluate against")


def _absolute(path: str | None, base: Path) -> str | None:
    if path is None:
        return None
    p = Path(path).expanduser()
    return str(p if p.is_absolute() else (base / p).resolve())


def _with_absolute_paths(run: RunConfig, base: Path) -> RunConfig:
    """The same run with every relative path taken relative to `base`."""
    changes: dict[str, Any] = {k: _absolute(getattr(run, k), base) for k in _RUN_PATHS}
    changes["images"] = [_absolute(p, base) for p in run.images]
    for table, keys in PATH_KEYS.items():
        values = dict(getattr(run, table))
        for k in keys:
            if isinstance(values.get(k), str):
                values[k] = _absolute(values[k], base)
        changes[table] = values
    return dataclasses.replace(run, **changes)


def load_run_config(source: str | os.PathLike | None = None, overrides: dict[str, Any] | None = None,
                    crop_overrides: dict[str, Any] | None = None) -> RunConfig:
    """A run config from a TOML file (paths relative to it) and command-line values (relative to
    the working directory); every path comes back absolute."""
    run = load_config(RunConfig, source) if source is not None else RunConfig()
    if source is not None:
        run = _with_absolute_paths(run, Path(source).resolve().parent)
    given = {k: v for k, v in (overrides or {}).items() if v is not None and v != [] and v != ()}
    if "scene" in given and "images" not in given:  # a starting point given here replaces the file's
        given["images"] = []
    elif "images" in given and "scene" not in given and run.scene is not None:
        run = dataclasses.replace(run, scene=None)
    if given:
        run = from_dict(RunConfig, {**to_dict(run), **given})
    crop_given = {k: v if isinstance(v, str) else list(v) for k, v in (crop_overrides or {}).items() if v}
    if crop_given:
        crop = dict(run.crop)
        for keys in (AOI_KEYS, HEIGHT_KEYS):  # an AOI or height source on the command line replaces the file's
            if keys & set(crop_given):
                crop = {k: v for k, v in crop.items() if k not in keys}
        run.crop = {**crop, **crop_given}
    if run.out is None:
        run.out = str(Path("runs") / Path(source).stem) if source is not None else "run"
    return _with_absolute_paths(run, Path.cwd())


@dataclass
class PlannedStage:
    """One stage of the plan: where it writes, its key, whether the cache holds it, what it makes."""

    name: str
    folder: Path
    key: str
    cached: bool
    config: Any
    outputs: list[str] = field(default_factory=list)


@dataclass
class RunResult:
    """What `run_pipeline` returns (and writes as summary.json)."""

    folder: Path
    stages: list[StageRecord]
    dsm: Path | None
    metrics: dict[str, Any] | None
    wall_seconds: float = 0.0


@dataclass
class RunCallbacks:
    """How a caller follows a run: `plan(stages)` once, then `stage(planned, event)` with event
    'start', 'cached' or 'done', and `tiles(planned, done, total)` as a stage's tiles finish."""

    plan: Callable[[list[PlannedStage]], None] | None = None
    stage: Callable[[PlannedStage, str], None] | None = None
    tiles: Callable[[PlannedStage, int, int], None] | None = None


# --------------------------------------------------------------------------- stage adapters
def _stage_config(name: str, run: RunConfig) -> Any:
    """The typed config of one stage, from its table in the run config."""
    table = dict(getattr(run, name.replace("-", "_")))
    if name == "crop":
        from satpipe.pipelines.crop import CropConfig as cls
    elif name == "adjust":
        from satpipe.pipelines.adjust import AdjustConfig as cls
    elif name == "select-views":
        from satpipe.pipelines.select_views import SelectViewsConfig as cls
    elif name == "infer":
        from satpipe.pipelines.infer import InferConfig as cls
        table = {"threads": DEFAULT_INFER_THREADS, **table, "scheduler": run.scheduler}
    elif name == "fuse-dsm":
        from satpipe.fusion.config import FuseDsmConfig as cls
        table = {**table, "scheduler": run.scheduler}
    else:
        from satpipe.pipelines.evaluate import EvaluateConfig as cls
    return from_dict(cls, table, prefix=f"{name.replace('-', '_')}.")


def _file_key(path: str | None) -> str:
    """A path's content hash for a stage key (so moving a file keeps the key, editing it does not)."""
    if path is None:
        return "none"
    p = Path(path)
    if p.is_file():
        return f"blake2b:{hash_file(p)}"
    return f"blake2b:{hash_inputs([p])}" if p.is_dir() else f"missing:{p.name}"


def _key_config(name: str, config: Any) -> dict[str, Any]:
    data = {k: v for k, v in to_dict(config).items() if k not in _NOT_IN_KEY}
    for k in PATH_KEYS.get(name.replace("-", "_"), ()):
        data[k] = _file_key(getattr(config, k, None))
    if name == "infer" and config.weights is None:
        from satpipe.mvs.weights_file import default_weights_path

        data["weights"] = _file_key(str(default_weights_path()))
    return data


def _figures_of_adjust(folder: Path) -> dict[str, Any]:
    import json

    from satpipe.pipelines.adjust import REPORT_FILE

    try:
        report = json.loads((folder / REPORT_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    return {"tie_points": report.get("tie_points"),
            "residual_before_px": (report.get("residual_before") or {}).get("median"),
            "residual_after_px": (report.get("residual_after") or {}).get("median")}


def _run_stage(stage: PlannedStage, upstream: dict[str, Path], run: RunConfig,
               tiles: Callable[[int, int], None] | None) -> dict[str, Any]:
    """Run one stage into its folder; return its key figures."""
    cfg = stage.config
    if dataclasses.is_dataclass(cfg) and hasattr(cfg, "overwrite"):
        cfg = dataclasses.replace(cfg, overwrite=True)
    scene_in = upstream.get("scene")
    if stage.name == "crop":
        from satpipe.pipelines.crop import run_crop

        if cfg.tile is not None:
            raise ConfigError("crop.tile is not supported inside satpipe run: run one scene per tile")
        scene = run_crop(run.images, stage.folder, cfg)
        return {"views": len(scene.views), "height_range": list(scene.height_range)}
    if stage.name == "adjust":
        from satpipe.pipelines.adjust import run_adjust

        scene = run_adjust(scene_in, stage.folder, cfg)
        return {"views": len(scene.views), **_figures_of_adjust(stage.folder)}
    if stage.name == "select-views":
        from satpipe.pipelines.select_views import PAIRS_FILE, run_select_views

        run_select_views(scene_in, stage.folder, cfg)
        from satpipe.io.pairs import load_pairs

        pairs = load_pairs(stage.folder / PAIRS_FILE)
        return {"references": {p.reference: [s.id for s in p.sources] for p in pairs}}
    if stage.name == "infer":
        from satpipe.pipelines.infer import run_infer

        if "pairs" in upstream:
            cfg = dataclasses.replace(cfg, pairs=str(upstream["pairs"]))
        scene = run_infer([scene_in], stage.folder, cfg, overwrite=True, progress=tiles)
        views = scene.info["infer"]["views"]
        return {"views": len(views), "tiles": sum(v["tiles"] for v in views.values()),
                "valid_fraction": {k: v["valid_fraction"] for k, v in views.items()}}
    if stage.name == "fuse-dsm":
        from satpipe.pipelines.fuse_dsm import run_fuse_dsm

        manifest = run_fuse_dsm(scene_in, stage.folder, cfg, progress=tiles)
        grid = manifest["grid"]
        return {"crs": manifest["crs"], "resolution": manifest["resolution"],
                "size": [grid["width"], grid["height"]], "tiles": manifest["tiles"],
                "n_points": manifest["n_points"], "completeness": round(manifest["completeness"], 4),
                "completeness_seen": (None if manifest["completeness_seen"] is None
                                      else round(manifest["completeness_seen"], 4))}
    from satpipe.pipelines.evaluate import EvaluateInputs, run_evaluate

    metrics = run_evaluate(EvaluateInputs(estimates=[upstream["dsm"]], truth=Path(run.truth),
                                          mask=None if run.mask is None else Path(run.mask)), stage.folder, cfg)
    return {"metrics": metrics}


_OUTPUTS = {
    "crop": ["scene.json", "images/<view>.tif"],
    "adjust": ["scene.json", "adjust_report.json"],
    "select-views": ["scene.json", "pairs.json"],
    "infer": ["scene.json", "heights/<view>.tif", "confidence/<view>.tif"],
    "fuse-dsm": ["scene.json", "dsm.tif", "dsm_count.tif", "dsm_std.tif", "dsm_views.tif"],
    "evaluate": ["metrics.json", "report.md", "figures/*.png"],
}


# ------------------------------------------------------------------------------- planning
def _scene_files(folder: Path) -> list[Path]:
    """The files a scene folder's result depends on: scene.json, its images and listed products."""
    from satpipe.io.scene import SCENE_FILE, load_scene

    scene = load_scene(folder)
    files = [folder / SCENE_FILE]
    for v in scene.views:
        if not Path(v.image).exists():
            raise InputError(f"view {v.id!r}: image not found", v.image)
        files.append(Path(v.image))
    for name in sorted(scene.products):
        entry = scene.products[name]
        for rel in (entry.values() if isinstance(entry, dict) else [entry]):
            p = folder / rel
            if p.exists():
                files.append(p)
    return files


def _input_hash(run: RunConfig) -> str:
    if run.images:
        paths = [Path(p) for p in run.images]
        for p in paths:
            if not p.is_file():
                raise InputError("input image not found", p)
        return hash_inputs(paths)
    folder = Path(run.scene)
    if not folder.is_dir():
        raise InputError("scene folder not found", folder)
    return hash_inputs(_scene_files(folder))


def _stage_names(run: RunConfig) -> list[str]:
    names = [s for s in STAGES if s not in run.skip]
    if not run.images:
        names.remove("crop")
    if not run.truth:
        names.remove("evaluate")
    return names


def plan_run(run: RunConfig, outdir: str | os.PathLike | None = None, *,
             force: str | None = None) -> list[PlannedStage]:
    """The stages this run will execute, with their keys and cache state (reads, writes nothing)."""
    run.validate()
    run.check_inputs()
    outdir = Path(outdir if outdir is not None else run.out)
    names = _stage_names(run)
    if force is not None and force not in names:
        raise ConfigError(f"--force {force!r}: not a stage of this run ({', '.join(names)})")
    if run.truth and not Path(run.truth).is_file():
        raise InputError("truth DSM not found", run.truth)
    if run.mask and not Path(run.mask).is_file():
        raise InputError("mask not found", run.mask)
    configs = {name: _stage_config(name, run) for name in names}  # config errors before any hashing
    previous = _input_hash(run)
    plan: list[PlannedStage] = []
    forced = False
    for name in names:
        config = configs[name]
        inputs = [previous]
        if name == "evaluate":
            inputs += [hash_inputs([run.truth]), _file_key(run.mask)]
        key = stage_key(name, _key_config(name, config), inputs)
        folder = outdir / name
        forced = forced or name == force
        cached = not forced and is_complete(folder, key) and all(p.cached for p in plan)
        plan.append(PlannedStage(name=name, folder=folder, key=key, cached=cached, config=config,
                                 outputs=[f"{folder}/{o}" for o in _OUTPUTS[name]]))
        previous = key
    return plan


# -------------------------------------------------------------------------------- running
class _PeakRSS:
    """Samples the resident memory of this process and its children (Dask workers) in a thread."""

    def __enter__(self):
        import psutil

        self._proc = psutil.Process()
        self.peak = self._rss()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._sample, daemon=True)
        self._thread.start()
        return self

    def _rss(self) -> int:
        import psutil

        total = self._proc.memory_info().rss
        for child in self._proc.children(recursive=True):
            with contextlib.suppress(psutil.Error):
                total += child.memory_info().rss
        return total

    def _sample(self) -> None:
        while not self._stop.wait(0.05):
            self.peak = max(self.peak, self._rss())

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, self._rss())

    @property
    def peak_mb(self) -> float:
        return round(self.peak / 2**20, 1)


def _link_or_copy(src: Path, dst: Path) -> None:
    import shutil

    with atomic_path(dst) as tmp:
        tmp.unlink()
        try:
            os.link(src, tmp)
        except OSError:
            shutil.copyfile(src, tmp)


@contextlib.contextmanager
def _locked(outdir: Path) -> Iterator[None]:
    """Hold the run folder's lock: two runs never write the same folder at once."""
    import fcntl

    try:
        outdir.mkdir(parents=True, exist_ok=True)
        fd = os.open(outdir / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as exc:
        raise ResourceError(f"cannot write the run folder ({exc.strerror})", outdir) from None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            raise ResourceError("another satpipe run is using this run folder", outdir) from None
        yield
    finally:
        os.close(fd)


@contextlib.contextmanager
def _run_log(outdir: Path) -> Iterator[None]:
    """Append the satpipe loggers' records (INFO and up, DEBUG when asked) to RUN/run.log."""
    try:
        handler = logging.FileHandler(outdir / LOG_FILE, encoding="utf-8")
    except OSError as exc:
        raise ResourceError(f"cannot write the run log ({exc.strerror})", outdir / LOG_FILE) from None
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger("satpipe")
    level = root.level
    effective = root.getEffectiveLevel()
    handler.setLevel(min(effective, logging.INFO))
    root.addHandler(handler)
    if effective > logging.INFO:
        root.setLevel(logging.INFO)
    try:
        yield
    finally:
        root.removeHandler(handler)
        root.setLevel(level)
        handler.close()


def run_pipeline(run: RunConfig, outdir: str | os.PathLike | None = None, *, force: str | None = None,
                 callbacks: RunCallbacks | None = None) -> RunResult:
    """Execute the plan into `outdir` (default run.out); returns the stages' records and the DSM."""
    from satpipe.pipelines.executor import shared_executor

    wall_start = time.perf_counter()
    callbacks = callbacks or RunCallbacks()
    outdir = Path(outdir if outdir is not None else run.out)
    plan = plan_run(run, outdir, force=force)
    if callbacks.plan:
        callbacks.plan(plan)
    with _locked(outdir), _run_log(outdir):
        for stale in (SUMMARY_FILE, DSM_FILE):  # a finished run's results never outlive a new start
            (outdir / stale).unlink(missing_ok=True)
        for stage in plan:  # every stage to recompute stops looking complete now, not when reached
            if not stage.cached:
                (stage.folder / MANIFEST).unlink(missing_ok=True)
        log.info("satpipe %s run into %s: %s", __version__, outdir,
                 ", ".join(f"{s.name} ({'cached' if s.cached else 'to compute'})" for s in plan))
        resolved = dataclasses.replace(run, out=str(outdir.resolve()),
                                       **{s.name.replace("-", "_"): to_dict(s.config) for s in plan})
        save_config(resolved, outdir / CONFIG_FILE)
        distributed = run.scheduler != "serial" and any(
            not s.cached and s.name in ("infer", "fuse-dsm") for s in plan)
        with (shared_executor(run.scheduler) if distributed else contextlib.nullcontext()):
            records, upstream = _execute(plan, run, callbacks)
        dsm = upstream.get("dsm")
        if dsm is not None:
            _link_or_copy(dsm, outdir / DSM_FILE)
        metrics = next((r.figures.get("metrics") for r in records if r.stage == "evaluate"), None)
        wall = round(time.perf_counter() - wall_start, 3)
        summary = {
            "satpipe_version": __version__,
            "scheduler": run.scheduler,
            "config": CONFIG_FILE,
            "stages": [dataclasses.asdict(r) for r in records],
            "cache": {"hits": sum(r.cached for r in records), "computed": sum(not r.cached for r in records)},
            "all_cached": all(r.cached for r in records),
            "dsm": DSM_FILE if dsm is not None else None,
            "compute_seconds": round(sum(r.seconds for r in records if not r.cached), 3),
            "wall_seconds": wall,
        }
        write_json(outdir / SUMMARY_FILE, summary)
        log.info("run finished in %.1f s (%d stage(s) cached)", wall, summary["cache"]["hits"])
    return RunResult(folder=outdir, stages=records, dsm=(outdir / DSM_FILE) if dsm else None,
                     metrics=metrics, wall_seconds=wall)


def _execute(plan: list[PlannedStage], run: RunConfig,
             callbacks: RunCallbacks) -> tuple[list[StageRecord], dict[str, Path]]:
    """Run or reuse each planned stage in order; returns the records and the last products."""
    records: list[StageRecord] = []
    upstream: dict[str, Path] = {}
    if run.scene:
        upstream["scene"] = Path(run.scene)
    for stage in plan:
        record = read_manifest(stage.folder) if stage.cached else None
        if record is not None:
            record.cached = True
            log.info("stage %s: cached (%s)", stage.name, stage.folder)
            if callbacks.stage:
                callbacks.stage(stage, "cached")
        else:
            if callbacks.stage:
                callbacks.stage(stage, "start")
            log.info("stage %s: running into %s", stage.name, stage.folder)
            invalidate(stage.folder)
            tiles = None
            if callbacks.tiles:
                tiles = lambda done, total, stage=stage: callbacks.tiles(stage, done, total)  # noqa: E731
            start = time.perf_counter()
            with _PeakRSS() as rss:
                figures = _run_stage(stage, upstream, run, tiles)
            release_freed_memory()  # what the stage freed goes back before the next one starts
            record = StageRecord(stage=stage.name, key=stage.key, seconds=round(time.perf_counter() - start, 3),
                                 peak_rss_mb=rss.peak_mb, figures=figures)
            mark_complete(stage.folder, record)
            log.info("stage %s: done in %.1f s", stage.name, record.seconds)
            if callbacks.stage:
                callbacks.stage(stage, "done")
        records.append(record)
        if stage.name in ("crop", "adjust", "infer"):
            upstream["scene"] = stage.folder
        elif stage.name == "select-views":
            upstream["pairs"] = stage.folder / "pairs.json"
        elif stage.name == "fuse-dsm":
            upstream["scene"] = stage.folder
            upstream["dsm"] = stage.folder / "dsm.tif"
    return records, upstream
