"""Stage `adjust`: bundle adjustment of a scene's RPCs, written as a new scene folder.

Tie points are found between every overlapping pair of views on a common ground grid
(satpipe.adjustment.tiepoints), chained into multi-view tracks, refined to sub-pixel
accuracy, and fed to a robust bundle adjustment that solves a per-view image correction
(translation, or affine) with the 3-D tie points. The corrections are folded into the RPCs
of a new scene folder laid out as `satpipe crop` writes it: `images/<id>.tif` (pixels
copied, corrected RPC in the tags), `images/<id>.rpc`, `adjust_report.json`, `config.toml`
and `scene.json` last. The input folder is never modified. Where the tie points cannot
support a correction (a view overlapping no other, too few points, residuals that stay
large), the stage stops with an error rather than write doubtful RPCs.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from satpipe import __version__
from satpipe.adjustment.bundle import BundleConfig, BundleResult, Observations, adjust_bundle
from satpipe.adjustment.corrections import fold_correction
from satpipe.adjustment.ground_grid import ResampledView, build_ground_grid, grid_to_image, resample_view
from satpipe.adjustment.refine import RefineConfig, refine_observations
from satpipe.adjustment.tiepoints import MatchingConfig, PairMatches, detect_keypoints, match_pair, stretch
from satpipe.adjustment.tracks import Tracks, build_tracks
from satpipe.config import save_config
from satpipe.errors import ConfigError, GeometryError, InputError, OutputExistsError
from satpipe.geometry.angles import incidence_angles
from satpipe.geometry.footprint import ring_bounds
from satpipe.io.atomic import prepare_output_dir, write_json
from satpipe.io.raster import read_image_intensity
from satpipe.io.scene import SCENE_FILE, Scene, View, load_scene, save_scene

log = logging.getLogger(__name__)

REPORT_FILE = "adjust_report.json"
REPORT_SCHEMA = "satpipe.adjust_report"
#: input products that name the images or their RPC files, which adjust replaces
_REPLACED_PRODUCTS = ("images", "rpc", "rpc_files")


@dataclass
class AdjustConfig:
    """Options of `satpipe adjust`."""

    model: Literal["translation", "affine"] = "translation"
    reference: str | None = None  # view held fixed; default: the most nadir view
    gauge: Literal["reference", "mean"] = "reference"  # "mean": no view fixed, smallest corrections
    min_tie_points: int = 30  # per view; fewer is an error (or, with keep_unmatched, no correction)
    min_pair_overlap: float = 0.02  # fraction of the smaller view's ground cells two views must share
    max_tracks: int = 4000  # tie points kept, evenly spread, longest tracks first
    max_residual_px: float = 1.0  # a view whose median residual after adjustment exceeds this is an error
    keep_unmatched: bool = False  # leave a view without enough tie points unadjusted instead of failing
    cell_m: float | None = None  # ground-grid cell size; default: the finest GSD of the views
    overwrite: bool = False
    matching: MatchingConfig = field(default_factory=MatchingConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)
    bundle: BundleConfig = field(default_factory=BundleConfig)

    def validate(self) -> None:
        if self.min_tie_points < 3:
            raise ConfigError(f"min_tie_points must be >= 3, got {self.min_tie_points}")
        if self.max_tracks < self.min_tie_points:
            raise ConfigError(f"max_tracks ({self.max_tracks}) must be >= min_tie_points ({self.min_tie_points})")
        if self.max_residual_px <= 0:
            raise ConfigError(f"max_residual_px must be > 0, got {self.max_residual_px}")
        if self.cell_m is not None and self.cell_m <= 0:
            raise ConfigError(f"cell_m must be > 0, got {self.cell_m}")
        if not 0 <= self.min_pair_overlap < 1:
            raise ConfigError(f"min_pair_overlap must be in [0, 1), got {self.min_pair_overlap}")
        if self.gauge == "mean" and self.reference is not None:
            raise ConfigError("give a reference view or the mean gauge, not both")


# ---------------------------------------------------------------------------- inputs
def _read_view(view: View) -> tuple[np.ndarray, np.ndarray]:
    """The image's intensity (band 1, or the mean of its bands) as float32 and its usable-pixel
    mask (nodata and saturated pixels excluded)."""
    values, valid = read_image_intensity(view.image, saturated=True)
    if values.shape != (view.height, view.width):
        raise InputError(f"image is {values.shape[1]}x{values.shape[0]} but scene.json says "
                         f"{view.width}x{view.height}", view.image)
    return values, valid


def choose_reference(scene: Scene, config: AdjustConfig) -> str | None:
    """The view held fixed: --reference, else the most nadir view; None for the mean gauge."""
    if config.gauge == "mean":
        return None
    if config.reference is not None:
        scene.view(config.reference)  # raises naming the known views
        return config.reference
    lon0, lat0, lon1, lat1 = ring_bounds(scene.aoi["coordinates"][0])
    centre = (0.5 * (lon0 + lon1), 0.5 * (lat0 + lat1), 0.5 * sum(scene.height_range))
    zeniths = []
    for v in scene.views:
        zen = v.satellite_zenith
        if zen is None:
            zen = float(incidence_angles(v.rpc_model(), *centre)[0])
        zeniths.append(zen)
    return scene.views[int(np.argmin(zeniths))].id


# ------------------------------------------------------------------------- tie points
@dataclass
class TiePoints:
    """Tie-point observations in image coordinates, plus what the report needs."""

    obs: Observations
    pairs: list[dict[str, Any]]


def _overlap(a: ResampledView, b: ResampledView) -> float:
    """Fraction of the smaller view's valid grid cells that the other view also covers."""
    x0, y0 = max(a.x0, b.x0), max(a.y0, b.y0)
    x1 = min(a.x0 + a.image.shape[1], b.x0 + b.image.shape[1])
    y1 = min(a.y0 + a.image.shape[0], b.y0 + b.image.shape[0])
    if x1 <= x0 or y1 <= y0:
        return 0.0
    va = a.valid[y0 - a.y0:y1 - a.y0, x0 - a.x0:x1 - a.x0]
    vb = b.valid[y0 - b.y0:y1 - b.y0, x0 - b.x0:x1 - b.x0]
    smaller = min(a.valid.sum(), b.valid.sum())
    return float(np.sum(va & vb)) / max(1, smaller)


