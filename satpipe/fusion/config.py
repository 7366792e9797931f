"""Settings of the height-map fusion (`satpipe fuse-dsm`), with their defaults."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from satpipe.errors import ConfigError


@dataclass
class FuseDsmConfig:
    """How height maps become a DSM. Lengths in metres unless a name says cells or px."""

    #: folder of <view_id>.tif height maps; None: the scene's products["heights"]
    heights_dir: str | None = None
    #: folder of <view_id>.tif confidence maps; None: the scene's products["confidence"]
    confidence_dir: str | None = None
    #: DSM cell size (metres); None: the scene's GSD rounded to two significant digits
    resolution: float | None = None
    #: "auto" (UTM zone / UPS of the AOI centre) or an EPSG code such as "32631"
    crs: str = "auto"
    #: per-cell height: median, mean, max or gaussian (weighted mean of the neighbourhood)
    aggregate: Literal["median", "mean", "max", "gaussian"] = "median"
    gaussian_sigma_cells: float = 0.5
    gaussian_radius_cells: int = 1
    #: fill holes spanning at most this many cells (0: no filling)
    fill_holes: int = 0
    #: point cloud file: none, las, laz or ply
    points: Literal["none", "las", "laz", "ply"] = "none"
    #: other views a pixel must agree with; None: 1 (0 when there is a single view)
    min_views: int | None = None
    #: consistency: share of the other views holding a height where a pixel projects that must
    #: agree with it, on top of min_views (0.6: most of them, i.e. every one of two, two of
    #: three, three of four or five; 0: min_views alone; 1: every view that reaches it)
    min_view_share: float = 0.6
    #: consistency: largest round-trip reprojection error, in reference pixels
    max_reprojection_px: float = 1.0
    #: consistency: largest height difference, in multiples of the GSD
    max_height_diff_gsd: float = 3.0
    #: consistency: where `satpipe infer` refined the heights, test the network's heights before
    #: the refiner (products["unrefined_heights"]; sharpened edges one pixel apart would fail
    #: the round trip), and fuse the refined ones
    check_unrefined: bool = True
    #: drop pixels whose confidence is below this (None: no confidence filter)
    min_confidence: float | None = None
    #: point-cloud outlier removal (open3d): none, statistical, radius or both; the radius
    #: filter drops points with too few others near them (isolated heights, mostly at walls)
    outliers: Literal["none", "statistical", "radius", "both"] = "radius"
    outlier_neighbors: int = 16
    outlier_std_ratio: float = 2.0
    #: radius filter: neighbourhood radius in DSM cells and the neighbours it must hold
    outlier_radius_cells: float = 2.0
    outlier_min_points: int = 4
    #: DSM tile side in cells (peak memory follows it)
    tile_size: int = 512
    #: where tiles run: serial, local[:N] (Dask) or tcp://HOST:PORT
    scheduler: str = "serial"
    #: replace an existing result in the output folder
    overwrite: bool = False

    def validate(self) -> None:
        def need(ok: bool, key: str, what: str) -> None:
            if not ok:
                raise ConfigError(f"config key {key!r}: {what}, got {getattr(self, key)!r}")

        need(self.resolution is None or self.resolution > 0, "resolution", "must be > 0 metres")
        need(0.0 <= self.min_view_share <= 1.0, "min_view_share", "must be in [0, 1]")
        need(self.gaussian_sigma_cells > 0, "gaussian_sigma_cells", "must be > 0")
        need(0 <= self.gaussian_radius_cells <= 16, "gaussian_radius_cells", "must be in 0..16")
        need(0 <= self.fill_holes <= 1000, "fill_holes", "must be in 0..1000 cells")
        need(self.min_views is None or self.min_views >= 0, "min_views", "must be >= 0")
        need(self.max_reprojection_px > 0, "max_reprojection_px", "must be > 0")
        need(self.max_height_diff_gsd > 0, "max_height_diff_gsd", "must be > 0")
        need(self.outlier_neighbors >= 1, "outlier_neighbors", "must be >= 1")
        need(self.outlier_std_ratio > 0, "outlier_std_ratio", "must be > 0")
        need(self.outlier_radius_cells > 0, "outlier_radius_cells", "must be > 0")
        need(self.outlier_min_points >= 1, "outlier_min_points", "must be >= 1")
        need(16 <= self.tile_size <= 8192, "tile_size", "must be in 16..8192 cells")
