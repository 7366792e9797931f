"""The `satpipe` command line: parse options, call one library function, print.

No logic lives here. Library errors (SatpipeError) become one line on stderr and exit
code 1 (data) or 2 (usage/config); `--debug` shows the traceback.
"""

from __future__ import annotations

import logging
import sys

import click

from satpipe import __version__
from satpipe.errors import SatpipeError


class _Context:
    debug = False
    finished = False  # main() has returned or raised: a Ctrl-C from then on has nothing to interrupt


def _not_implemented(name: str):
    click.echo(f"satpipe {name}: not implemented yet", err=True)
    sys.exit(2)


@click.group(context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.version_option(__version__, prog_name="satpipe")
@click.option("--debug", is_flag=True, help="Show full tracebacks on errors.")
@click.option("-v", "--verbose", count=True, help="More log output (-vv for debug).")
@click.option("-q", "--quiet", is_flag=True, help="Only errors.")
def cli(debug: bool, verbose: int, quiet: bool) -> None:
    """satpipe: multi-view satellite images with RPC cameras to a georeferenced DSM."""
    from satpipe.mvs.allocator import share_one_heap

    share_one_heap()  # before any thread allocates: inference's workers reuse each other's memory
    _Context.debug = debug
    level = logging.ERROR if quiet else (logging.WARNING, logging.INFO, logging.DEBUG)[min(verbose, 2)]
    stderr = logging.StreamHandler(sys.stderr)
    stderr.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
    stderr.setLevel(level)  # a stage may lower its logger's level for its own log file (satpipe run)
    logging.basicConfig(level=level, handlers=[stderr])


@cli.command("crop")
@click.argument("images", nargs=-1, required=True, type=click.Path(dir_okay=False))
@click.option("--out", "outdir", required=True, type=click.Path(file_okay=False), help="Output scene folder.")
@click.option("--bbox", nargs=4, type=float, default=None, metavar="MINLON MINLAT MAXLON MAXLAT",
              help="AOI as a lon/lat box (degrees).")
@click.option("--geojson", type=click.Path(dir_okay=False), default=None, help="AOI as a GeoJSON polygon file.")
@click.option("--window", nargs=4, type=int, default=None, metavar="X Y W H",
              help="AOI as a pixel window of the first image.")
@click.option("--height-range", nargs=2, type=float, default=None, metavar="MIN MAX",
              help="Scene heights in ellipsoidal metres (default: from --dem, else where the views' "
                   "matches meet inside the RPCs' range).")
@click.option("--dem", type=click.Path(dir_okay=False), default=None,
              help="GeoTIFF DEM (ellipsoidal heights) giving the height range over the AOI.")
@click.option("--dem-margin", type=float, default=None, help="Metres added around the DEM's range (default 50).")
@click.option("--margin", type=int, default=None, help="Pixels added around each view's window (default 16).")
@click.option("--skip-missing", is_flag=True, default=None, help="Drop views that do not see the AOI.")
@click.option("--overwrite", is_flag=True, default=None, help="Replace an existing result.")
@click.option("--tile", type=int, default=None, help="Cut the AOI into tiles of SIZE first-image pixels.")
@click.option("--overlap", type=int, default=None, help="Pixels shared by neighbouring tiles (default 0).")
@click.option("--config", "config_file", type=click.Path(dir_okay=False), default=None,
              help="TOML file with crop options (command-line flags win).")
def crop_cmd(images, outdir, bbox, geojson, window, height_range, dem, dem_margin, margin, skip_missing,
             overwrite, tile, overlap, config_file) -> None:
    """Crop views to an area of interest (default: the ground two views see), updating their RPCs exactly."""
    from satpipe.config import load_config
    from satpipe.pipelines.crop import CropConfig, run_crop

    overrides = dict(bbox=bbox, geojson=geojson, window=window, height_range=height_range, dem=dem,
                     dem_margin=dem_margin, margin=margin, skip_missing=skip_missing or None,
                     overwrite=overwrite or None, tile=tile, overlap=overlap)
    config = load_config(CropConfig, config_file, overrides)
    result = run_crop(list(images), outdir, config)
    scenes = result if isinstance(result, list) else [result]
    n_views = sorted({len(s.views) for s in scenes})
    click.echo(f"satpipe crop: {len(scenes)} scene(s) of {'/'.join(map(str, n_views))} view(s) in {outdir}")


@cli.command("adjust")
@click.argument("scene", type=click.Path(exists=True))
@click.option("--out", "outdir", required=True, type=click.Path(file_okay=False), help="Output scene folder.")
@click.option("--model", type=click.Choice(["translation", "affine"]), default=None,
              help="Per-view image correction (default translation).")
@click.option("--reference", default=None, help="View id held fixed (default: the most nadir view).")
@click.option("--mean-gauge", is_flag=True, default=None,
              help="Hold no view fixed: the smallest corrections over all views.")
@click.option("--min-tie-points", type=int, default=None, help="Tie points each view needs (default 30).")
@click.option("--keep-unmatched", is_flag=True, default=None,
              help="Leave views without enough tie points unadjusted instead of failing.")
@click.option("--overwrite", is_flag=True, default=None, help="Replace an existing result.")
@click.option("--config", "config_file", type=click.Path(dir_okay=False), default=None,
              help="TOML file with adjust options (command-line flags win).")
def adjust_cmd(scene, outdir, model, reference, mean_gauge, min_tie_points, keep_unmatched, overwrite,
               config_file) -> None:
    """Bundle-adjust the RPCs of a scene's views (tie points + least squares)."""
    import json
    from pathlib import Path

    from satpipe.config import load_config
    from satpipe.pipelines.adjust import REPORT_FILE, AdjustConfig, run_adjust

    overrides = dict(model=model, reference=reference, gauge="mean" if mean_gauge else None,
                     min_tie_points=min_tie_points, keep_unmatched=keep_unmatched or None,
                     overwrite=overwrite or None)
    config = load_config(AdjustConfig, config_file, overrides)
    run_adjust(scene, outdir, config)
    report = json.loads((Path(outdir) / REPORT_FILE).read_text(encoding="utf-8"))

    def px(stats):
        return "-" if stats["median"] is None else f"{stats['median']:.3f} / {stats['p90']:.3f}"

    head = f"{'view':<16} {'role':<10} {'ties':>6} {'before med/p90 px':>19} {'after med/p90 px':>19} " \
           f"{'dcol':>8} {'drow':>8}"
    click.echo(head)
    for vid, v in report["views"].items():
        role = "reference" if v["reference"] else ("adjusted" if v["adjusted"] else "unchanged")
        c = v["correction"]
        click.echo(f"{vid:<16} {role:<10} {v['tie_points']:>6} {px(v['residual_before']):>19} "
                   f"{px(v['residual_after']):>19} {c['col']:>8.3f} {c['row']:>8.3f}")
    click.echo(f"satpipe adjust: {report['tie_points']} tie points, median residual "
               f"{report['residual_before']['median']} -> {report['residual_after']['median']} px; "
               f"scene in {outdir}")


@cli.command("select-views")
@click.argument("scene", type=click.Path(exists=True))
@click.option("--out", "outdir", required=True, type=click.Path(file_okay=False), help="Output folder.")
@click.option("--n-views", type=int, default=None, help="Views per group: a reference and K-1 sources (default 3).")
@click.option("--reference", default=None, help="Only this reference view (default: every view in turn).")
@click.option("--min-angle", type=float, default=None, help="Preferred convergence band, low end (degrees, default 10).")
@click.option("--max-angle", type=float, default=None, help="Preferred convergence band, high end (degrees, default 30).")
@click.option("--overwrite", is_flag=True, default=None, help="Replace an existing result.")
@click.option("--config", "config_file", type=click.Path(dir_okay=False), default=None,
              help="TOML file with select-views options (command-line flags win).")
def select_views_cmd(scene, outdir, n_views, reference, min_angle, max_angle, overwrite, config_file) -> None:
    """Choose the source views for each reference view (pairs.json)."""
    from pathlib import Path

    from satpipe.config import load_config
    from satpipe.io.pairs import load_pairs
    from satpipe.pipelines.select_views import PAIRS_FILE, SelectViewsConfig, run_select_views

    overrides = dict(n_views=n_views, reference=reference, min_angle=min_angle, max_angle=max_angle,
                     overwrite=overwrite or None)
    config = load_config(SelectViewsConfig, config_file, overrides)
    out = run_select_views(scene, outdir, config)
    pairs = load_pairs(Path(outdir) / PAIRS_FILE, out.view_ids)
    for p in pairs:
        sources = ", ".join(f"{s.id} ({s.score:.3f}, {s.details['convergence_deg']:.1f} deg)" for s in p.sources)
        click.echo(f"{p.reference}: {sources}")
    click.echo(f"satpipe select-views: sources for {len(pairs)} reference view(s) in {outdir}")


@cli.command("infer")
@click.argument("scene", type=click.Path(file_okay=False))
@click.option("--out", "outdir", required=True, type=click.Path(file_okay=False), help="Output folder.")
@click.option("--pairs", type=click.Path(dir_okay=False), default=None,
              help="pairs.json from select-views (default: every view against all others).")
@click.option("--weights", type=click.Path(dir_okay=False), default=None,
              help="Weights file (default: the weights shipped with satpipe).")
@click.option("--tile", type=int, default=None, help="Tile size in reference pixels (default 512).")
@click.option("--overlap", type=int, default=None, help="Pixels shared by neighbouring tiles (default 64).")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default=None, help="Where to run.")
@click.option("--slope-maps", is_flag=True, default=None, help="Also write slope and slope-direction maps.")
@click.option("--upsample", type=click.IntRange(1, 4), default=None, metavar="N",
              help="Also infer at N times the resolution and average the two (default 1: off; 2: sharper "
                   "relief and edges, about twice the time).")
