"""Stage `crop`: cut every view to an area of interest, with exactly updated RPCs, into a scene folder.

For each view, the image window covering the AOI at every height of the scene's height
range (plus a margin) is read block by block (memory does not grow with the image) and
written to `images/<id>.tif` with the cropped RPC in its tags, plus `images/<id>.rpc`.
`scene.json` comes last. Without an AOI the scene is the ground two views or more see (at
the middle of the height range); without a height range or a DEM, the range is where the
views' sparse matches meet (satpipe.adjustment.height_prior). With `tile`, the AOI (in the
first view's pixel grid) is cut into overlapping tiles, one scene folder each, indexed by
`tiles.json`.
"""

from __future__ import annotations

import json
import logging
import math
import re
import statistics
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import rasterio
from rasterio.errors import NotGeoreferencedWarning, RasterioIOError
from rasterio.windows import Window as RioWindow

from satpipe import __version__
from satpipe.adjustment.height_prior import ViewPatch, matched_height_range
from satpipe.config import save_config
from satpipe.errors import ConfigError, GeometryError, InputError, SatpipeError
from satpipe.geometry.angles import ground_sampling_distance, incidence_angles
from satpipe.geometry.footprint import (
    Window,
    bbox_ring,
    densify_ring,
    footprint,
    image_window,
    polygon_area,
    ring_bounds,
    stereo_footprint,
    view_window,
    window_footprint,
    window_intersection,
)
from satpipe.geometry.rpc import RPCModel
from satpipe.io import rpc_formats
from satpipe.io.atomic import atomic_path, prepare_output_dir, write_json, write_text
from satpipe.io.raster import limited_gdal_cache, open_raster
from satpipe.io.scene import SCENE_FILE, Scene, View, save_scene

log = logging.getLogger(__name__)

TILES_FILE = "tiles.json"
#: ellipsoidal heights (m) of the Earth's surface, with room to spare; a range beyond is a unit or typing error
EARTH_HEIGHTS = (-1000.0, 10000.0)


@dataclass
class CropConfig:
    """Options of `satpipe crop`; at most one of bbox, geojson, window gives the AOI (none: the
    ground two views or more see)."""

    bbox: tuple[float, float, float, float] | None = None  # min_lon, min_lat, max_lon, max_lat
    geojson: str | None = None  # a GeoJSON file holding one lon/lat polygon
    window: tuple[int, int, int, int] | None = None  # x, y, w, h in the first image's pixels
    height_range: tuple[float, float] | None = None  # ellipsoidal metres; default from dem or RPCs
    dem: str | None = None  # GeoTIFF DEM (ellipsoidal heights) giving the height range over the AOI
    dem_margin: float = 50.0  # metres added below and above the DEM's min/max
    #: with neither: narrow the RPCs' height range to where the views' sparse matches meet
    heights_from_matches: bool = True
    margin: int = 16  # pixels added around each view's window
    skip_missing: bool = False  # drop views that do not see the AOI instead of failing
    overwrite: bool = False
    tile: int | None = None  # tile size in first-view pixels; one scene folder per tile
    overlap: int = 0  # pixels shared by neighbouring tiles
    block_bytes: int = 32 << 20  # pixel bytes per read/write block

    def validate(self) -> None:
        given = [name for name in ("bbox", "geojson", "window") if getattr(self, name) is not None]
        if len(given) > 1:
            raise ConfigError(f"give one of --bbox, --geojson, --window, not several "
                              f"(got {', '.join('--' + g for g in given)})")
        if self.height_range is not None and self.dem is not None:
            raise ConfigError("give --height-range or --dem, not both")
        if self.margin < 0:
            raise ConfigError(f"--margin must be >= 0 pixels, got {self.margin}")
        if self.dem_margin < 0:
            raise ConfigError(f"dem_margin must be >= 0 metres, got {self.dem_margin}")
        if self.tile is not None and self.tile <= 0:
            raise ConfigError(f"--tile must be a positive number of pixels, got {self.tile}")
        if self.overlap < 0 or (self.tile is not None and self.overlap >= self.tile):
            raise ConfigError(f"--overlap must be in [0, tile size), got {self.overlap}")
        if self.block_bytes <= 0:
            raise ConfigError(f"block_bytes must be positive, got {self.block_bytes}")


