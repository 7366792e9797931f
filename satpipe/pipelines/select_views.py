"""Stage `select-views`: the source views of each reference view, as pairs.json and Sat-MVSF's pair.txt.

Every view (or only `reference`) is taken as reference; its candidates are scored by
satpipe.adjustment.view_scores (convergence angle, AOI coverage, time and sun differences,
incidence) and the best K-1 kept. Written to DIR: `pairs.json` (satpipe.io.pairs, with each
source's score and the reasons), the Sat-MVSF export `pair.txt` with its index files
`images_info.txt` (and `cameras_info.txt` where the scene lists `.rpc` files), `config.toml`
and `scene.json` last -- the input scene with products["pairs"], its images left where they are.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path

from satpipe import __version__
from satpipe.adjustment.view_scores import ScoringConfig, select_sources, view_geometry
from satpipe.config import save_config
from satpipe.errors import ConfigError, GeometryError, InputError, OutputExistsError
from satpipe.geometry.footprint import ring_bounds
from satpipe.io.atomic import prepare_output_dir, write_text
from satpipe.io.pairs import Pair, Source, save_pairs
from satpipe.io.scene import SCENE_FILE, Scene, load_scene, save_scene

log = logging.getLogger(__name__)

PAIRS_FILE = "pairs.json"
SATMVSF_PAIRS = "pair.txt"
SATMVSF_IMAGES = "images_info.txt"
SATMVSF_CAMERAS = "cameras_info.txt"


@dataclass
class SelectViewsConfig(ScoringConfig):
    """Options of `satpipe select-views`: the scoring options (ScoringConfig) and these."""

    n_views: int = 3  # K: the reference and its K-1 sources
    reference: str | None = None  # only this reference (default: every view in turn)
    overwrite: bool = False

    def validate(self) -> None:
        super().validate()
        if self.n_views < 2:
            raise ConfigError(f"n_views must be >= 2 (a reference and a source), got {self.n_views}")


def satmvsf_pair_text(pairs: list[Pair], view_ids: list[str]) -> str:
    """Sat-MVSF's pair.txt: the number of references, then per reference its index and
    `K src score src score ...` (indices into images_info.txt)."""
    index = {vid: i for i, vid in enumerate(view_ids)}
    lines = [str(len(pairs))]
    for p in pairs:
        lines.append(str(index[p.reference]))
        lines.append(" ".join([str(len(p.sources))] + [f"{index[s.id]} {s.score:.4f}" for s in p.sources]))
    return "\n".join(lines) + "\n"


def _index_text(paths: list[str]) -> str:
    """Sat-MVSF's images_info.txt / cameras_info.txt: the count, then `index path` lines."""
    return "\n".join([str(len(paths))] + [f"{i} {p}" for i, p in enumerate(paths)]) + "\n"


def _rpc_file(scene: Scene, view) -> Path | None:
    """The view's .rpc text file: listed in the products (crop: "rpc", synth: "rpc_files") or beside the image."""
    for name in ("rpc", "rpc_files"):
        entry = scene.products.get(name)
        if isinstance(entry, dict) and view.id in entry:
            return scene.product_path(name, view.id)
    sidecar = Path(view.image).with_suffix(".rpc")
    return sidecar if sidecar.exists() else None


def choose_pairs(scene: Scene, config: SelectViewsConfig) -> list[Pair]:
    """Each reference with its best K-1 sources (see satpipe.adjustment.view_scores)."""
    ring = scene.aoi["coordinates"][0]
    lon0, lat0, lon1, lat1 = ring_bounds(ring)
    centre = (0.5 * (lon0 + lon1), 0.5 * (lat0 + lat1), 0.5 * sum(scene.height_range))
    geometry = [view_geometry(v, ring, centre) for v in scene.views]
    references = geometry if config.reference is None else [geometry[scene.view_ids.index(config.reference)]]
    pairs = []
    for ref in references:
        chosen = select_sources(ref, geometry, config.n_views - 1, config)
        if not chosen:
            log.warning("view %r: no usable source view (coverage, angles); left out of pairs.json", ref.id)
            continue
        others = len(scene.views) - 1  # a scene of fewer views than asked for is no cause for a warning
        if len(chosen) < min(config.n_views - 1, others):
            log.warning("view %r: only %d usable source view(s) of the %d asked for", ref.id, len(chosen),
                        config.n_views - 1)
        pairs.append(Pair(reference=ref.id,
                          sources=[Source(id=c.id, score=round(score, 6), details=details)
                                   for c, score, details in chosen]))
    if not pairs:
        raise GeometryError("no view has a usable source view: do the views overlap the AOI, "
                            "and do their angles allow stereo?")
    return pairs


def run_select_views(inputs: str | os.PathLike | Scene, outdir: str | os.PathLike,
                     config: SelectViewsConfig) -> Scene:
    """Select source views for the scene `inputs` (folder or Scene) into `outdir`."""
    scene = inputs if isinstance(inputs, Scene) else load_scene(inputs)
    outdir = Path(outdir)
    if scene.root is not None and outdir.resolve() == Path(scene.root).resolve():
        raise ConfigError("--out must be a new folder: select-views never rewrites its input scene", outdir)
    if (outdir / SCENE_FILE).exists() and not config.overwrite:
        raise OutputExistsError(f"already holds a result ({SCENE_FILE}); use --overwrite to replace it", outdir)
    if len(scene.views) < 2:
        raise InputError("view selection needs at least two views", scene.root)
    if config.reference is not None:
        scene.view(config.reference)  # raises naming the known views
    pairs = choose_pairs(scene, config)
    outdir = prepare_output_dir(outdir, overwrite=config.overwrite)
    save_pairs(pairs, outdir / PAIRS_FILE)
    write_text(outdir / SATMVSF_PAIRS, satmvsf_pair_text(pairs, scene.view_ids))
    write_text(outdir / SATMVSF_IMAGES, _index_text([Path(v.image).resolve().as_posix() for v in scene.views]))
    rpc_files = [_rpc_file(scene, v) for v in scene.views]
    if all(p is not None for p in rpc_files):
        write_text(outdir / SATMVSF_CAMERAS, _index_text([p.resolve().as_posix() for p in rpc_files]))
    else:
        log.info("not every view has an .rpc file: %s not written", SATMVSF_CAMERAS)
    save_config(config, outdir / "config.toml")
    info = dict(scene.info)
    info["select_views"] = {"n_views": config.n_views, "references": len(pairs),
                            "source": str(Path(scene.root).resolve()) if scene.root else None,
                            "satpipe_version": __version__}
    out = Scene(views=scene.views, aoi=scene.aoi, height_range=scene.height_range, gsd=scene.gsd,
                products={**scene.products, "pairs": str((outdir / PAIRS_FILE).resolve())},
                info=info, root=scene.root)
    save_scene(out, outdir)
    log.info("selected sources for %d reference view(s) into %s", len(pairs), outdir)
    return out