@click.option("--refine/--no-refine", default=None,
              help="Sharpen each height map where its image shows the edge (the height refiner).")
@click.option("--overwrite", is_flag=True, help="Replace an existing result.")
@click.option("--config", "config_file", type=click.Path(dir_okay=False), default=None,
              help="TOML file with infer options (command-line flags win).")
def infer_cmd(scene, outdir, pairs, weights, tile, overlap, device, slope_maps, upsample, refine, overwrite,
              config_file) -> None:
    """Infer per-view height maps with TS-SatMVSNet, tile by tile."""
    from satpipe.config import load_config
    from satpipe.pipelines.infer import InferConfig, run_infer

    config = load_config(InferConfig, config_file, {"pairs": pairs, "weights": weights, "tile": tile,
                                                    "overlap": overlap, "device": device,
                                                    "slope_maps": slope_maps, "upsample": upsample,
                                                    "refine": refine})
    result = run_infer([scene], outdir, config, overwrite=overwrite)
    views = result.info["infer"]["views"]
    shares = ", ".join(f"{k}: {100 * v['valid_fraction']:.0f}% valid" for k, v in views.items())
    click.echo(f"satpipe infer: {len(views)} height map(s) in {outdir}/heights ({shares})")


@cli.command("fuse-dsm")
@click.argument("scene", type=click.Path(file_okay=False))
@click.option("--out", "outdir", required=True, type=click.Path(file_okay=False), help="Output folder.")
@click.option("--heights", "heights_dir", type=click.Path(file_okay=False), default=None,
              help="Folder of <view_id>.tif height maps (default: the scene's products).")