@dataclass
class SourceView:
    """An input image: its id (file stem), RPC, size and metadata."""

    id: str
    path: Path
    rpc: RPCModel
    width: int
    height: int
    acquisition_time: str | None


@dataclass
class AreaOfInterest:
    """The AOI as a lon/lat ring, or as a pixel window of the reference view."""

    ring: list[tuple[float, float]] | None = None
    ref_window: Window | None = None
    source: str = ""  # "bbox", "geojson", "window", "tile", "overlap" (none given)
    extra: dict[str, Any] = field(default_factory=dict)


# ----------------------------------------------------------------------- inputs
_SIDECAR_SUFFIXES = (".rpc", ".RPC", ".RPB", ".rpb", "_RPC.TXT", "_rpc.txt")


def _image_rpc(path: Path, tags: dict[str, str]) -> RPCModel:
    """The image's RPC: GeoTIFF/NITF RPC metadata (GDAL also reads .RPB/_RPC.TXT), else a sidecar file."""
    try:
        if tags:
            return RPCModel.from_dict(rpc_formats.from_gdal_metadata(tags, path))
        for suffix in _SIDECAR_SUFFIXES:
            sidecar = path.with_name(path.stem + suffix)
            if sidecar.is_file():
                return RPCModel.from_dict(rpc_formats.read_rpc_dict(sidecar))
    except InputError as exc:
        raise InputError(f"malformed RPC: {exc.problem}", exc.path or path) from None
    raise InputError("image has no RPC (no RPC tags and no .rpc/.RPB/_RPC.TXT beside it)", path)


_NITF_TIME = re.compile(r"^(\d{4})(\d{2})(\d{2})(\d{2})(\d{2})(\d{2})$")
_TIFF_TIME = re.compile(r"^(\d{4})[:\-](\d{2})[:\-](\d{2})[ T](\d{2}):(\d{2}):(\d{2}(?:\.\d+)?)")
_DATASET_ID_TIME = re.compile(r"DS_(?:PHR1[AB]|SPOT[67])_(\d{4})(\d{2})(\d{2})(\d{2})(\d{2})(\d{2})(\d)")
_IMD_TIME = re.compile(r"(?:firstLineTime|earliestAcqTime)\s*=\s*\"?(\d{4}-\d{2}-\d{2}T\d{2}:\d{2}:\d{2}(?:\.\d+)?)Z?")
_DIMAP_TIME = re.compile(
    r"<IMAGING_DATE>\s*(\d{4}-\d{2}-\d{2})\s*</IMAGING_DATE>\s*<IMAGING_TIME>\s*(\d{2}:\d{2}:\d{2}(?:\.\d+)?)Z?\s*</IMAGING_TIME>"
)


def _iso(y, mo, d, h, mi, s) -> str:
    return f"{y}-{mo}-{d}T{h}:{mi}:{s}Z"


def _sidecar_text(path: Path, suffixes: Sequence[str]) -> str | None:
    for suffix in suffixes:
        side = path.with_name(path.stem + suffix)
        if side.is_file():
            try:
                return side.read_text(encoding="utf-8", errors="replace")
            except OSError:
                return None
    return None


def acquisition_time(path: Path, tags: dict[str, str]) -> str | None:
    """Acquisition time (ISO 8601, UTC) from the image's metadata, or None where it has none.

    Looked for, in order: NITF IDATIM, an IMD or DIMAP file beside the image, a Pléiades/SPOT
    dataset identifier in the tags, and TIFFTAG_DATETIME (taken as UTC).
    """
    nitf = _NITF_TIME.match(str(tags.get("NITF_IDATIM", "")).strip())
    if nitf:
        return _iso(*nitf.groups())
    imd = _sidecar_text(path, (".IMD", ".imd"))
    if imd and (m := _IMD_TIME.search(imd)):
        return m.group(1) + "Z"
    dimap = _sidecar_text(path, (".XML", ".xml"))
    if dimap and (m := _DIMAP_TIME.search(dimap)):
        return f"{m.group(1)}T{m.group(2)}Z"
    for value in tags.values():
        if m := _DATASET_ID_TIME.search(str(value)):
            y, mo, d, h, mi, s, tenth = m.groups()
            return _iso(y, mo, d, h, mi, f"{s}.{tenth}")
    tiff = _TIFF_TIME.match(str(tags.get("TIFFTAG_DATETIME", "")).strip())
    if tiff:
        return _iso(*tiff.groups())
    return None