def _spread_tracks(tracks: Tracks, ncc: np.ndarray, max_tracks: int, cells: int = 32) -> np.ndarray:
    """(M,) bool: observations of at most `max_tracks` tracks, evenly spread, longest and best first."""
    t = tracks.n_tracks
    if t <= max_tracks:
        return np.ones(tracks.track.size, dtype=bool)
    length = tracks.lengths()
    worst = np.full(t, np.inf)
    np.minimum.at(worst, tracks.track, ncc)
    centre = np.zeros((t, 2))
    np.add.at(centre, tracks.track, tracks.xy)
    centre /= length[:, None]
    lo, hi = centre.min(axis=0), centre.max(axis=0)
    cell_xy = np.minimum(((centre - lo) / np.maximum(hi - lo, 1e-9) * cells).astype(int), cells - 1)
    cell = cell_xy[:, 1] * cells + cell_xy[:, 0]
    order = np.lexsort((-worst, -length, cell))  # per cell: longest, then best correlated
    rank_in_cell = np.arange(t) - np.searchsorted(cell[order], cell[order], side="left")
    # round-robin over cells: the k-th best of every cell before the (k+1)-th of any
    priority = np.empty(t)
    priority[order] = rank_in_cell * (cells * cells) + cell[order]
    chosen = np.argsort(priority, kind="stable")[:max_tracks]
    keep_track = np.zeros(t, dtype=bool)
    keep_track[chosen] = True
    return keep_track[tracks.track]