@click.option("--resolution", type=float, default=None, help="DSM cell size in metres (default: about the GSD).")
@click.option("--crs", default=None, metavar="EPSG|auto", help="DSM CRS (default auto: UTM zone or UPS).")
@click.option("--aggregate", type=click.Choice(["median", "mean", "max", "gaussian"]), default=None,
              help="Height of a cell from its points (default median).")
@click.option("--fill-holes", type=int, default=None, metavar="PX",
              help="Fill holes spanning at most PX cells (default 0: none).")
@click.option("--points", type=click.Choice(["las", "laz", "ply"]), default=None, help="Also write the point cloud.")
@click.option("--min-views", type=int, default=None,
              help="Other views a pixel must agree with (default 1; 0 with a single view).")
@click.option("--min-view-share", type=float, default=None, metavar="F",
              help="Share of the other views holding a height where a pixel projects that must agree with "
                   "it (default 0.6: both of two, two of three; 0: --min-views alone).")
@click.option("--scheduler", default=None, help="serial (default), local[:N] or tcp://HOST:PORT.")
@click.option("--overwrite", is_flag=True, default=None, help="Replace an existing result.")
@click.option("--config", "config_file", type=click.Path(dir_okay=False), default=None,
              help="TOML file with fuse-dsm options (command-line flags win).")
def fuse_dsm_cmd(scene, outdir, heights_dir, resolution, crs, aggregate, fill_holes, points, min_views,
                 min_view_share, scheduler, overwrite, config_file) -> None:
    """Fuse per-view height maps into a GeoTIFF DSM and a point cloud."""
    from satpipe.config import load_config
    from satpipe.pipelines.fuse_dsm import FuseDsmConfig, run_fuse_dsm

    overrides = dict(heights_dir=heights_dir, resolution=resolution, crs=crs, aggregate=aggregate,
                     fill_holes=fill_holes, points=points, min_views=min_views, min_view_share=min_view_share,
                     scheduler=scheduler, overwrite=overwrite or None)
    config = load_config(FuseDsmConfig, config_file, overrides)
    manifest = run_fuse_dsm(scene, outdir, config)
    grid, stats = manifest["grid"], manifest["stats"]
    click.echo(f"satpipe fuse-dsm: {grid['width']}x{grid['height']} DSM at {manifest['resolution']:g} m in "
               f"{manifest['crs']}, {stats['kept_points']} of {stats['valid_pixels']} points kept, in {outdir}")


@cli.command("evaluate")
@click.argument("dsms", nargs=-1, required=True, type=click.Path())
@click.option("--gt", "truth", type=click.Path(), default=None,
              help="Reference DSM; then every argument is a DSM to evaluate (else: DSM GT).")
@click.option("--out", "outdir", required=True, type=click.Path(), help="Output folder.")
@click.option("--align", is_flag=True, default=None, help="Register each DSM horizontally (and in Z) first.")
@click.option("--max-shift", type=float, default=None, help="Registration search half-width in grid cells (default 10).")
@click.option("--mask", type=click.Path(dir_okay=False), default=None,
              help="Raster: evaluate only where it is non-zero.")
@click.option("--mask-min", type=float, default=None,
              help="With --mask: evaluate where the mask is >= this value (e.g. 2 with dsm_views.tif).")
@click.option("--thresholds", default=None, metavar="T1,T2,...", help="Error thresholds in metres (default 1,2.5,7.5).")
@click.option("--grid", type=click.Choice(["truth", "estimate"]), default=None,
              help="Compare on the truth's grid (truth, default) or on each estimate's grid.")
