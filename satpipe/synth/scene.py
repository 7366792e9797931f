"""One synthetic scene folder: terrain, cameras, fitted RPCs, rendered views, ground truth.

    DIR/scene.json              satpipe.io.scene schema (written last)
    DIR/images/<id>.tif         uint16, RPC in the tags, no geotransform
    DIR/images/<id>.rpc         the same RPC as 170-line `KEY: value` text (with inverse
                                polynomials, no units: GDAL reads it as the image's RPC)
    DIR/gt/dsm.tif              float32 terrain over the AOI (UTM/UPS, ellipsoidal, NaN nodata)
    DIR/gt/heights/<id>.tif     float32 height seen by each pixel of the view (NaN nodata)
    DIR/gt/visible_views.tif    uint8 on the DSM grid: how many views see each cell, occlusions
                                included (satpipe.synth.visibility)
    DIR/config.toml             the resolved SceneConfig

The terrain grid reaches beyond the AOI far enough that every view's lines of sight, from
the top to the bottom of the height range, stay on it. Views are rendered with the
camera's fitted RPC; injected pointing errors change only the RPC that is written (the
truth goes to views[].extra["pointing_error"] and extra["true_rpc"]). Same config, same bytes.
"""

from __future__ import annotations

import datetime as dt
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pyproj import Transformer

from satpipe.config import save_config
from satpipe.errors import ConfigError, GeometryError
from satpipe.geometry.rpc import RPCModel
from satpipe.geometry.rpc_fit import fit_rpc, fit_rpc_to_camera
from satpipe.io.raster import write_raster
from satpipe.io.scene import Scene, View, save_scene
from satpipe.io.whu_tlc import write_rpc_file
from satpipe.synth.camera import PushbroomCamera, make_camera, orbit_through, pitch_time, view_angles
from satpipe.synth.noise import rng_for
from satpipe.synth.render import HeightGrid, RenderSettings, render_view
from satpipe.synth.visibility import visible_view_count

log = logging.getLogger(__name__)

#: attempts at growing the terrain until every view's rays stay on it
_MAX_TERRAIN_PASSES = 5


@dataclass
class SceneConfig:
    """Everything that defines a synthetic scene; defaults give a ZY-3-like tri-linear triplet."""

    preset: str = "hills"
    seed: int = 0
    size: int = 1024  # image width and height in pixels
    views: int = 3
    gsd: float = 2.1  # metres per pixel at the scene centre, every view
    camera: Literal["trilinear", "agile"] = "trilinear"
    pitch_deg: float = 22.0  # tri-linear: fore/aft look angle (views spread from +pitch to -pitch)
    cross_track_deg: float | None = None  # tri-linear: nadir-view zenith across track (default: seeded, 0-3)
    max_zenith_deg: float = 35.0  # agile: zeniths drawn in [5, max]
    min_zenith_deg: float = 5.0
    orbit_altitude_m: float | None = None  # default 505 km (tri-linear) / 694 km (agile)
    heading_deg: float = 190.0  # direction of flight (190: descending sun-synchronous)
    lon: float | None = None  # scene centre; default: a real place drawn for the preset
    lat: float | None = None
    sun_elevation_deg: float | None = None  # default drawn from the seed
    sun_azimuth_deg: float | None = None
    multi_date: bool | None = None  # agile views on different dates, each with its own sun (default: agile)
    terrain_cell: float | None = None  # terrain / GT DSM cell in metres (default: gsd)
    pointing_error_px: float = 0.0  # std of the per-view translation injected into the written RPC
    pointing_affine: float = 0.0  # std of the affine terms (pixels per pixel from the image centre)
    albedo_image: str | None = None  # a real image whose texture becomes the albedo
    albedo_gsd: float | None = None
    mtf_sigma_px: float = 0.6
    noise_dn: float = 2.0
    tile: int = 256  # rendering tile (pixels)
    rpc_grid: tuple[int, int, int] = (21, 21, 11)
    height_margin_m: float = 10.0  # added below and above the terrain's range

    def validate(self) -> None:
        from satpipe.synth.terrain import PRESETS

        if self.preset not in PRESETS:
            raise ConfigError(f"unknown preset {self.preset!r} (known: {', '.join(PRESETS)})")
        if not 16 <= self.size <= 20000:
            raise ConfigError(f"size must be in [16, 20000] pixels, got {self.size}")
        if not 1 <= self.views <= 20:
            raise ConfigError(f"views must be in [1, 20], got {self.views}")
        if not 0.05 <= self.gsd <= 50:
            raise ConfigError(f"gsd must be in [0.05, 50] metres, got {self.gsd}")
        if not 0 <= self.pitch_deg <= 40:
            raise ConfigError(f"pitch_deg must be in [0, 40], got {self.pitch_deg}")
        if not 0 <= self.min_zenith_deg <= self.max_zenith_deg <= 60:
            raise ConfigError("zenith range must satisfy 0 <= min_zenith_deg <= max_zenith_deg <= 60")
        if self.pointing_error_px < 0 or self.pointing_affine < 0:
            raise ConfigError("pointing errors must be non-negative")
        if self.terrain_cell is not None and not 0 < self.terrain_cell <= self.gsd:
            raise ConfigError(f"terrain_cell must be in (0, gsd], got {self.terrain_cell}")
        if self.sun_elevation_deg is not None and not 0 < self.sun_elevation_deg <= 90:
            raise ConfigError(f"sun_elevation_deg must be in (0, 90], got {self.sun_elevation_deg}")
        if self.tile < 16:
            raise ConfigError(f"tile must be at least 16 pixels, got {self.tile}")