def find_tie_points(scene: Scene, rpcs, reference: int | None, config: AdjustConfig) -> TiePoints:
    """Tie points between every overlapping pair of views (see satpipe.adjustment.tiepoints)."""
    sizes = [(v.width, v.height) for v in scene.views]
    alt = 0.5 * sum(scene.height_range)
    grid = build_ground_grid(rpcs, sizes, alt, cell_m=config.cell_m)
    log.info("ground grid: %d x %d cells of %.3f m at %.1f m", grid.width, grid.height, grid.cell_m, alt)
    resampled: list[ResampledView] = []
    for v, rpc in zip(scene.views, rpcs):  # one full-resolution image in memory at a time
        image, valid = _read_view(v)
        rv = resample_view(image, rpc, grid, valid=valid)
        del image, valid
        if rv is None:
            raise GeometryError(f"view {v.id!r} does not see the scene's ground area", v.image)
        resampled.append(rv)
    keypoints = [detect_keypoints(rv, config.matching) for rv in resampled]
    for v, kp in zip(scene.views, keypoints):
        log.info("view %r: %d keypoints", v.id, len(kp.xy))
    matches: list[PairMatches] = []
    pairs = []
    n = len(scene.views)
    for a in range(n):
        for b in range(a + 1, n):
            overlap = _overlap(resampled[a], resampled[b])
            if overlap < config.min_pair_overlap:
                pairs.append({"views": [scene.views[a].id, scene.views[b].id], "overlap": round(overlap, 4),
                              "matches": 0, "inliers": 0})
                continue
            m = match_pair(a, b, keypoints[a], keypoints[b], rpcs[a], rpcs[b], grid, scene.height_range,
                           config.matching)
            matches.append(m)
            pairs.append({"views": [scene.views[a].id, scene.views[b].id], "overlap": round(overlap, 4),
                          "matches": m.candidates, "inliers": int(m.index_a.size)})
            log.info("pair %s-%s: overlap %.0f%%, %d matches, %d inliers", scene.views[a].id,
                     scene.views[b].id, 100 * overlap, m.candidates, m.index_a.size)
    tracks = build_tracks(matches, [kp.xy for kp in keypoints])
    # refinement costs per observation: refine a spread selection with room for rejections only
    tracks = tracks.subset(_spread_tracks(tracks, np.zeros(tracks.track.size), int(1.5 * config.max_tracks)))
    for rv in resampled:  # refinement works on the stretched values
        rv.image = stretch(rv.image, config.matching.percentiles)
    priority = np.arange(n)
    if reference is not None:
        priority[reference] = -1
    xy, ok, ncc = refine_observations(tracks, resampled, priority, config.refine)
    refined = Tracks(track=tracks.track, view=tracks.view, keypoint=tracks.keypoint, xy=xy)
    ncc = ncc[refined.kept(ok)]
    refined = refined.subset(ok)
    refined = refined.subset(_spread_tracks(refined, ncc, config.max_tracks))
    col = np.empty(refined.track.size)
    row = np.empty(refined.track.size)
    for v in range(n):
        sel = refined.view == v
        col[sel], row[sel] = grid_to_image(rpcs[v], grid, refined.xy[sel, 0], refined.xy[sel, 1])
    log.info("%d tracks (%d observations) after refinement", refined.n_tracks, refined.track.size)
    return TiePoints(obs=Observations(refined.track, refined.view, col, row), pairs=pairs)