@click.option("--names", default=None, metavar="A,B,...", help="Names of the DSMs in the table.")
@click.option("--overwrite", is_flag=True, default=None, help="Replace an existing result.")
@click.option("--config", "config_file", type=click.Path(dir_okay=False), default=None,
              help="TOML file with evaluate options (command-line flags win).")
def evaluate_cmd(dsms, truth, outdir, align, max_shift, mask, mask_min, thresholds, grid, names, overwrite,
                 config_file) -> None:
    """Compare DSMs with a reference DSM: MAE, RMSE, thresholds, completeness."""
    from satpipe.config import load_config
    from satpipe.errors import ConfigError
    from satpipe.pipelines.evaluate import EvaluateConfig, EvaluateInputs, run_evaluate

    if mask_min is not None and mask is None:
        raise ConfigError("--mask-min needs --mask")
    if truth is None:
        if len(dsms) != 2:
            raise ConfigError("give DSM GT, or several DSMs with --gt GT")
        dsms, truth = dsms[:1], dsms[1]
    try:
        levels = None if thresholds is None else [float(t) for t in thresholds.split(",") if t.strip()]
    except ValueError:
        raise ConfigError(f"--thresholds must be numbers separated by commas, got {thresholds!r}") from None
    overrides = dict(thresholds=levels, grid=grid, align=align, max_shift=max_shift, mask_min=mask_min,
                     overwrite=overwrite)
    config = load_config(EvaluateConfig, config_file, overrides)
    inputs = EvaluateInputs(estimates=list(dsms), truth=truth, mask=mask,
                            names=None if names is None else names.split(","))
    result = run_evaluate(inputs, outdir, config)
    click.echo(result["table"], nl=False)
    click.echo(f"satpipe evaluate: {len(result['rows'])} DSM(s) against {truth}; report in {outdir}")


class _RunProgress:
    """Progress bars of `satpipe run`/`demo` on stderr: stages, and each stage's tiles.

    Shown only on a terminal and without -q; log lines are routed above the bars meanwhile.
    """

    def __init__(self, enabled: bool):
        self.enabled = enabled
        self._progress = None
        self._overall = None
        self._current = None
        self._streams: list = []

    def __enter__(self):
        if not self.enabled:
            return self
        from rich.console import Console
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        self._progress = Progress(TextColumn("{task.description:<22}"), BarColumn(), MofNCompleteColumn(),
                                  TimeElapsedColumn(), console=Console(stderr=True), redirect_stderr=True)
        self._progress.start()
        for handler in logging.getLogger().handlers:  # log records through rich's stderr proxy
            if isinstance(handler, logging.StreamHandler) and handler.stream is sys.__stderr__:
                self._streams.append(handler)
                handler.setStream(sys.stderr)
        return self

    def __exit__(self, *exc) -> None:
        if self._progress is not None:
            for handler in self._streams:
                handler.setStream(sys.__stderr__)
            self._progress.stop()

    def callbacks(self):
        from satpipe.pipelines.run import RunCallbacks

        return RunCallbacks(plan=self._plan, stage=self._stage, tiles=self._tiles)

    def _plan(self, plan) -> None:
        if self._progress is not None:
            self._overall = self._progress.add_task("stages", total=len(plan))

    def _stage(self, stage, event) -> None:
        if self._progress is None:
            return
        if event == "cached":
            self._progress.console.print(f"{stage.name}: cached")
            self._progress.advance(self._overall)
        elif event == "start":
            self._current = self._progress.add_task(f"  {stage.name}", total=None)
        elif event == "done":
            task = self._progress.tasks[self._current]
            self._progress.update(self._current, total=task.total or 1, completed=task.total or 1)
            self._progress.advance(self._overall)

    def _tiles(self, stage, done: int, total: int) -> None:
        if self._progress is not None and self._current is not None:
            unit = "tiles" if stage.name != "infer" else "infer tiles"
            self._progress.update(self._current, description=f"  {stage.name} ({unit})", total=total, completed=done)


def _set_verbosity(verbose: int, quiet: bool) -> bool:
    """-v/-q given after the command: the same meaning as before it. Whether either -q was given."""
    quiet_before = bool(click.get_current_context().find_root().params.get("quiet"))
    if not verbose and not quiet:
        return quiet_before
    level = logging.ERROR if quiet else (logging.WARNING, logging.INFO, logging.DEBUG)[min(verbose, 2)]
    root = logging.getLogger()
    root.setLevel(level)
    for handler in root.handlers:
        handler.setLevel(level)
    return quiet or quiet_before


def _show_progress(quiet: bool) -> bool:
    return not quiet and sys.stderr.isatty() and logging.getLogger().getEffectiveLevel() < logging.ERROR


def _print_run(result, quiet: bool = False) -> None:
    if not quiet:
        click.echo(f"{'stage':<14}{'seconds':>9}{'peak RSS MB':>13}  cache")
        for r in result.stages:
            click.echo(f"{r.stage:<14}{r.seconds:>9.1f}{r.peak_rss_mb:>13.0f}  {'hit' if r.cached else 'computed'}")
        click.echo(f"wall time {result.wall_seconds:.1f} s")
        if result.metrics:
            click.echo(result.metrics.get("table", ""), nl=False)
    if result.dsm:
        click.echo(f"DSM: {result.dsm}")
    if not quiet:
        click.echo(f"summary: {result.folder / 'summary.json'}; log: {result.folder / 'run.log'}")


