"""Everything the tiles of one fusion share: height maps, CRS, DSM grid, thresholds, tiles.

`plan_fusion(scene, config)` checks the inputs once (height maps, CRS, footprints and their
overlap) and fixes the DSM grid: the area of interest's bounding box in the DSM CRS,
clipped to the union of the height maps' footprints, on cells aligned to multiples of the
resolution. The plan pickles, so tiles can run in other processes.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from satpipe.errors import ConfigError, GeometryError
from satpipe.fusion.config import FuseDsmConfig
from satpipe.fusion.consistency import ConsistencyThresholds
from satpipe.fusion.heightmaps import HeightMap, open_height_maps
from satpipe.fusion.holes import margin_for
from satpipe.fusion.tiles import DSMGrid, Tile, plan_tiles
from satpipe.geometry.crs import GroundTransformer, aoi_ring, choose_crs, ring_centre
from satpipe.geometry.footprint import densify_ring, footprint, overlap_fraction

log = logging.getLogger(__name__)


@dataclass
class FusionPlan:
    """The shared, read-only part of a fusion; `fuse_tile(plan, tile)` does one tile."""

    config: FuseDsmConfig
    maps: list[HeightMap]
    view_ids: list[str]  # every view of the scene; a point's `view` indexes this list
    grid: DSMGrid
    tiles: list[Tile]
    hmin: float  # height range of all the maps (metres)
    hmax: float
    gsd: float  # metres per image pixel
    thresholds: ConsistencyThresholds
    work_dir: Path  # where tiles leave their results
    epsg: int | None = None
    #: the scene's height range (metres): where the terrain of a cell without a height may lie
    terrain_range: tuple[float, float] | None = None
    _transformer: GroundTransformer | None = field(default=None, repr=False, compare=False)

    @property
    def transformer(self) -> GroundTransformer:
        if self._transformer is None:
            self._transformer = GroundTransformer(self.grid.crs_wkt)
        return self._transformer

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_transformer"] = None
        return state


def round_resolution(gsd: float) -> float:
    """A DSM resolution close to the GSD: two significant digits (0.5234 -> 0.52)."""
    digits = 1 - math.floor(math.log10(gsd))
    return float(round(gsd, digits))


def scene_gsd(scene, maps: list[HeightMap], lon: float, lat: float, alt: float) -> float:
    """The scene's GSD: as recorded, else the views' median, else measured on the RPCs."""
    if scene.gsd:
        return float(scene.gsd)
    recorded = [scene.views[m.view_index].gsd for m in maps if scene.views[m.view_index].gsd]
    if recorded:
        return float(np.median(recorded))
    from satpipe.geometry.angles import ground_sampling_distance

    measured = []
    for m in maps:
        rpc = m.rpc_model()
        lon_v = lon - 360.0 * round((lon - rpc.lon_offset) / 360.0)
        g = float(ground_sampling_distance(rpc, lon_v, lat, alt))
        if math.isfinite(g) and g > 0:
            measured.append(g)
    if not measured:
        raise GeometryError("cannot tell the GSD: the scene records none and the RPCs give none at the AOI centre")
    return float(np.median(measured))


def _footprints(maps: list[HeightMap], transformer: GroundTransformer, hmin: float, hmax: float
                ) -> list[np.ndarray]:
    """Each map's outline in the DSM CRS at the lowest and the highest height: (N, 2) x, y points."""
    rings = []
    for m in maps:
        rpc = m.rpc_model()
        xy = []
        for alt in (hmin, hmax):
            try:
                ring = np.asarray(footprint(rpc, m.width, m.height, alt, points_per_edge=4))[:-1]
            except GeometryError as exc:
                src = min(maps, key=lambda q: q.hmin) if alt == hmin else max(maps, key=lambda q: q.hmax)
                raise GeometryError(f"view {m.view_id!r} cannot be localized at {alt:g} m, a height this height "
                                    f"map holds ({exc.problem}): are its heights in metres?", src.path) from None
            xy.append(np.stack(transformer.to_crs(ring[:, 0], ring[:, 1]), axis=-1))
        rings.append(np.concatenate(xy))  # the ground seen at any height lies in their hull
    return rings


def _convex_hull(pts: np.ndarray) -> np.ndarray:
    """(K, 2) counter-clockwise convex hull of (N, 2) points (monotone chain)."""
    pts = np.unique(pts, axis=0)
    if len(pts) < 3:
        return pts

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower, upper = [], []
    for p in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 0:
            lower.pop()
        lower.append(p)
    for p in pts[::-1]:
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 0:
            upper.pop()
        upper.append(p)
    return np.array(lower[:-1] + upper[:-1])