@dataclass
class ViewSpec:
    """One view before rendering: its camera and acquisition."""

    id: str
    camera: PushbroomCamera
    time: dt.datetime
    sun_elevation: float
    sun_azimuth: float


@dataclass
class RenderedView:
    id: str
    image: np.ndarray  # (H, W) uint16
    seen_heights: np.ndarray  # (H, W) float32, NaN = none
    true_rpc: RPCModel
    written_rpc: RPCModel
    fit_report: dict[str, Any]
    angles: tuple[float, float]  # satellite zenith, azimuth at the scene centre
    spec: ViewSpec
    pointing_error: dict[str, Any] | None = None


@dataclass
class SyntheticScene:
    """A rendered scene in memory (before or after writing)."""

    config: SceneConfig
    terrain: Any  # satpipe.synth.terrain.Terrain
    aoi_window: tuple[int, int, int, int]  # terrain (row0, col0, rows, cols) of the AOI
    height_range: tuple[float, float]
    views: list[RenderedView] = field(default_factory=list)


# ----------------------------------------------------------------------------- drawing
def _sun(config: SceneConfig, lat: float, rng: np.random.Generator) -> tuple[float, float]:
    if abs(lat) > 66.5:
        elevation = rng.uniform(8.0, 25.0)
    else:
        elevation = rng.uniform(30.0, 65.0)
    azimuth = (rng.uniform(135.0, 165.0) if lat >= 0 else rng.uniform(15.0, 45.0))
    if config.sun_elevation_deg is not None:
        elevation = config.sun_elevation_deg
    if config.sun_azimuth_deg is not None:
        azimuth = config.sun_azimuth_deg
    return float(elevation), float(azimuth) % 360.0


def _base_time(seed: int, lon: float) -> dt.datetime:
    rng = rng_for(seed, "date")
    day = dt.date(2015, 1, 1) + dt.timedelta(days=int(rng.integers(0, 9 * 365)))
    local_hours = 10.5 + rng.uniform(-0.25, 0.25)  # a morning sun-synchronous pass
    utc = (local_hours - lon / 15.0) % 24.0
    return dt.datetime(day.year, day.month, day.day, tzinfo=dt.timezone.utc) + dt.timedelta(hours=utc)


def _view_specs(config: SceneConfig, lon: float, lat: float, href: float) -> list[ViewSpec]:
    """Cameras pointing at (lon, lat, href): a tri-linear pass or agile views."""
    rng = rng_for(config.seed, "views")
    base = _base_time(config.seed, lon)
    sun_el, sun_az = _sun(config, lat, rng_for(config.seed, "sun"))
    k = config.views
    if config.camera == "trilinear":
        altitude = config.orbit_altitude_m or 505e3
        cross = config.cross_track_deg if config.cross_track_deg is not None else float(rng.uniform(0.0, 3.0))
        side = config.heading_deg + (90.0 if rng.random() < 0.5 else -90.0)
        orbit = orbit_through(lon, lat, href, cross, side % 360.0, altitude=altitude, heading=config.heading_deg)
        pitches = [0.0] if k == 1 else list(np.linspace(config.pitch_deg, -config.pitch_deg, k))
        specs = []
        for i, p in enumerate(pitches):
            t = pitch_time(orbit, lon, lat, href, float(p))
            cam = make_camera(orbit, t, lon, lat, href, width=config.size, height=config.size, gsd=config.gsd)
            specs.append(ViewSpec(f"v{i}", cam, base + dt.timedelta(seconds=t), sun_el, sun_az))
        return specs
    altitude = config.orbit_altitude_m or 694e3
    multi_date = True if config.multi_date is None else config.multi_date
    specs = []
    for i in range(k):
        zenith = float(rng.uniform(config.min_zenith_deg, config.max_zenith_deg))
        azimuth = float(rng.uniform(0.0, 360.0))
        heading = config.heading_deg + float(rng.uniform(-8.0, 8.0))
        orbit = orbit_through(lon, lat, href, zenith, azimuth, altitude=altitude, heading=heading % 360.0)
        cam = make_camera(orbit, 0.0, lon, lat, href, width=config.size, height=config.size, gsd=config.gsd)
        if multi_date:
            time = base + dt.timedelta(days=int(rng.integers(0, 400)), minutes=float(rng.uniform(-20, 20)))
            el = float(np.clip(sun_el + rng.uniform(-12, 12), 8, 80)) if config.sun_elevation_deg is None else sun_el
            az = float(sun_az + rng.uniform(-25, 25)) % 360.0 if config.sun_azimuth_deg is None else sun_az
        else:
            time, el, az = base + dt.timedelta(seconds=float(rng.uniform(-60, 60))), sun_el, sun_az
        specs.append(ViewSpec(f"v{i}", cam, time, el, az))
    return specs