_STAGE_NAMES = ["crop", "adjust", "select-views", "infer", "fuse-dsm", "evaluate"]


@cli.command("run")
@click.argument("inputs", nargs=-1, type=click.Path(dir_okay=False))
@click.option("--out", "out", type=click.Path(file_okay=False),
              help="Run folder (default: the config's out, else runs/<config name>).")
@click.option("--scene", type=click.Path(file_okay=False), help="Start from an existing scene folder (no crop).")
@click.option("--bbox", nargs=4, type=float, help="Crop AOI: MINLON MINLAT MAXLON MAXLAT.")
@click.option("--window", nargs=4, type=int, help="Crop AOI: X Y W H in the first image's pixels.")
@click.option("--geojson", type=click.Path(dir_okay=False), help="Crop AOI: a GeoJSON polygon file.")
@click.option("--height-range", nargs=2, type=float, help="Crop height range MIN MAX (metres).")
@click.option("--dem", type=click.Path(dir_okay=False),
              help="Crop height range from this DEM (GeoTIFF, ellipsoidal heights) over the AOI.")
@click.option("--truth", type=click.Path(dir_okay=False), help="Truth DSM: evaluate the result against it.")
@click.option("--mask", type=click.Path(dir_okay=False), help="Evaluate only where this raster is non-zero.")
@click.option("--weights", type=click.Path(dir_okay=False), help="Network weights (default: the shipped ones).")
@click.option("--skip", multiple=True, type=click.Choice(["adjust", "select-views"]), help="Leave a stage out.")
@click.option("--scheduler", help="Where inference views and fusion tiles run: serial, local[:N] or tcp://HOST:PORT.")
@click.option("--force", "force", type=click.Choice(_STAGE_NAMES), help="Recompute from this stage on.")
@click.option("--dry-run", is_flag=True, help="Print the plan (stages, cache hits, outputs) and stop.")
@click.option("-v", "--verbose", count=True, help="More log output on stderr (-vv for debug).")
@click.option("-q", "--quiet", is_flag=True, help="No progress bars or tables: errors and the DSM path only.")
def run_cmd(inputs, out, scene, bbox, window, geojson, height_range, dem, truth, mask, weights, skip, scheduler,
            force, dry_run, verbose, quiet) -> None:
    """Run the whole pipeline (crop to evaluate) with on-disk caching.

    INPUTS is a CONFIG.toml (paths in it relative to its folder), and/or the images to crop
    (to --bbox, --window or --geojson; without one, to the ground two views see). Relative
    paths on the command line are relative to the working directory.
    """
    from satpipe.pipelines.run import load_run_config, plan_run, run_pipeline

    quiet = _set_verbosity(verbose, quiet)
    inputs = list(inputs)
    config_file = inputs.pop(0) if inputs and inputs[0].endswith(".toml") else None
    config = load_run_config(config_file, {"scene": scene, "truth": truth, "mask": mask, "scheduler": scheduler,
                                           "out": out, "images": inputs, "skip": list(skip)},
                             {"bbox": bbox, "window": window, "geojson": geojson, "height_range": height_range,
                              "dem": dem})
    if weights:
        from pathlib import Path

        config.infer = {**config.infer, "weights": str(Path(weights).resolve())}
    if dry_run:
        plan = plan_run(config, force=force)
        click.echo(f"plan for {config.out} (scheduler {config.scheduler}):")
        for stage in plan:
            click.echo(f"  {stage.name:<14}{'cached' if stage.cached else 'to compute':<12}key {stage.key[:12]}")
            for output in stage.outputs:
                click.echo(f"      {output}")
        computed = sum(not s.cached for s in plan)
        click.echo(f"{len(plan) - computed} stage(s) cached, {computed} to compute; then {config.out}/dsm.tif "
                   "and summary.json")
        return
    with _RunProgress(_show_progress(quiet)) as progress:
        result = run_pipeline(config, force=force, callbacks=progress.callbacks())
    _print_run(result, quiet)


@cli.command("train")
@click.argument("config_file", required=False, type=click.Path(dir_okay=False))
@click.option("--out", "outdir", type=click.Path(file_okay=False), default=None,
              help="Run folder (default runs/<config name>).")