# -------------------------------------------------------------------------- checks
def _connected(n: int, edges: list[tuple[int, int]], members: list[int]) -> list[list[int]]:
    """Connected groups of `members` under `edges`."""
    parent = list(range(n))

    def find(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for a, b in edges:
        parent[find(a)] = find(b)
    groups: dict[int, list[int]] = {}
    for m in members:
        groups.setdefault(find(m), []).append(m)
    return list(groups.values())


def _check_coverage(scene: Scene, obs: Observations, reference: int | None,
                    config: AdjustConfig) -> tuple[Observations, set[int]]:
    """Views with too few tie points: an error, or (keep_unmatched) left uncorrected. Returns (obs, unmatched)."""
    n = len(scene.views)
    per_view = np.array([np.unique(obs.track[obs.view == v]).size for v in range(n)])
    weak = [v for v in range(n) if per_view[v] < config.min_tie_points]
    if n - len(weak) < 2:
        counts = ", ".join(f"{scene.views[v].id!r}: {per_view[v]}" for v in range(n))
        raise GeometryError(f"too few tie points to adjust anything ({counts}; at least {config.min_tie_points} "
                            "per view are needed): do the views overlap, and are they textured and cloud-free?")
    if reference is not None and reference in weak:
        raise GeometryError(f"too few tie points for the reference view {scene.views[reference].id!r} "
                            f"({per_view[reference]}; at least {config.min_tie_points} are needed): "
                            "choose another with --reference")
    if weak and not config.keep_unmatched:
        names = ", ".join(f"{scene.views[v].id!r} ({per_view[v]})" for v in weak)
        raise GeometryError(f"too few tie points for view(s) {names}; at least {config.min_tie_points} are needed. "
                            "Check that the views overlap and are not clouded; --keep-unmatched leaves such "
                            "views unadjusted")
    for v in weak:
        log.warning("view %r has only %d tie points: left unadjusted", scene.views[v].id, per_view[v])
    keep = ~np.isin(obs.view, weak)
    sub = obs.subset(keep)
    counts = np.bincount(sub.track, minlength=int(sub.track.max()) + 1 if sub.track.size else 0)
    sub = sub.subset(counts[sub.track] >= 2) if sub.track.size else sub
    _, renumbered = np.unique(sub.track, return_inverse=True)
    sub = Observations(renumbered.astype(int), sub.view, sub.col, sub.row)
    adjusted = [v for v in range(n) if v not in weak]
    # views linked by shared tracks; separate groups cannot be adjusted relative to each other
    edges = set()
    for t_views in _views_per_track(sub):
        edges.update((t_views[0], w) for w in t_views[1:])
    groups = _connected(n, sorted(edges), adjusted)
    if len(groups) > 1:
        desc = " | ".join(", ".join(scene.views[v].id for v in g) for g in groups)
        raise GeometryError(f"the views fall into groups with no tie points between them ({desc}); "
                            "they cannot be adjusted together")
    return sub, set(weak)


def _views_per_track(obs: Observations) -> list[list[int]]:
    order = np.argsort(obs.track, kind="stable")
    split = np.flatnonzero(np.diff(obs.track[order])) + 1
    return [sorted(set(obs.view[idx].tolist())) for idx in np.split(order, split)]


def _stats(norms: np.ndarray) -> dict[str, float | None]:
    norms = norms[np.isfinite(norms)]
    if norms.size == 0:
        return {"median": None, "p90": None}
    return {"median": round(float(np.median(norms)), 4), "p90": round(float(np.percentile(norms, 90)), 4)}


# -------------------------------------------------------------------------- the stage
def run_adjust(inputs: str | os.PathLike | Scene, outdir: str | os.PathLike, config: AdjustConfig) -> Scene:
    """Bundle-adjust the scene `inputs` (folder or Scene) into the new scene folder `outdir`."""
    scene = inputs if isinstance(inputs, Scene) else load_scene(inputs)
    outdir = Path(outdir)
    if scene.root is not None and outdir.resolve() == Path(scene.root).resolve():
        raise ConfigError("--out must be a new folder: adjust never rewrites its input scene", outdir)
    if (outdir / SCENE_FILE).exists() and not config.overwrite:
        raise OutputExistsError(f"already holds a result ({SCENE_FILE}); use --overwrite to replace it", outdir)
    if len(scene.views) < 2:
        raise InputError("bundle adjustment needs at least two views", scene.root)
    reference_id = choose_reference(scene, config)
    reference = None if reference_id is None else scene.view_ids.index(reference_id)
    rpcs = [v.rpc_model() for v in scene.views]
    ties = find_tie_points(scene, rpcs, reference, config)
    obs, unmatched = _check_coverage(scene, ties.obs, reference, config)
    fixed = set(unmatched) | ({reference} if reference is not None else set())
    sizes = [(v.width, v.height) for v in scene.views]
    result = adjust_bundle(rpcs, sizes, obs, fixed=fixed, alt=0.5 * sum(scene.height_range),
                           model=config.model, config=config.bundle)
    report = _report(scene, obs, result, ties.pairs, reference_id, unmatched, config)
    for vid, entry in report["views"].items():
        med = entry["residual_after"]["median"]
        if entry["adjusted"] and (med is None or med > config.max_residual_px):
            raise GeometryError(f"view {vid!r}: median residual after adjustment is {med} px "
                                f"(more than {config.max_residual_px} px); the RPCs were not written")
    folded = []
    for v, rpc, corr in zip(scene.views, rpcs, result.corrections):
        f = fold_correction(rpc, corr, v.width, v.height, scene.height_range)
        report["views"][v.id]["rpc_fold"] = {"method": f.method, **({"fit": f.fit} if f.fit else {})}
        folded.append(f.rpc)
    return _write_scene(scene, outdir, folded, result, report, config)


def _report(scene: Scene, obs: Observations, result: BundleResult, pairs, reference_id, unmatched,
            config: AdjustConfig) -> dict[str, Any]:
    before = np.hypot(result.residuals_before[:, 0], result.residuals_before[:, 1])
    after = np.hypot(result.residuals_after[:, 0], result.residuals_after[:, 1])
    views = {}
    for i, v in enumerate(scene.views):
        sel = (obs.view == i) & result.inliers
        views[v.id] = {
            "reference": v.id == reference_id,
            "adjusted": i not in unmatched and v.id != reference_id,
            "correction": result.corrections[i].to_dict(),
            "tie_points": int(np.unique(obs.track[obs.view == i]).size),
            "observations": int(sel.sum()),
            "residual_before": _stats(before[sel]),
            "residual_after": _stats(after[sel]),
        }
    return {
        "schema": REPORT_SCHEMA,
        "version": 1,
        "model": config.model,
        "reference": reference_id,
        "gauge": "reference view fixed, then smallest corrections" if reference_id else "smallest corrections",
        "tie_points": int(np.unique(obs.track[result.inliers]).size),
        "observations": int(result.inliers.sum()),
        "residual_before": _stats(before[result.inliers]),
        "residual_after": _stats(after[result.inliers]),
        "unadjusted": sorted(scene.views[i].id for i in unmatched),
        "pairs": pairs,
        "views": views,
        "solver": {"evaluations": result.evaluations, "message": result.message},
        "satpipe_version": __version__,
    }


def _write_scene(scene: Scene, outdir: Path, rpcs, result: BundleResult, report: dict[str, Any],
                 config: AdjustConfig) -> Scene:
    """Copy the pixels with the corrected RPCs, write the report and config, scene.json last."""
    from satpipe.pipelines.crop import copy_window, write_rpc_file

    outdir = prepare_output_dir(outdir, overwrite=config.overwrite)
    views = []
    images: dict[str, str] = {}
    rpc_files: dict[str, str] = {}
    for v, rpc, corr in zip(scene.views, rpcs, result.corrections):
        tif = outdir / "images" / f"{v.id}.tif"
        copy_window(v.image, (0, 0, v.width, v.height), tif, rpc,
                    {"SATPIPE_SOURCE": str(Path(v.image).resolve()), "SATPIPE_ADJUSTED": config.model},
                    32 << 20)
        write_rpc_file(outdir / "images" / f"{v.id}.rpc", rpc)
        extra = dict(v.extra)
        extra["adjustment"] = corr.to_dict()
        views.append(View(id=v.id, image=tif, rpc=rpc.to_dict(), width=v.width, height=v.height,
                          acquisition_time=v.acquisition_time, satellite_zenith=v.satellite_zenith,
                          satellite_azimuth=v.satellite_azimuth, sun_elevation=v.sun_elevation,
                          sun_azimuth=v.sun_azimuth, gsd=v.gsd, extra=extra))
        images[v.id] = str(tif.resolve())
        rpc_files[v.id] = str((outdir / "images" / f"{v.id}.rpc").resolve())
    write_json(outdir / REPORT_FILE, report)
    save_config(config, outdir / "config.toml")
    info = dict(scene.info)
    info["adjust"] = {"model": config.model, "reference": report["reference"],
                      "residual_before": report["residual_before"], "residual_after": report["residual_after"],
                      "source": str(Path(scene.root).resolve()) if scene.root else None,
                      "satpipe_version": __version__}
    # products of the input stay listed (ground truth, pairs...), except the images and RPC files replaced here
    kept = {k: v for k, v in scene.products.items() if k not in _REPLACED_PRODUCTS}
    products = {**kept, "images": images, "rpc": rpc_files, "adjust_report": str((outdir / REPORT_FILE).resolve())}
    out = Scene(views=views, aoi=scene.aoi, height_range=scene.height_range, gsd=scene.gsd,
                products=products, info=info, root=scene.root)
    save_scene(out, outdir)
    log.info("adjusted %d view(s) into %s", len(views), outdir)
    return out