def open_sources(paths: Sequence[str | Path]) -> list[SourceView]:
    """Open every input image: readable, with an RPC, ids (file stems) unique."""
    if not paths:
        raise ConfigError("no input images given")
    sources: list[SourceView] = []
    seen: dict[str, Path] = {}
    for raw in paths:
        path = Path(raw)
        vid = path.stem
        if vid in seen:
            raise InputError(f"two inputs have the same file stem {vid!r} ({seen[vid]} and {path}); "
                             "view ids must be unique", path)
        seen[vid] = path
        with open_raster(path) as ds:
            rpc_tags = ds.tags(ns="RPC")
            tags = ds.tags()
            width, height = ds.width, ds.height
            if len(set(ds.dtypes)) != 1:
                raise InputError(f"bands have different data types ({', '.join(ds.dtypes)})", path)
        rpc = _image_rpc(path, rpc_tags)
        sources.append(SourceView(id=vid, path=path, rpc=rpc, width=width, height=height,
                                  acquisition_time=acquisition_time(path, tags)))
    return sources


def _check_ring(ring: list[tuple[float, float]], where) -> list[tuple[float, float]]:
    pts = np.asarray(ring, dtype=np.float64)
    if not np.all(np.isfinite(pts)):
        raise GeometryError("AOI has non-finite coordinates", where)
    if np.abs(pts[:, 1]).max() > 90.0:
        raise GeometryError("AOI latitude outside [-90, 90] (coordinates must be lon, lat)", where)
    if np.abs(np.diff(pts[:, 0])).max(initial=0.0) > 180.0:
        raise GeometryError("AOI crosses the antimeridian, which is not supported (split it at 180 degrees)", where)
    if abs(polygon_area(pts)) <= 1e-18:
        raise GeometryError("empty AOI: the polygon has zero area", where)
    return ring


def _polygon_rings(geom: Any, path: Path) -> list[list]:
    if not isinstance(geom, dict):
        raise InputError("GeoJSON geometry is not an object", path)
    kind = geom.get("type")
    if kind == "FeatureCollection":
        return [r for f in geom.get("features") or [] for r in _polygon_rings(f, path)]
    if kind == "Feature":
        return _polygon_rings(geom.get("geometry"), path)
    if kind == "Polygon":
        return [geom.get("coordinates", [None])[0]]
    if kind == "MultiPolygon":
        return [poly[0] for poly in geom.get("coordinates") or []]
    raise InputError(f"GeoJSON type {kind!r} is not a polygon (use Polygon, MultiPolygon or Features of them)", path)