@click.option("--resume", is_flag=True, help="Continue the run in --out from its last checkpoint.")
@click.option("--iterations", type=int, default=None, help="Total iterations (overrides the config).")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default=None, help="Where to train.")
@click.option("--overwrite", is_flag=True, help="Replace an existing run in --out.")
def train_cmd(config_file, outdir, resume, iterations, device, overwrite) -> None:
    """Train TS-SatMVSNet on synthetic or WHU-TLC data (CONFIG_FILE: TOML, see docs/model.md)."""
    from pathlib import Path

    from satpipe.pipelines.train import load_train_config, run_train

    if config_file is None and not resume:
        raise click.UsageError("give a CONFIG_FILE (or --resume with --out)")
    if outdir is None:
        if config_file is None:
            raise click.UsageError("--resume needs --out RUNDIR")
        outdir = str(Path("runs") / Path(config_file).stem)
    overrides = {"iterations": iterations, "device": device}
    config = load_train_config(config_file, overrides) if config_file else None
    if resume and config is None and (iterations is not None or device is not None):
        config = load_train_config(Path(outdir) / "config.toml", overrides)
    summary = run_train(None, outdir, config, resume=resume, overwrite=overwrite)
    best = summary["best_val_mae"]
    click.echo(f"satpipe train: {summary['iterations']} iterations in {summary['wall_s']:.0f} s, "
               f"best validation MAE {'n/a' if best is None else f'{best:.3f} m'}; weights in {outdir}/weights.pt")


@cli.command("train-refiner")
@click.argument("config_file", required=False, type=click.Path(dir_okay=False))
@click.option("--out", "outdir", type=click.Path(file_okay=False), required=True, help="Run folder.")
@click.option("--resume", is_flag=True, help="Continue the run in --out from its last checkpoint.")
@click.option("--iterations", type=int, default=None, help="Total iterations (overrides the config).")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default=None, help="Where to train.")
@click.option("--overwrite", is_flag=True, help="Replace an existing run in --out.")
def train_refiner_cmd(config_file, outdir, resume, iterations, device, overwrite) -> None:
    """Train the height refiner on infer outputs of synthetic scenes (CONFIG_FILE: TOML, see docs/model.md)."""
    from pathlib import Path

    from satpipe.pipelines.train_refiner import load_refiner_train_config, run_train_refiner

    if config_file is None and not resume:
        raise click.UsageError("give a CONFIG_FILE (or --resume with --out)")
    overrides = {"iterations": iterations, "device": device}
    source = config_file or (Path(outdir) / "config.toml" if iterations is not None or device is not None else None)
    config = load_refiner_train_config(source, overrides) if source else None
    summary = run_train_refiner(outdir, config, resume=resume, overwrite=overwrite)
    val = summary.get("validation")
    figures = (f"; validation MAE {val['mae_before']:.3f} -> {val['mae_after']:.3f} m" if val else "")
    click.echo(f"satpipe train-refiner: {summary['iterations']} iterations in {summary['wall_s']:.0f} s{figures}; "
               f"weights in {outdir}/weights.pt")


@cli.group("synth", invoke_without_command=True)
@click.option("--preset", default=None, help="Terrain: hills, mountains, plateau, valley, plains, urban (default hills).")
@click.option("--seed", type=int, default=None, help="Random seed (same seed, same bytes; default 0).")
@click.option("--size", type=int, default=None, help="Image width and height in pixels (default 1024).")
@click.option("--views", type=int, default=None, help="Number of views (default 3).")
@click.option("--gsd", type=float, default=None, help="Metres per pixel at the scene centre (default 2.1).")
@click.option("--camera", type=click.Choice(["trilinear", "agile"]), default=None,
              help="ZY-3-like along-track triplet, or agile multi-date views (default trilinear).")
@click.option("--lon", type=float, default=None, help="Scene centre longitude (default: a place drawn for the preset).")
@click.option("--lat", type=float, default=None, help="Scene centre latitude.")
@click.option("--pointing-error", type=float, default=None,
              help="Std (pixels) of a per-view translation injected into the written RPCs.")
@click.option("--albedo-image", type=click.Path(dir_okay=False, exists=True), default=None,
              help="A real image whose texture becomes the albedo.")
@click.option("--out", "outdir", type=click.Path(file_okay=False), default=None, help="Output scene folder.")
@click.option("--overwrite", is_flag=True, help="Replace an existing scene.")
@click.option("--config", "config_file", type=click.Path(dir_okay=False), default=None,
              help="TOML file with scene options (command-line flags win).")
@click.pass_context
def synth_cmd(ctx, preset, seed, size, views, gsd, camera, lon, lat, pointing_error, albedo_image, outdir,
              overwrite, config_file) -> None:
    """Make a synthetic scene with exact ground truth (or a training set: `synth dataset`)."""
    if ctx.invoked_subcommand is not None:
        return
    if outdir is None:
        raise click.UsageError("give --out DIR (or use `satpipe synth dataset`)")
    from satpipe.config import load_config
    from satpipe.pipelines.synth import run_synth
    from satpipe.synth.scene import SceneConfig

    overrides = dict(preset=preset, seed=seed, size=size, views=views, gsd=gsd, camera=camera, lon=lon, lat=lat,
                     pointing_error_px=pointing_error, albedo_image=albedo_image)
    config = load_config(SceneConfig, config_file, overrides)
    scene = run_synth(None, outdir, config, overwrite=overwrite)
    fit = scene.info.get("rpc_fit_max_px", float("nan"))
    click.echo(f"satpipe synth: {len(scene.views)} views of {config.size} px ({config.preset}, {config.gsd} m) "
               f"in {outdir}; heights {scene.height_range[0]:.0f}-{scene.height_range[1]:.0f} m, "
               f"RPC fit {fit:.1e} px")