def _check_overlap(maps: list[HeightMap], hulls: list[np.ndarray]) -> None:
    """Refuse views whose footprints do not overlap; warn about views that overlap no other."""
    if len(maps) < 2:
        return
    overlaps = np.zeros((len(maps), len(maps)), dtype=bool)
    for i in range(len(maps)):
        for j in range(i + 1, len(maps)):
            overlaps[i, j] = overlaps[j, i] = overlap_fraction(hulls[i], hulls[j], lonlat=False) > 0
    if not overlaps.any():
        raise GeometryError(f"the views' footprints do not overlap ({', '.join(m.view_id for m in maps)}): "
                            "there is nothing to fuse")
    for i, m in enumerate(maps):
        if not overlaps[i].any():
            log.warning("view %s overlaps no other view: its pixels cannot pass the consistency check", m.view_id)


def _min_views(config: FuseDsmConfig, n_maps: int) -> int:
    if config.min_views is None:
        if n_maps == 1:
            log.warning("a single height map: the multi-view consistency check is skipped (min_views = 0)")
            return 0
        return 1
    if config.min_views > n_maps - 1:
        raise ConfigError(f"--min-views {config.min_views}: only {n_maps} height map(s), so at most "
                          f"{n_maps - 1} other view(s) can agree")
    return config.min_views


def _terrain_range(scene, hmin: float, hmax: float) -> tuple[float, float]:
    """The scene's height range (the heights inference searched), else the maps' own range."""
    lo, hi = (float(v) for v in (scene.height_range or (hmin, hmax)))
    return (lo, hi) if lo < hi else (hmin, hmax)


def tile_margin(config: FuseDsmConfig) -> int:
    """Cells of margin around each tile core that make the core independent of the tiling."""
    margin = margin_for(config.fill_holes)
    if config.aggregate == "gaussian":
        margin = max(margin, config.gaussian_radius_cells)
    if config.outliers in ("radius", "both"):
        margin = max(margin, math.ceil(config.outlier_radius_cells))
    if config.outliers in ("statistical", "both"):
        margin = max(margin, 4)
    return margin + 1


def plan_fusion(scene, config: FuseDsmConfig, work_dir: str | Path) -> FusionPlan:
    """Check the inputs and fix the grid and tiles of the fusion of `scene`'s height maps."""
    maps = open_height_maps(scene, config.heights_dir, config.confidence_dir,
                            need_confidence=config.min_confidence is not None,
                            check_unrefined=config.check_unrefined)
    min_views = _min_views(config, len(maps))
    hmin = min(m.hmin for m in maps)
    hmax = max(m.hmax for m in maps)
    ring = aoi_ring(scene.aoi)
    crs = choose_crs(config.crs, ring)
    transformer = GroundTransformer(crs)
    lon0, lat0 = ring_centre(ring)
    gsd = scene_gsd(scene, maps, lon0, lat0, 0.5 * (hmin + hmax))
    resolution = config.resolution or round_resolution(gsd)
    hulls = [_convex_hull(p) for p in _footprints(maps, transformer, hmin, hmax)]
    _check_overlap(maps, hulls)
    aoi = densify_ring(ring, 16)
    ax, ay = transformer.to_crs(aoi[:, 0], aoi[:, 1])
    every = np.concatenate(hulls)
    bounds = (max(ax.min(), every[:, 0].min()), max(ay.min(), every[:, 1].min()),
              min(ax.max(), every[:, 0].max()), min(ay.max(), every[:, 1].max()))
    if bounds[0] >= bounds[2] or bounds[1] >= bounds[3]:
        raise GeometryError("the height maps' footprints do not reach the scene's area of interest")
    grid = DSMGrid.aligned(crs.to_wkt(), bounds, resolution)
    tiles = plan_tiles(grid, config.tile_size, tile_margin(config))
    thresholds = ConsistencyThresholds(config.max_reprojection_px, config.max_height_diff_gsd * gsd, min_views,
                                        config.min_view_share)
    log.info("fusing %d height map(s) into a %d x %d DSM at %g m in %s, %d tile(s)", len(maps), grid.width,
             grid.height, resolution, crs.name, len(tiles))
    return FusionPlan(config, maps, list(scene.view_ids), grid, tiles, hmin, hmax, gsd, thresholds,
                      Path(work_dir), crs.to_epsg(), _terrain_range(scene, hmin, hmax), transformer)