def read_geojson_aoi(path: str | Path) -> list[tuple[float, float]]:
    """The one lon/lat polygon of a GeoJSON file, as a closed ring (outer boundary)."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError("GeoJSON file not found", path) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read the GeoJSON file ({exc})", path) from None
    except json.JSONDecodeError as exc:
        raise InputError(f"not valid JSON ({exc})", path) from None
    rings = _polygon_rings(data, path)
    if len(rings) != 1:
        raise InputError(f"GeoJSON holds {len(rings)} polygons; the AOI must be exactly one", path)
    try:
        ring = [(float(p[0]), float(p[1])) for p in rings[0]]
    except (TypeError, ValueError, IndexError):
        raise InputError("GeoJSON polygon coordinates are not [lon, lat] pairs", path) from None
    if len(ring) < 3:
        raise GeometryError("empty AOI: the polygon has fewer than 3 vertices", path)
    if ring[0] != ring[-1]:
        ring.append(ring[0])
    return _check_ring(ring, path)


def build_aoi(config: CropConfig) -> AreaOfInterest | None:
    """The AOI the config asks for (a ring, or a window of the reference view); None: none given."""
    if config.bbox is not None:
        min_lon, min_lat, max_lon, max_lat = config.bbox
        if not (min_lon < max_lon and min_lat < max_lat):
            raise GeometryError(f"empty AOI: bbox {tuple(config.bbox)} is inverted or has zero area "
                                "(expected MINLON MINLAT MAXLON MAXLAT; a box across the antimeridian, "
                                "MINLON > MAXLON, is not supported)")
        return AreaOfInterest(ring=_check_ring(bbox_ring(*config.bbox), None), source="bbox")
    if config.geojson is not None:
        return AreaOfInterest(ring=read_geojson_aoi(config.geojson), source="geojson")
    if config.window is None:
        return None
    x, y, w, h = config.window
    if w <= 0 or h <= 0:
        raise GeometryError(f"empty AOI: window {tuple(config.window)} has no pixels (expected X Y W H)")
    return AreaOfInterest(ref_window=(x, y, w, h), source="window")


def overlap_aoi(sources: list[SourceView], hrange: tuple[float, float], skip_missing: bool) -> AreaOfInterest:
    """No AOI given: the ground at least two views see at the middle of the height range.

    A view that shares ground with no other is an error, or with `skip_missing` dropped
    from `sources` (in place).
    """
    alt = 0.5 * (hrange[0] + hrange[1])
    ring, lonely = stereo_footprint([(s.rpc, s.width, s.height) for s in sources], alt)
    if lonely and not skip_missing:
        other = sources[lonely[0]]
        raise GeometryError(f"view {other.id!r} shares no ground with any other view at {alt:.0f} m "
                            "(use --skip-missing to drop it, or give an AOI)", other.path)
    for i in reversed(lonely):
        log.warning("view %r shares no ground with any other view; skipped", sources[i].id)
        del sources[i]
    if not ring:
        raise GeometryError(f"no two views share any ground at {alt:.0f} m: do the images cover the same place?",
                            sources[0].path if sources else None)
    lon0, lat0, lon1, lat1 = ring_bounds(ring)
    log.info("no AOI given: the ground two views or more see, lon %.5f..%.5f, lat %.5f..%.5f", lon0, lon1, lat0, lat1)
    return AreaOfInterest(ring=_check_ring(ring, sources[0].path), source="overlap")


# ----------------------------------------------------------------- height range
def _matched_height_range(sources: Sequence[SourceView], aoi: AreaOfInterest | None, rpc_range: tuple[float, float],
                          config: CropConfig) -> tuple[tuple[float, float], dict[str, Any]]:
    """The RPCs' height range narrowed to the heights the views' matches meet at, when they agree."""
    first = sources[0]
    lo, hi = rpc_range
    if aoi is None:
        wanted: Window = (0, 0, first.width, first.height)
    elif aoi.ref_window is not None:
        wanted = aoi.ref_window
    else:
        wanted = image_window(first.rpc, aoi.ring, lo, hi, config.margin)
    window = window_intersection(wanted, first.width, first.height)
    others = []
    if window is not None:
        for src in sources[1:]:
            seen = window_intersection(view_window(first.rpc, window, src.rpc, lo, hi, config.margin),
                                       src.width, src.height)
            if seen is not None:
                others.append(ViewPatch(src.path, src.rpc, seen))
    estimate = matched_height_range(ViewPatch(first.path, first.rpc, window), others, rpc_range) if others else None
    if estimate is None:
        log.warning("the views' matches give no height range: searching the RPCs' whole range [%.0f, %.0f] m "
                    "(give --height-range or --dem)", lo, hi)
        return rpc_range, {"height_range_from": "rpc"}
    log.info("height range from %d matches: [%.1f, %.1f] m (median %.1f m; the RPCs allow [%.0f, %.0f] m)",
             estimate.matches, estimate.low, estimate.high, estimate.median, lo, hi)
    return (estimate.low, estimate.high), {"height_range_from": "matches", "matches": estimate.matches,
                                           "matched_median_height": round(estimate.median, 3),
                                           "rpc_height_range": [float(lo), float(hi)]}


def rpc_height_range(sources: Sequence[SourceView]) -> tuple[float, float]:
    """The heights every view's RPC is fitted for (alt_offset ± alt_scale), intersected."""
    lo = max(s.rpc.alt_offset - abs(s.rpc.alt_scale) for s in sources)
    hi = min(s.rpc.alt_offset + abs(s.rpc.alt_scale) for s in sources)
    if lo < hi:
        return lo, hi
    lo = min(s.rpc.alt_offset - abs(s.rpc.alt_scale) for s in sources)
    hi = max(s.rpc.alt_offset + abs(s.rpc.alt_scale) for s in sources)
    log.warning("the RPCs' height ranges do not overlap; using their union [%.1f, %.1f] m", lo, hi)
    return lo, hi