@synth_cmd.command("dataset")
@click.option("--n", "n", type=int, default=None, help="Patches over all splits (default 1000).")
@click.option("--patch", type=int, default=None, help="Patch side in pixels (default 256).")
@click.option("--views", type=int, default=None, help="Views per patch (default 3).")
@click.option("--gsd", type=float, default=None,
              help="One GSD for all scenes (default: 2.0-2.5 m tri-linear and 0.5-0.7 m agile).")
@click.option("--seed", type=int, default=None, help="Random seed (default 0).")
@click.option("--scene-size", type=int, default=None, help="Rendered scene side in pixels (default 4 patches).")
@click.option("--bit-depth", type=click.Choice(["8", "16"]), default=None, help="PNG bit depth (default 8).")
@click.option("--workers", type=int, default=None, help="Processes rendering scenes (default 1).")
@click.option("--out", "outdir", required=True, type=click.Path(file_okay=False), help="Output dataset folder.")
@click.option("--overwrite", is_flag=True, help="Replace an existing dataset.")
@click.option("--config", "config_file", type=click.Path(dir_okay=False), default=None,
              help="TOML file with dataset options (command-line flags win).")
def synth_dataset_cmd(n, patch, views, gsd, seed, scene_size, bit_depth, workers, outdir, overwrite,
                      config_file) -> None:
    """Write a train/val/test set of multi-view patches in the WHU-TLC layout."""
    from satpipe.config import load_config
    from satpipe.pipelines.synth import run_synth_dataset
    from satpipe.synth.dataset import DatasetConfig

    overrides = dict(n=n, patch=patch, views=views, gsd=gsd, seed=seed, scene_size=scene_size,
                     bit_depth=None if bit_depth is None else int(bit_depth), workers=workers)
    config = load_config(DatasetConfig, config_file, overrides)
    manifest = run_synth_dataset(None, outdir, config, overwrite=overwrite)
    counts = ", ".join(f"{k} {v['count']}" for k, v in manifest["splits"].items())
    click.echo(f"satpipe synth dataset: {counts} patches of {config.patch} px x {config.views} views in {outdir}")


@cli.command("demo")
@click.option("--out", "out", default="runs/demo", show_default=True, type=click.Path(file_okay=False),
              help="Folder for the demo scene and run.")
@click.option("--real", is_flag=True, help="Use the Pléiades triplet instead of a synthetic scene.")
@click.option("--data", type=click.Path(file_okay=False),
              help="Folder holding the Pléiades data (with --real; default ../shared/data/pleiades_s2p).")
@click.option("--scheduler", default="serial", show_default=True, help="serial, local[:N] or tcp://HOST:PORT.")
@click.option("--weights", type=click.Path(dir_okay=False), help="Network weights (default: the shipped ones).")
@click.option("--size", type=int, default=None, help="Synthetic scene side in pixels (default 384).")
@click.option("-v", "--verbose", count=True, help="More log output on stderr (-vv for debug).")
@click.option("-q", "--quiet", is_flag=True, help="No progress bars or tables: errors and the DSM path only.")
def demo_cmd(out, real, data, scheduler, weights, size, verbose, quiet) -> None:
    """Run the whole pipeline on a bundled synthetic scene and show the metrics."""
    import dataclasses

    from satpipe.pipelines.demo import DemoConfig, run_demo

    quiet = _set_verbosity(verbose, quiet)
    config = DemoConfig(scheduler=scheduler, weights=weights)
    if size is not None:
        config = dataclasses.replace(config, size=size)
    with _RunProgress(_show_progress(quiet)) as progress:
        result = run_demo(out, config, real=real, real_data=data, callbacks=progress.callbacks())
    _print_run(result, quiet)
    if result.metrics and not quiet:
        evaluate = result.folder / "evaluate"
        click.echo(f"report: {evaluate / 'report.md'}; figures (PNG): {evaluate / 'figures'}")
        if real:
            click.echo("The reference DSM is S2P's own result on these images, not ground truth: the figures "
                       "measure agreement with S2P.")
        else:
            click.echo("The truth is the synthetic scene's exact DSM.")


@cli.group("rpc")
def rpc_group() -> None:
    """Inspect and convert RPC camera files."""


@rpc_group.command("info")
@click.argument("file", type=click.Path(exists=True, dir_okay=False))
@click.option("--height", type=float, default=None,
              help="Height (m, ellipsoidal) of the footprint and angles (default: the RPC's mean height).")
@click.option("--json", "as_json", is_flag=True, help="Print the description as JSON.")
def rpc_info_cmd(file, height, as_json) -> None:
    """Print an RPC's offsets, footprint and angles."""
    import json

    from satpipe.pipelines.rpc_tools import format_rpc_info, rpc_info

    info = rpc_info(file, height=height)
    click.echo(json.dumps(info, indent=2) if as_json else format_rpc_info(info))


@rpc_group.command("convert")
@click.argument("src", type=click.Path(exists=True, dir_okay=False))
@click.argument("dst", type=click.Path(dir_okay=False))
@click.option("--format", "fmt", type=click.Choice(["tif-tags", "rpc90", "rpc170", "json", "rpb"]),
              default=None, help="Output format (default: from DST's name: .tif, .rpc, .json, .RPB).")