# ----------------------------------------------------------------------------- terrain
def _footprint_cells(rpc_or_cam, width: int, height: int, hlo: float, hhi: float, terrain) -> np.ndarray:
    """(N, 2) terrain (col, row) of the image border localized at the bottom and top heights."""
    n = 17
    edge = np.linspace(0, 1, n)
    cols = np.concatenate([edge * (width - 1), np.full(n, width - 1.0), edge * (width - 1), np.zeros(n)])
    rows = np.concatenate([np.zeros(n), edge * (height - 1), np.full(n, height - 1.0), edge * (height - 1)])
    to_grid = Transformer.from_crs("EPSG:4326", f"EPSG:{terrain.epsg}", always_xy=True)
    out = []
    for h in (hlo, hhi):
        lon, lat = rpc_or_cam.localization(cols, rows, np.full(cols.shape, h))
        e, nn = to_grid.transform(lon, lat)
        out.append(np.stack([(np.asarray(e) - terrain.x0) / terrain.cell, (terrain.y0 - np.asarray(nn)) / terrain.cell], 1))
    return np.concatenate(out)


def _height_range(terrain, margin: float) -> tuple[float, float]:
    return float(np.min(terrain.heights)) - margin, float(np.max(terrain.heights)) + margin


def build_terrain_and_views(config: SceneConfig):
    """Terrain grown until every view's rays stay on it; returns (terrain, specs, aoi_window, hrange)."""
    from satpipe.synth.terrain import make_terrain

    cell = config.terrain_cell or config.gsd
    aoi_cells = int(math.ceil(config.size * config.gsd / cell))
    margin = max(32, int(0.1 * aoi_cells))
    tan_max = math.tan(math.radians(max(config.max_zenith_deg if config.camera == "agile" else config.pitch_deg + 6, 5)))
    for _ in range(_MAX_TERRAIN_PASSES):
        side = aoi_cells + 2 * margin
        terrain = make_terrain(config.preset, config.seed, (side, side), cell, lon=config.lon, lat=config.lat)
        hlo, hhi = _height_range(terrain, config.height_margin_m)
        centre = terrain.heights[side // 2 - 2:side // 2 + 2, side // 2 - 2:side // 2 + 2]
        href = float(np.mean(centre))
        specs = _view_specs(config, terrain.lon, terrain.lat, href)
        lo_needed = 16  # cells kept between any ray and the grid's edge
        worst = -math.inf
        for spec in specs:
            cells = _footprint_cells(spec.camera, config.size, config.size, hlo, hhi, terrain)
            worst = max(worst, float(np.max(-cells)), float(np.max(cells - (side - 1))))
        if worst + lo_needed <= 0:
            row0 = (side - aoi_cells) // 2
            return terrain, specs, (row0, row0, aoi_cells, aoi_cells), (hlo, hhi)
        needed = margin + int(math.ceil(worst + lo_needed))
        margin = max(needed, int(margin + (hhi - hlo) * tan_max / cell * 0.25)) + 8
        log.debug("terrain too small for the views; growing the margin to %d cells", margin)
    raise GeometryError("could not make the terrain large enough for every view (relief too high for the views?)")


# --------------------------------------------------------------------------- pointing
def _pointing_error(config: SceneConfig, view_index: int, size: int) -> dict[str, Any] | None:
    if config.pointing_error_px == 0 and config.pointing_affine == 0:
        return None
    rng = rng_for(config.seed, "pointing", view_index)
    t = rng.normal(0.0, config.pointing_error_px, 2) if config.pointing_error_px > 0 else np.zeros(2)
    a = rng.normal(0.0, config.pointing_affine, (2, 2)) if config.pointing_affine > 0 else np.zeros((2, 2))
    centre = (size - 1) / 2
    return {"translation_px": [float(v) for v in t], "affine": [[float(v) for v in r] for r in a],
            "about": [centre, centre],
            "definition": "written (col, row) = true (col, row) + translation + affine @ (true - about)"}


def perturbed_rpc(rpc: RPCModel, error: dict[str, Any], width: int, height: int,
                  grid: tuple[int, int, int]) -> tuple[RPCModel, dict[str, Any]]:
    """Refit `rpc` so its projections move by the translation + affine of `error` (pixels)."""
    nc, nr, nh = grid
    hlo, hhi = rpc.alt_offset - rpc.alt_scale, rpc.alt_offset + rpc.alt_scale
    C, R, H = np.meshgrid(np.linspace(0, width - 1, nc), np.linspace(0, height - 1, nr),
                          np.linspace(hlo, hhi, nh), indexing="ij")
    C, R, H = C.ravel(), R.ravel(), H.ravel()
    lon, lat = rpc.localization(C, R, H)
    t = np.asarray(error["translation_px"])
    a = np.asarray(error["affine"])
    about = np.asarray(error["about"])
    d = np.stack([C - about[0], R - about[1]])
    c2 = C + t[0] + a[0] @ d
    r2 = R + t[1] + a[1] @ d
    return fit_rpc(lon, lat, H, c2, r2, width=width, height=height, with_inverse=True)


# ---------------------------------------------------------------------------- render
def make_scene(config: SceneConfig) -> SyntheticScene:
    """Build and render a scene in memory (see `write_scene` to put it on disk)."""
    from satpipe.synth.radiometry import make_albedo, sensor, shade

    terrain, specs, aoi_window, (hlo, hhi) = build_terrain_and_views(config)
    source = None
    if config.albedo_image is not None:
        from satpipe.io.raster import read_band

        source = read_band(config.albedo_image)
    albedo = make_albedo(terrain, config.seed, source_image=source, source_gsd=config.albedo_gsd)
    grid = HeightGrid.from_terrain(terrain)
    settings = RenderSettings(tile=config.tile)
    radiance_cache: dict[tuple[float, float], np.ndarray] = {}
    scene = SyntheticScene(config=config, terrain=terrain, aoi_window=aoi_window, height_range=(hlo, hhi))
    lon_c, lat_c = terrain.lon, terrain.lat
    href = float(np.mean(terrain.heights[aoi_window[0] + aoi_window[2] // 2, aoi_window[1] + aoi_window[3] // 2]))
    for i, spec in enumerate(specs):
        cam = spec.camera
        rpc, report = fit_rpc_to_camera(cam.projection, cam.localization, config.size, config.size, hlo, hhi,
                                        grid=config.rpc_grid, with_inverse=True)
        if report["check"]["max_px"] > 0.01:
            raise GeometryError(f"view {spec.id}: RPC fit error {report['check']['max_px']:.4f} px exceeds 0.01 px")
        key = (spec.sun_elevation, spec.sun_azimuth)
        if key not in radiance_cache:
            radiance_cache[key] = shade(terrain, albedo, *key)
        radiance, seen = render_view(rpc, config.size, config.size, grid, radiance_cache[key],
                                     settings=settings, height_range=(hlo, hhi))
        image = sensor(radiance, int(rng_for(config.seed, "sensor", i).integers(2**31)),
                       mtf_sigma_px=config.mtf_sigma_px, noise_dn=config.noise_dn)
        error = _pointing_error(config, i, config.size)
        written = rpc
        if error is not None:
            written, perturb_report = perturbed_rpc(rpc, error, config.size, config.size, config.rpc_grid)
            error["refit"] = perturb_report["control"]
        zen, az = view_angles(cam, lon_c, lat_c, href)
        scene.views.append(RenderedView(spec.id, image, seen, rpc, written, report, (zen, az), spec, error))
        log.info("view %s rendered: zenith %.1f, azimuth %.1f, RPC fit %.2e px", spec.id, zen, az,
                 report["check"]["max_px"])
    return scene


# ----------------------------------------------------------------------------- write
def _iso(t: dt.datetime) -> str:
    return t.astimezone(dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%f")[:-3] + "Z"


def aoi_polygon(terrain, window: tuple[int, int, int, int]) -> dict[str, Any]:
    """GeoJSON polygon (lon/lat) of the outer edges of a terrain window."""
    r0, c0, nr, nc = window
    e0 = terrain.x0 + (c0 - 0.5) * terrain.cell
    e1 = terrain.x0 + (c0 + nc - 0.5) * terrain.cell
    n0 = terrain.y0 - (r0 - 0.5) * terrain.cell
    n1 = terrain.y0 - (r0 + nr - 0.5) * terrain.cell
    to_ll = Transformer.from_crs(f"EPSG:{terrain.epsg}", "EPSG:4326", always_xy=True)
    lon, lat = to_ll.transform([e0, e1, e1, e0, e0], [n0, n0, n1, n1, n0])
    return {"type": "Polygon", "coordinates": [[[float(a), float(b)] for a, b in zip(lon, lat)]]}


def write_scene(scene: SyntheticScene, outdir: str | Path) -> Scene:
    """Write a rendered scene folder; scene.json last. Returns the saved Scene."""
    from rasterio.transform import Affine

    out = Path(outdir)
    cfg = scene.config
    terrain = scene.terrain
    r0, c0, nr, nc = scene.aoi_window
    dsm = terrain.heights[r0:r0 + nr, c0:c0 + nc].astype(np.float32)
    transform = terrain.transform @ Affine.translation(c0, r0)
    write_raster(out / "gt" / "dsm.tif", dsm, crs=f"EPSG:{terrain.epsg}", transform=transform,
                 nodata=float("nan"), units="metre", tags={"HEIGHT_REFERENCE": "WGS84 ellipsoid"})
    visible = visible_view_count(HeightGrid.from_terrain(terrain), scene.aoi_window,
                                 [(v.true_rpc, cfg.size, cfg.size) for v in scene.views],
                                 settings=RenderSettings(tile=cfg.tile), height_range=scene.height_range)
    write_raster(out / "gt" / "visible_views.tif", visible, crs=f"EPSG:{terrain.epsg}", transform=transform,
                 tags={"MEANING": "views that see the cell's true surface point (occlusions included)"})
    views, heights, rpc_files = [], {}, {}
    for v in scene.views:
        img_path = out / "images" / f"{v.id}.tif"
        t = v.spec.time
        write_raster(img_path, v.image, rpc=v.written_rpc,
                     tags={"TIFFTAG_DATETIME": t.astimezone(dt.timezone.utc).strftime("%Y:%m:%d %H:%M:%S")})
        write_rpc_file(out / "images" / f"{v.id}.rpc", v.written_rpc)
        write_raster(out / "gt" / "heights" / f"{v.id}.tif", v.seen_heights, nodata=float("nan"), units="metre")
        heights[v.id] = f"gt/heights/{v.id}.tif"
        rpc_files[v.id] = f"images/{v.id}.rpc"
        cam = v.spec.camera
        extra: dict[str, Any] = {
            "rpc_fit": v.fit_report,
            "camera": {"model": "pushbroom", "orbit": cam.orbit.kind, "orbit_radius_m": cam.orbit.radius,
                       "roll_deg": math.degrees(cam.roll), "pitch_deg": math.degrees(cam.pitch),
                       "ifov_rad": cam.ifov, "line_period_s": cam.line_period, "t_center_s": cam.t_center},
        }
        if v.pointing_error is not None:
            extra["pointing_error"] = v.pointing_error
            extra["true_rpc"] = v.true_rpc.to_dict()
        views.append(View(id=v.id, image=img_path, rpc=v.written_rpc.to_dict(), width=cfg.size, height=cfg.size,
                          acquisition_time=_iso(t), satellite_zenith=v.angles[0], satellite_azimuth=v.angles[1],
                          sun_elevation=v.spec.sun_elevation, sun_azimuth=v.spec.sun_azimuth, gsd=cfg.gsd,
                          extra=extra))
    save_config(cfg, out / "config.toml")
    info = {
        "generator": "satpipe synth",
        "terrain": {"preset": terrain.preset, "seed": terrain.seed, "cell_m": terrain.cell, "epsg": terrain.epsg,
                    "shape": list(terrain.heights.shape), "lon": terrain.lon, "lat": terrain.lat},
        "rpc_fit_max_px": max(v.fit_report["check"]["max_px"] for v in scene.views),
        "camera": cfg.camera,
    }
    result = Scene(views=views, aoi=aoi_polygon(terrain, scene.aoi_window), height_range=scene.height_range,
                   gsd=cfg.gsd, products={"gt_dsm": "gt/dsm.tif", "gt_visible_views": "gt/visible_views.tif",
                             "gt_heights": heights, "rpc_files": rpc_files},
                   info=info, root=out)
    save_scene(result, out)
    return result