def dem_height_range(dem: str | Path, ring, margin: float, block_rows: int = 512) -> tuple[float, float]:
    """Min and max of a DEM over the AOI ring, widened by `margin` metres; read block by block."""
    from rasterio.warp import transform as warp_transform

    dem = Path(dem)
    with limited_gdal_cache(), open_raster(dem) as ds:
        if ds.crs is None:
            raise InputError("DEM has no CRS: it must be a georeferenced GeoTIFF", dem)
        outline = densify_ring(ring, 16)
        xs, ys = warp_transform("EPSG:4326", ds.crs, outline[:, 0].tolist(), outline[:, 1].tolist())
        cols, rows = ~ds.transform @ (np.asarray(xs), np.asarray(ys))
        c0 = max(int(math.floor(np.min(cols))), 0)
        r0 = max(int(math.floor(np.min(rows))), 0)
        c1 = min(int(math.ceil(np.max(cols))), ds.width)
        r1 = min(int(math.ceil(np.max(rows))), ds.height)
        if c1 <= c0 or r1 <= r0:
            raise InputError("DEM does not cover the AOI", dem)
        nodata = ds.nodata
        lo, hi = math.inf, -math.inf
        for r in range(r0, r1, block_rows):
            try:
                block = ds.read(1, window=RioWindow(c0, r, c1 - c0, min(block_rows, r1 - r))).astype(np.float64)
            except (RasterioIOError, ValueError) as exc:
                raise InputError(f"DEM pixels could not be read ({exc})", dem) from None
            valid = np.isfinite(block)
            if nodata is not None and np.isfinite(nodata):
                valid &= block != nodata
            if valid.any():
                lo = min(lo, float(block[valid].min()))
                hi = max(hi, float(block[valid].max()))
    if not math.isfinite(lo):
        raise InputError("DEM has no valid heights over the AOI", dem)
    return lo - margin, hi + margin


# ------------------------------------------------------------------- writing
def rpc_text(rpc: RPCModel) -> str:
    """The RPC as 90-value `KEY: value` text (the WHU-TLC `.rpc` / GDAL `_RPC.TXT` layout).

    No units after the values: GDAL reads `images/<id>.rpc` as the RPC of `images/<id>.tif`
    (before its tags) and passes the values on as written, and rpcm (S2P) cannot parse
    "383.5 pixels".
    """
    scalars = [("LINE_OFF", rpc.row_offset), ("SAMP_OFF", rpc.col_offset),
               ("LAT_OFF", rpc.lat_offset), ("LONG_OFF", rpc.lon_offset),
               ("HEIGHT_OFF", rpc.alt_offset), ("LINE_SCALE", rpc.row_scale),
               ("SAMP_SCALE", rpc.col_scale), ("LAT_SCALE", rpc.lat_scale),
               ("LONG_SCALE", rpc.lon_scale), ("HEIGHT_SCALE", rpc.alt_scale)]
    lines = [f"{key}: {float(value)!r}" for key, value in scalars]
    for key, coeffs in (("LINE_NUM_COEFF", rpc.row_num), ("LINE_DEN_COEFF", rpc.row_den),
                        ("SAMP_NUM_COEFF", rpc.col_num), ("SAMP_DEN_COEFF", rpc.col_den)):
        lines += [f"{key}_{i}: {float(c)!r}" for i, c in enumerate(coeffs, start=1)]
    return "\n".join(lines) + "\n"


def write_rpc_file(path: Path, rpc: RPCModel) -> Path:
    """Write `path` as a 90-value `.rpc` text file, atomically."""
    return write_text(path, rpc_text(rpc))