@click.option("--image", type=click.Path(exists=True, dir_okay=False), default=None,
              help="Image whose pixels a tif-tags output carries (default: SRC when it is an image).")
@click.option("--overwrite", is_flag=True, help="Replace DST if it exists.")
def rpc_convert_cmd(src, dst, fmt, image, overwrite) -> None:
    """Convert an RPC file to another format (GeoTIFF tags, .rpc 90/170, JSON, .RPB)."""
    from satpipe.pipelines.rpc_tools import rpc_convert

    summary = rpc_convert(src, dst, fmt=fmt, image=image, overwrite=overwrite)
    extra = f" (inverse {summary['inverse_error_px']:.2g} px)" if "inverse_error_px" in summary else ""
    click.echo(f"satpipe rpc convert: wrote {summary['output']} as {summary['format']}{extra}")


def main(argv: list[str] | None = None) -> None:
    """Entry point: run the CLI, turning SatpipeError into one line and an exit code."""
    try:
        cli.main(args=argv, prog_name="satpipe", standalone_mode=False)
    except click.exceptions.Exit as exc:
        sys.exit(exc.exit_code)
    except (click.exceptions.Abort, KeyboardInterrupt):
        # click turns Ctrl-C (and end of input at a prompt) into Abort
        click.echo("satpipe: interrupted", err=True)
        sys.exit(130)
    except click.ClickException as exc:
        exc.show()
        sys.exit(exc.exit_code)
    except SatpipeError as exc:
        if _Context.debug:
            raise
        click.echo(f"satpipe: error: {exc}", err=True)
        sys.exit(exc.exit_code)
    except MemoryError:
        if _Context.debug:
            raise
        click.echo("satpipe: error: out of memory (try a smaller --tile)", err=True)
        sys.exit(1)
    except Exception as exc:
        if _is_gpu_out_of_memory(exc) and not _Context.debug:
            click.echo("satpipe: error: out of GPU memory (try a smaller --tile, or --device cpu)", err=True)
            sys.exit(1)
        if not _caused_by_interrupt(exc):
            raise
        click.echo("satpipe: interrupted", err=True)
        sys.exit(130)


def _is_gpu_out_of_memory(exc: BaseException) -> bool:
    """torch's CUDA out-of-memory error (a RuntimeError), told apart without importing torch."""
    return any(k.__name__ == "OutOfMemoryError" and k.__module__.startswith("torch") for k in type(exc).__mro__)


def console_main() -> None:
    """The `satpipe` command: main(), then an exit that a late Ctrl-C cannot turn into a signal death.

    Once main has finished (its result written and reported, or its error printed), SIGINT
    is ignored: a Ctrl-C while the interpreter shuts down would otherwise kill the process by
    the signal (status -2, a traceback) though nothing is left to interrupt. An interrupted
    command leaves at once with status 130 (after flushing its output and logs): the
    interpreter's own shutdown could still turn the handled interrupt into a death by
    SIGINT. One that lands as main returns is reported like any other interruption.
    """
    import signal

    if signal.getsignal(signal.SIGINT) is signal.default_int_handler:  # not where it is ignored
        signal.signal(signal.SIGINT, _interrupt_outside_imports)
    try:
        try:
            main()
        finally:
            # from here on the handler raises nothing; one that lands before is caught below
            _Context.finished = True
    except KeyboardInterrupt:
        _exit_interrupted(announce=True)
    except SystemExit as exc:
        if exc.code == 130:
            _exit_interrupted(announce=False)
        raise
    finally:
        signal.signal(signal.SIGINT, signal.SIG_IGN)


def _interrupt_outside_imports(signum, frame) -> None:
    """SIGINT handler: KeyboardInterrupt, except during an import, where the signal comes again later,
    and once main() has finished, when it is dropped.

    Importing a C++ extension (torch, open3d) runs Python code from its module
    initialisation; a KeyboardInterrupt raised there can escape as a C++ exception and abort
    the process (SIGABRT: no cleanup, no status 130). Inside an import the signal is sent
    again 50 ms later, until it lands outside one.
    """
    import os
    import threading

    if _Context.finished:
        return
    while frame is not None:
        if frame.f_code.co_filename.startswith("<frozen importlib"):
            threading.Timer(0.05, os.kill, (os.getpid(), signum)).start()
            return
        frame = frame.f_back
    raise KeyboardInterrupt


def _exit_interrupted(announce: bool) -> None:
    import os
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if announce:
        click.echo("satpipe: interrupted", err=True)
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(130)


def _caused_by_interrupt(exc: BaseException) -> bool:
    """Whether a KeyboardInterrupt stands behind `exc` (Python wraps one raised in some hooks,
    e.g. a class's __set_name__ during an import, in a RuntimeError)."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, KeyboardInterrupt):
            return True
        seen.add(id(exc))
        exc = exc.__cause__ or exc.__context__
    return False


if __name__ == "__main__":
    console_main()