def _rows_per_block(width: int, count: int, itemsize: int, block_bytes: int, tiled: bool) -> int:
    rows = max(1, block_bytes // max(1, width * count * itemsize))
    return max(256, rows // 256 * 256) if tiled else rows


def copy_window(src: Path, window: Window, dst: Path, rpc: RPCModel, tags: dict[str, str], block_bytes: int) -> Path:
    """Copy pixel window (x0, y0, w, h) of `src` to GeoTIFF `dst` block by block, with `rpc` in its tags.

    Native dtype and band count, nodata kept, no geotransform; written atomically.
    """
    x0, y0, w, h = window
    with limited_gdal_cache(), open_raster(src) as ds:
        tiled = w * h > 1 << 22
        profile: dict[str, Any] = dict(driver="GTiff", width=w, height=h, count=ds.count, dtype=ds.dtypes[0])
        if ds.nodata is not None:
            profile["nodata"] = ds.nodata
        if tiled:
            profile.update(tiled=True, blockxsize=256, blockysize=256, BIGTIFF="IF_SAFER")
        rows = _rows_per_block(w, ds.count, np.dtype(ds.dtypes[0]).itemsize, block_bytes, tiled)
        with atomic_path(dst) as tmp, warnings.catch_warnings():
            warnings.simplefilter("ignore", NotGeoreferencedWarning)
            with rasterio.open(tmp, "w", **profile) as out:
                for r in range(0, h, rows):
                    n = min(rows, h - r)
                    try:
                        block = ds.read(window=RioWindow(x0, y0 + r, w, n))  # (bands, n, w)
                    except (RasterioIOError, ValueError) as exc:
                        raise InputError(f"pixels could not be read ({str(exc)[:160]}): "
                                         "file truncated or corrupt?", src) from None
                    out.write(block, window=RioWindow(0, r, w, n))
                out.rpcs = rpc_formats.rpc_to_rasterio(rpc)
                out.update_tags(**tags)
    return dst


# -------------------------------------------------------------------- one scene
@dataclass
class _Planned:
    source: SourceView
    window: Window  # clipped to the image
    coverage: float  # fraction of the wanted window inside the image


def _plan_windows(sources: Sequence[SourceView], aoi: AreaOfInterest, hrange: tuple[float, float],
                  config: CropConfig) -> list[_Planned]:
    """Each view's crop window, or an error / a skip for views that do not see the AOI."""
    hmin, hmax = hrange
    planned: list[_Planned] = []
    ref = sources[0]
    for i, src in enumerate(sources):
        try:
            if aoi.ref_window is not None:
                wanted = aoi.ref_window if i == 0 else view_window(
                    ref.rpc, aoi.ref_window, src.rpc, hmin, hmax, config.margin)
            else:
                wanted = image_window(src.rpc, aoi.ring, hmin, hmax, config.margin)
        except GeometryError as exc:
            raise GeometryError(f"view {src.id!r}: {exc.problem}", src.path) from None
        clipped = window_intersection(wanted, src.width, src.height)
        if clipped is None:
            if i == 0 and aoi.ref_window is not None:
                raise GeometryError(f"window {tuple(wanted)} lies outside the first image "
                                    f"({src.width}x{src.height})", src.path)
            if config.skip_missing:
                log.warning("view %r does not see the AOI; skipped", src.id)
                continue
            raise GeometryError(f"the AOI lies outside view {src.id!r} (use --skip-missing to drop it)", src.path)
        coverage = (clipped[2] * clipped[3]) / (wanted[2] * wanted[3])
        by_design = "overlap" in (aoi.source, aoi.extra.get("aoi_of_region"))  # the views' ground, cut to them
        if coverage < 1.0 and not by_design:
            log.warning("view %r covers only %.1f%% of the AOI window (%dx%d of %dx%d px)", src.id,
                        math.floor(1000 * coverage) / 10, clipped[2], clipped[3], wanted[2], wanted[3])
        planned.append(_Planned(src, clipped, coverage))
    if not planned:
        raise GeometryError("the AOI lies outside every view")
    if len(planned) < 2:
        log.warning("only one view sees the AOI: the scene cannot be used for stereo")
    return planned


def _aoi_ring(aoi: AreaOfInterest, ref: SourceView, hrange: tuple[float, float]) -> list[tuple[float, float]]:
    if aoi.ring is not None:
        return list(aoi.ring)
    return window_footprint(ref.rpc, aoi.ref_window, 0.5 * (hrange[0] + hrange[1]), points_per_edge=4)


def crop_scene(sources: Sequence[SourceView], aoi: AreaOfInterest, hrange: tuple[float, float],
               outdir: Path, config: CropConfig, info: dict[str, Any]) -> Scene:
    """Crop the views to one AOI and write a complete scene folder (scene.json last)."""
    planned = _plan_windows(sources, aoi, hrange, config)
    outdir = prepare_output_dir(outdir, overwrite=config.overwrite)
    ring = _aoi_ring(aoi, sources[0], hrange)
    lon0, lat0, lon1, lat1 = ring_bounds(ring)
    centre = (0.5 * (lon0 + lon1), 0.5 * (lat0 + lat1), 0.5 * (hrange[0] + hrange[1]))
    views: list[View] = []
    images: dict[str, str] = {}
    rpc_files: dict[str, str] = {}
    for p in planned:
        src = p.source
        x0, y0, w, h = p.window
        rpc = src.rpc.cropped(x0, y0)
        tif = outdir / "images" / f"{src.id}.tif"
        tags = {"SATPIPE_SOURCE": str(src.path), "SATPIPE_CROP_WINDOW": f"{x0} {y0} {w} {h}"}
        if src.acquisition_time:
            tags["ACQUISITION_DATETIME"] = src.acquisition_time
        copy_window(src.path, p.window, tif, rpc, tags, config.block_bytes)
        write_rpc_file(outdir / "images" / f"{src.id}.rpc", rpc)
        zenith, azimuth = incidence_angles(rpc, *centre)
        gsd = ground_sampling_distance(rpc, *centre)
        views.append(View(id=src.id, image=tif, rpc=rpc.to_dict(), width=w, height=h,
                          acquisition_time=src.acquisition_time, satellite_zenith=float(zenith),
                          satellite_azimuth=float(azimuth), gsd=float(gsd),
                          extra={"source": str(src.path.resolve()), "window": [x0, y0, w, h],
                                 "coverage": round(p.coverage, 6)}))
        images[src.id] = f"images/{src.id}.tif"
        rpc_files[src.id] = f"images/{src.id}.rpc"
    scene = Scene(
        views=views,
        aoi={"type": "Polygon", "coordinates": [[[float(x), float(y)] for x, y in ring]]},
        height_range=(float(hrange[0]), float(hrange[1])),
        gsd=float(statistics.median(v.gsd for v in views)),
        products={"images": images, "rpc": rpc_files},
        info={"crop": {**info, "aoi_from": aoi.source, **aoi.extra, "margin_px": config.margin,
                       "satpipe_version": __version__}},
    )
    save_config(config, outdir / "config.toml")
    save_scene(scene, outdir)
    log.info("cropped %d view(s) into %s", len(views), outdir)
    return scene


# ---------------------------------------------------------------------- tiling
def tile_grid(window: Window, size: int, overlap: int) -> list[tuple[int, int, Window]]:
    """(row, col, window) tiles of `size` pixels covering `window`, neighbours sharing `overlap`.

    The last tile of a row or column is moved back to end on the window's edge, so all tiles
    have the full size unless the window is smaller than one tile.
    """
    x0, y0, w, h = window
    step = size - overlap

    def starts(origin: int, length: int) -> list[int]:
        if length <= size:
            return [origin]
        out = list(range(origin, origin + length - size, step))
        return out + [origin + length - size]

    xs, ys = starts(x0, w), starts(y0, h)
    return [(r, c, (x, y, min(size, w), min(size, h))) for r, y in enumerate(ys) for c, x in enumerate(xs)]


def _tiled(sources: list[SourceView], aoi: AreaOfInterest, hrange, outdir: Path, config: CropConfig,
           info: dict[str, Any]) -> list[Scene]:
    if aoi.ref_window is not None:
        region = window_intersection(aoi.ref_window, sources[0].width, sources[0].height)
        if region is None:
            raise GeometryError(f"window {tuple(aoi.ref_window)} lies outside the first image", sources[0].path)
    else:
        ref = _plan_windows(sources, aoi, hrange, config)[0]
        # tiles are cut in the grid of the first view that sees the AOI
        sources = [ref.source] + [s for s in sources if s is not ref.source]
        region = ref.window
    outdir = prepare_output_dir(outdir, overwrite=config.overwrite, marker=TILES_FILE)
    if config.overwrite:
        for stale in outdir.glob(f"tile_*/{SCENE_FILE}"):
            stale.unlink()
    scenes, index = [], []
    for r, c, win in tile_grid(region, config.tile, config.overlap):
        name = f"tile_{r}_{c}"
        tile_aoi = AreaOfInterest(ref_window=win, source="tile",
                                  extra={"tile": [r, c], "region": list(region), "aoi_of_region": aoi.source})
        scenes.append(crop_scene(sources, tile_aoi, hrange, outdir / name, config, info))
        index.append({"id": name, "row": r, "col": c, "window": list(win), "scene": f"{name}/{SCENE_FILE}"})
    save_config(config, outdir / "config.toml")
    write_json(outdir / TILES_FILE, {"schema": "satpipe.tiles", "version": 1, "reference_view": sources[0].id,
                                     "region": list(region), "tile": config.tile, "overlap": config.overlap,
                                     "tiles": index})
    return scenes


# ------------------------------------------------------------------------ stage
def run_crop(inputs: Sequence[str | Path], outdir: str | Path, config: CropConfig | None = None) -> Scene | list[Scene]:
    """Crop `inputs` (images with RPCs) to the config's AOI into scene folder `outdir`.

    Returns the Scene; with `config.tile`, the list of tile Scenes (folders
    `outdir/tile_<r>_<c>/`, indexed by `outdir/tiles.json`).
    """
    config = config or CropConfig()
    config.validate()
    outdir = Path(outdir)
    aoi = build_aoi(config)
    sources = open_sources(inputs)
    if config.height_range is not None:
        hrange = (float(config.height_range[0]), float(config.height_range[1]))
        if not (math.isfinite(hrange[0]) and math.isfinite(hrange[1])) or hrange[0] >= hrange[1]:
            raise GeometryError(f"height range {hrange} is empty or inverted (expected MIN MAX, MIN < MAX)")
        info = {"height_range_from": "user"}
    elif config.dem is not None:
        first = sources[0]
        if aoi is None:
            rough = footprint(first.rpc, first.width, first.height, first.rpc.alt_offset, points_per_edge=4)
        else:
            rough = aoi.ring or window_footprint(first.rpc, aoi.ref_window, first.rpc.alt_offset, points_per_edge=4)
        hrange = dem_height_range(config.dem, rough, config.dem_margin)
        info = {"height_range_from": "dem", "dem": str(Path(config.dem).resolve()), "dem_margin_m": config.dem_margin}
    else:
        hrange = rpc_height_range(sources)
        info = {"height_range_from": "rpc"}
        if config.heights_from_matches and len(sources) > 1:
            hrange, info = _matched_height_range(sources, aoi, hrange, config)
    on_earth = EARTH_HEIGHTS[0] <= hrange[0] and hrange[1] <= EARTH_HEIGHTS[1]
    if info["height_range_from"] in ("user", "dem") and not on_earth:
        raise GeometryError(f"height range [{hrange[0]:g}, {hrange[1]:g}] m (from the {info['height_range_from']}) "
                            f"reaches beyond the Earth's surface heights [{EARTH_HEIGHTS[0]:g}, {EARTH_HEIGHTS[1]:g}] "
                            "m (ellipsoidal): a unit (feet?) or typing error", config.dem)
    if aoi is None:
        aoi = overlap_aoi(sources, hrange, config.skip_missing)
    try:
        if config.tile is not None:
            return _tiled(sources, aoi, hrange, outdir, config, info)
        return crop_scene(sources, aoi, hrange, outdir, config, info)
    except SatpipeError:
        raise
    except (RasterioIOError, OSError) as exc:
        raise InputError(f"crop failed while writing ({exc})", outdir) from None
