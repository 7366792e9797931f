"""Tiled inference: one reference view with its sources -> height and confidence rasters.

The reference image is cut into tiles of `tile` pixels overlapping by `overlap`. Each tile
keeps only its centre (the part nearer to it than to any neighbour), so every output pixel
comes from the tile where it sits farthest from a border, and is written straight into the
output GeoTIFF: memory depends on the tile size, the plane counts and the parallax (source
windows), never on the image size. Only the windows a tile needs are read: its reference
window and, per source, the window covering it over the scene's height range (one fixed
size per source, so CPU kernels are built once). Radiometry is normalised per window.
"""

from __future__ import annotations

import logging
import math
import warnings
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import rasterio
import torch
from rasterio.errors import NotGeoreferencedWarning, RasterioIOError
from rasterio.windows import Window

from satpipe.errors import GeometryError, InputError, ResourceError
from satpipe.geometry.rpc import RPCModel
from satpipe.geometry.rpc_torch import TorchRPC
from satpipe.io.raster import open_raster, read_intensity
from satpipe.mvs.allocator import hold_freed_memory, release_freed_memory
from satpipe.mvs.model import SIZE_MULTIPLE, TSSatMVSNet
from satpipe.mvs.radiometry import normalize_radiometry
from satpipe.mvs.slope import slope_direction, slope_map

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Tile:
    """A tile window (x0, y0, w, h) of the reference and the part of it that is kept."""

    x0: int
    y0: int
    w: int
    h: int
    keep: tuple[int, int, int, int]  # (x0, y0, w, h) in image pixels


def _axis_plan(length: int, tile: int, overlap: int) -> tuple[int, int]:
    """(tile size, tile count) along one axis.

    n tiles of size t overlapping by `overlap` cover n t - (n - 1) overlap pixels; n is the
    count nearest to what `tile` needs (rounding down from a quarter tile over), and t the
    smallest multiple of 16 for which n tiles cover the axis: between about 0.8 and 1.2
    times `tile`, with no tile spent on a sliver at the end.
    """
    if length <= tile:
        return min(tile, _round_up(length)), 1
    n = max(1, math.ceil((length - overlap) / (tile - overlap) - 0.25))
    return max(_round_up(math.ceil((length + (n - 1) * overlap) / n)), 2 * SIZE_MULTIPLE), n


def _axis_tiles(length: int, tile: int, n: int) -> list[tuple[int, int, int]]:
    """(start, keep_start, keep_end) of n tiles along one axis, the starts spread evenly."""
    if n == 1:
        return [(0, 0, length)]
    starts = [round(i * (length - tile) / (n - 1)) for i in range(n)]
    out = []
    for i, s in enumerate(starts):
        a = 0 if i == 0 else (s + starts[i - 1] + tile) // 2
        b = length if i == len(starts) - 1 else (starts[i + 1] + s + tile) // 2
        out.append((s, a, b))
    return out


def plan_tiles(width: int, height: int, tile: int, overlap: int) -> list[Tile]:
    """Tiles covering a width x height image; their kept parts partition it exactly.

    Tiles are about `tile` pixels square (see `_axis_plan`), or the side of the image
    (rounded up to a multiple of 16) where that is shorter; neighbours overlap by at least
    `overlap` pixels (at most half a tile), the starts spread evenly.
    """
    if tile % SIZE_MULTIPLE or tile < 2 * SIZE_MULTIPLE:
        raise InputError(f"tile size must be a multiple of {SIZE_MULTIPLE} and >= {2 * SIZE_MULTIPLE}, got {tile}")
    if not 0 <= overlap < tile:
        raise InputError(f"overlap must be in [0, tile), got {overlap}")
    overlap = min(overlap, tile // 2)
    (tw, nx), (th, ny) = _axis_plan(width, tile, overlap), _axis_plan(height, tile, overlap)
    xs = _axis_tiles(width, tw, nx)
    ys = _axis_tiles(height, th, ny)
    return [Tile(x, y, tw, th, (ka, kc, kb - ka, kd - kc)) for (y, kc, kd) in ys for (x, ka, kb) in xs]


def read_window(ds, x0: int, y0: int, w: int, h: int) -> tuple[np.ndarray, np.ndarray]:
    """Boundless float32 window of the image's intensity (`read_intensity`: band 1, or the mean
    of its bands) and its inside-the-image mask (nodata pixels excluded)."""
    ix0, iy0 = max(x0, 0), max(y0, 0)
    ix1, iy1 = min(x0 + w, ds.width), min(y0 + h, ds.height)
    out = np.zeros((h, w), np.float32)
    valid = np.zeros((h, w), bool)
    if ix1 > ix0 and iy1 > iy0:
        try:
            part, ok = read_intensity(ds, Window(ix0, iy0, ix1 - ix0, iy1 - iy0))
        except RasterioIOError:
            raise InputError("pixels could not be read: file truncated or corrupt?", ds.name) from None
        out[iy0 - y0:iy1 - y0, ix0 - x0:ix1 - x0] = np.where(ok, part, 0.0)
        valid[iy0 - y0:iy1 - y0, ix0 - x0:ix1 - x0] = ok
    return out, valid


def check_matchable(image: Path, strip_rows: int = 256) -> None:
    """Refuse an image stereo cannot match: no valid pixel (all NaN or nodata), or one constant value.

    Read in strips of `strip_rows` rows, so memory stays at a strip whatever the image size.
    """
    count, vmin, vmax = 0, math.inf, -math.inf
    with open_raster(image) as ds:
        for r0 in range(0, ds.height, strip_rows):
            try:
                strip, ok = read_intensity(ds, Window(0, r0, ds.width, min(strip_rows, ds.height - r0)))
            except RasterioIOError:
                raise InputError("pixels could not be read: file truncated or corrupt?", image) from None
            values = strip[ok]
            if values.size:
                count += values.size
                vmin, vmax = min(vmin, float(values.min())), max(vmax, float(values.max()))
    if count == 0:
        raise InputError("no valid pixel (all NaN or nodata): there is nothing to match", image)
    if vmax - vmin <= 1e-6 * max(abs(vmin), abs(vmax), 1.0):
        raise InputError(f"constant image (every valid pixel is {vmin:g}): there is no texture to match", image)


def _round_up(n: int) -> int:
    return int(math.ceil(n / SIZE_MULTIPLE) * SIZE_MULTIPLE)


def source_windows(ref_rpc: RPCModel, src_rpc: RPCModel, tiles: list[Tile], ranges: list[tuple[float, float]],
                   margin: int) -> list[tuple[int, int, int, int]]:
    """Per tile, the source window covering it over its height range, all of one size (multiple of 16)."""
    from satpipe.geometry.footprint import view_window

    raw = [view_window(ref_rpc, (t.x0, t.y0, t.w, t.h), src_rpc, lo, hi, margin) for t, (lo, hi) in zip(tiles, ranges)]
    W = _round_up(max(w for _, _, w, _ in raw))
    H = _round_up(max(h for _, _, _, h in raw))
    return [(x - (W - w) // 2, y - (H - h) // 2, W, H) for x, y, w, h in raw]


def tile_ranges(coarse: np.ndarray, factor: int, tiles: list[Tile], height_range: tuple[float, float],
                gsd: float) -> list[tuple[float, float]]:
    """Per tile, a height range from a coarse height map (pixel i <-> full-res pixel (i + 0.5) f - 0.5).

    The 2-98 % heights of the coarse pixels over the tile (and 2 around it), widened by a
    quarter of their spread plus 4 coarse pixels' worth of GSD, kept inside the scene's range
    and at least 16 GSD wide; the scene's range where the coarse map has nothing.
    """
    lo, hi = height_range
    out = []
    for t in tiles:
        y0 = max(t.y0 // factor - 2, 0)
        x0 = max(t.x0 // factor - 2, 0)
        win = coarse[y0:(t.y0 + t.h) // factor + 3, x0:(t.x0 + t.w) // factor + 3]
        vals = win[np.isfinite(win)]
        if vals.size < 16:
            out.append((lo, hi))
            continue
        q_lo, q_hi = np.percentile(vals, [2.0, 98.0])
        margin = 0.25 * (q_hi - q_lo) + 4 * factor * gsd
        t_lo, t_hi = max(lo, q_lo - margin), min(hi, q_hi + margin)
        if t_hi - t_lo < 16 * gsd:
            mid = 0.5 * (t_lo + t_hi)
            t_lo, t_hi = max(lo, mid - 8 * gsd), min(hi, mid + 8 * gsd)
        out.append((float(t_lo), float(t_hi)) if t_hi > t_lo else (lo, hi))
    return out


def write_decimated(view: "ViewInput", factor: int, path: Path, strip_rows: int = 64) -> "ViewInput":
    """A 1/factor image of a view (exact f x f block means, pixel-centre aligned) with its RPC.

    Read in strips of `strip_rows` output rows, so memory stays at a few strips.
    """
    from satpipe.io.raster import write_raster

    w, h = view.width // factor, view.height // factor
    arr = np.empty((h, w), np.float32)
    with open_raster(view.image) as ds:
        for r0 in range(0, h, strip_rows):
            rows = min(strip_rows, h - r0)
            try:
                strip, _ = read_intensity(ds, Window(0, r0 * factor, w * factor, rows * factor))
            except RasterioIOError:
                raise InputError("pixels could not be read: file truncated or corrupt?", view.image) from None
            arr[r0:r0 + rows] = strip.reshape(rows, factor, w, factor).mean(axis=(1, 3))
    rpc = view.rpc.scaled(factor)
    write_raster(path, arr, rpc=rpc)
    return ViewInput(view.id, path, rpc, w, h)


def overlapping_sources(ref_rpc: RPCModel, ref_size: tuple[int, int], sources: list[tuple[str, RPCModel, int, int]],
                        lo: float, hi: float) -> list[str]:
    """Ids of the sources whose image sees some of the reference image over [lo, hi]."""
    from satpipe.geometry.footprint import view_window, window_intersection

    keep = []
    for vid, rpc, w, h in sources:
        try:
            win = view_window(ref_rpc, (0, 0, ref_size[0], ref_size[1]), rpc, lo, hi, 0)
        except GeometryError:
            continue
        if window_intersection(win, w, h) is not None:
            keep.append(vid)
    return keep


def fuse_batchnorm(model: TSSatMVSNet) -> TSSatMVSNet:
    """Fold every (conv, BatchNorm) pair of an eval-mode model into one convolution (faster on CPU)."""
    from torch import nn
    from torch.nn.utils.fusion import fuse_conv_bn_eval

    for module in model.modules():
        if isinstance(module, nn.Sequential):
            items = list(module)
            for i in range(len(items) - 1):
                conv, bn = items[i], items[i + 1]
                if isinstance(bn, (nn.BatchNorm2d, nn.BatchNorm3d)) and isinstance(
                        conv, (nn.Conv2d, nn.Conv3d, nn.ConvTranspose3d)):
                    fused = fuse_conv_bn_eval(conv, bn, transpose=isinstance(conv, nn.ConvTranspose3d))
                    if fused.weight.ndim == 5:
                        fused = fused.to(memory_format=torch.channels_last_3d)
                    module[i] = fused
                    module[i + 1] = nn.Identity()
    return model


@dataclass
class ViewInput:
    """One view for inference: its image file and RPC."""

    id: str
    image: Path
    rpc: RPCModel
    width: int
    height: int


@dataclass
class ViewResult:
    heights: Path
    confidence: Path
    valid_fraction: float
    at_range_limit: float  # share of valid pixels whose likeliest first-stage plane is an outermost one
    tiles: int
    search_range_m: float  # mean height range the tiles searched
    seconds: float


def open_view_raster(stack: ExitStack, path: Path, width: int, height: int, dtype: str, nodata, rpc: RPCModel,
                     description: str, units: str | None):
    from satpipe.io.atomic import atomic_path
    from satpipe.io.rpc_formats import rpc_to_rasterio

    tmp = stack.enter_context(atomic_path(path))
    profile = dict(driver="GTiff", width=width, height=height, count=1, dtype=dtype, nodata=nodata,
                   tiled=True, blockxsize=256, blockysize=256, compress="deflate",
                   predictor=3 if dtype == "float32" else 2)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NotGeoreferencedWarning)
        ds = stack.enter_context(rasterio.open(tmp, "w", **profile))
    ds.rpcs = rpc_to_rasterio(rpc)
    ds.set_band_description(1, description)
    if units:
        ds.set_band_unit(1, units)
    return ds


def open_view_outputs(stack: ExitStack, ref: "ViewInput", heights: Path, confidence: Path, slope: Path | None,
                      slope_direction: Path | None) -> tuple:
    """The output rasters of a view (atomic, closed by `stack`): heights, confidence, and the slope
    and slope-direction maps or None where not asked."""
    def raster(path: Path | None, dtype: str, nodata, description: str, units: str | None):
        if path is None:
            return None
        return open_view_raster(stack, path, ref.width, ref.height, dtype, nodata, ref.rpc, description, units)

    return (raster(heights, "float32", float("nan"), "height (WGS84 ellipsoid)", "metre"),
            raster(confidence, "float32", float("nan"), "confidence (probability mass near the estimate)", None),
            raster(slope, "float32", float("nan"), "slope |max(3x3) - centre|", "metre"),
            raster(slope_direction, "uint8", 255, "slope direction code (0-8, 4 vertical)", None))


def infer_view(model: TSSatMVSNet, ref: ViewInput, sources: list[ViewInput], height_range: tuple[float, float],
               gsd: float, out_heights: Path, out_confidence: Path, *, tile: int = 512, overlap: int = 64,
               source_margin: int = 16, device: torch.device | str = "cpu", out_slope: Path | None = None,
               out_slope_direction: Path | None = None, coarse: tuple[np.ndarray, int, float] | None = None,
               progress: Callable[[int, int], None] | None = None, memory_limit_gib: float = 0.0,
               tile_workers: int = 1, worker_threads: int = 0) -> ViewResult:
    """Infer the reference view's heights tile by tile and write the rasters (atomically).

    coarse: (height map, factor, share at the range limits) of a coarse pass; each tile then
    searches the heights that map gives it (`tile_ranges`) instead of the whole range.
    tile_workers: tiles run through the network at once, each in its own thread on
    `worker_threads` torch threads (0: torch's setting). Windows are read and results
    written in this thread, in tile order, so at most tile_workers + 1 tiles are in hand.
    On CPU the tile is first checked against the memory available (capped by
    `memory_limit_gib` when > 0): a tile that would not fit is shrunk with a warning, and a
    ResourceError is raised when not even the smallest one fits; fewer workers run when
    that many tiles would not fit at once.
    """
    import time

    t_start = time.time()
    device = torch.device(device)
    lo, hi = float(height_range[0]), float(height_range[1])

    def plan(size: int):
        tiles = plan_tiles(ref.width, ref.height, size, overlap)
        ranges = (tile_ranges(coarse[0], coarse[1], tiles, (lo, hi), gsd) if coarse is not None
                  else [(lo, hi)] * len(tiles))
        return tiles, ranges, [source_windows(ref.rpc, s.rpc, tiles, ranges, source_margin) for s in sources]

    tiles, ranges, windows = plan(tile)
    workers = max(1, tile_workers) if device.type == "cpu" else 1
    if device.type == "cpu":
        (tiles, ranges, windows), workers = _fit_memory(tile, plan, (tiles, ranges, windows), model.config.planes,
                                                        memory_limit_gib, ref.image, workers)
    workers = min(workers, len(tiles))
    if device.type == "cpu":
        hold_freed_memory()  # each tile reuses what the one before freed; given back after the view
    g = torch.tensor([gsd], dtype=torch.float64, device=device)
    n_valid = n_limit = 0
    with ExitStack() as stack:
        ref_ds = stack.enter_context(open_raster(ref.image))
        src_ds = [stack.enter_context(open_raster(s.image)) for s in sources]
        for view, ds in zip([ref, *sources], [ref_ds, *src_ds]):
            if (ds.width, ds.height) != (view.width, view.height):
                raise InputError(f"image is {ds.width}x{ds.height} pixels but the scene gives view {view.id!r} "
                                 f"{view.width}x{view.height}: the scene.json does not match its images", view.image)
        out_h, out_c, out_s, out_d = open_view_outputs(stack, ref, out_heights, out_confidence, out_slope,
                                                       out_slope_direction)
        pool = ThreadPoolExecutor(workers, thread_name_prefix="satpipe-tile", initializer=_set_worker_threads,
                                  initargs=(worker_threads,))
        # on an error or an interrupt: drop the queued tiles, let the running ones finish
        stack.callback(pool.shutdown, wait=True, cancel_futures=True)
        pending: deque = deque()

        def write_tile(k: int, t: Tile, inside: np.ndarray, result: Future) -> None:
            nonlocal n_valid, n_limit
            res = result.result()
            ok = res["covered"] & inside & np.isfinite(res["height"])
            kx, ky, kw, kh = t.keep
            sl = (slice(ky - t.y0, ky - t.y0 + kh), slice(kx - t.x0, kx - t.x0 + kw))
            hk = np.where(ok, res["height"], np.nan)[sl].astype(np.float32)
            win = Window(kx, ky, kw, kh)
            out_h.write(hk, 1, window=win)
            out_c.write(np.where(ok, res["confidence"], np.nan)[sl].astype(np.float32), 1, window=win)
            if out_s is not None:
                out_s.write(np.where(ok, res["slope"], np.nan)[sl].astype(np.float32), 1, window=win)
            if out_d is not None:
                out_d.write(np.where(ok, res["slope_direction"], 255)[sl].astype(np.uint8), 1, window=win)
            valid = np.isfinite(hk)
            limit = res["at_limit"].repeat(4, axis=0).repeat(4, axis=1)[sl]
            n_valid += int(valid.sum())
            n_limit += int((limit & valid).sum())
            if progress is not None:
                progress(k + 1, len(tiles))

        for k, t in enumerate(tiles):
            img, inside = read_window(ref_ds, t.x0, t.y0, t.w, t.h)
            images, masks, rpcs = [normalize_radiometry(img, inside)], [inside], [ref.rpc.cropped(t.x0, t.y0)]
            for s, ds, wins in zip(sources, src_ds, windows):
                x0, y0, w, h = wins[k]
                simg, sin = read_window(ds, x0, y0, w, h)
                images.append(normalize_radiometry(simg, sin))
                masks.append(sin)
                rpcs.append(s.rpc.cropped(x0, y0))
            job = pool.submit(_forward_tile, model, images, masks, rpcs, ranges[k], g, device,
                              out_s is not None, out_d is not None)
            pending.append((k, t, inside, job))
            while len(pending) > workers:  # one tile read ahead while the workers run
                write_tile(*pending.popleft())
        while pending:
            write_tile(*pending.popleft())
    release_freed_memory()
    total = ref.width * ref.height
    # with a coarse pass, only it searched the scene's whole range
    limit_share = coarse[2] if coarse is not None else ((n_limit / n_valid) if n_valid else 0.0)
    return ViewResult(heights=out_heights, confidence=out_confidence, valid_fraction=n_valid / total,
                      at_range_limit=limit_share, tiles=len(tiles),
                      search_range_m=float(np.mean([b - a for a, b in ranges])), seconds=time.time() - t_start)


def _set_worker_threads(threads: int) -> None:
    if threads:
        torch.set_num_threads(threads)


def _forward_tile(model: TSSatMVSNet, images: list[np.ndarray], masks: list[np.ndarray], rpcs: list[RPCModel],
                  height_range: tuple[float, float], gsd: torch.Tensor, device: torch.device, slope: bool,
                  direction: bool) -> dict[str, np.ndarray]:
    """One tile through the network (in a worker thread): its maps as (h, w) arrays, at_limit (h/4, w/4)."""
    hr = torch.tensor([height_range], dtype=torch.float64, device=device)
    with torch.inference_mode():
        out = model([torch.from_numpy(i)[None, None].to(device) for i in images],
                    [TorchRPC.from_models(r, device) for r in rpcs], hr, gsd,
                    [torch.from_numpy(m.astype(np.float32))[None, None].to(device) for m in masks])
        res = {"height": out["height"][0, 0].cpu().numpy(), "confidence": out["confidence"][0, 0].float().cpu().numpy(),
               "covered": out["covered"][0, 0].cpu().numpy(), "at_limit": out["at_limit"][0, 0].cpu().numpy()}
        if slope:
            res["slope"] = slope_map(out["height"])[0, 0].cpu().numpy()
        if direction:
            res["slope_direction"] = slope_direction(out["height"])[0].cpu().numpy().astype(np.uint8)
    return res


def _fit_memory(tile: int, plan, planned, planes: list[int], memory_limit_gib: float, image: Path, workers: int):
    """(tile plan, workers): the plan `planned` for `tile` if one tile fits in memory, else the plan of a
    smaller tile; and as many of `workers` as can hold a tile each at once (at least one)."""
    from satpipe.mvs.memory import MIB, SAFETY, available_bytes, fit_tile, tile_peak_bytes

    plans = {tile: planned}

    def needed(size: int) -> float:
        if size not in plans:
            plans[size] = plan(size)
        tiles, _, windows = plans[size]
        return tile_peak_bytes(tiles[0].w, tiles[0].h, planes, [w[0][2] * w[0][3] for w in windows])

    fit = fit_tile(tile, needed, available_bytes(memory_limit_gib), path=image)
    if fit.shrunk_from is not None:
        log.warning("%s: a %d-pixel tile would need about %.0f MiB of the %.0f MiB available; using %d-pixel tiles "
                    "(about %.0f MiB)", image, tile, SAFETY * needed(tile) / MIB, fit.available_bytes / MIB,
                    fit.tile, fit.needed_bytes / MIB)
    fitting = max(1, min(workers, int(fit.available_bytes // fit.needed_bytes)))
    if fitting < workers:
        log.info("%s: %d tiles at once would need about %.0f MiB of the %.0f MiB available; running %d", image,
                 workers, workers * fit.needed_bytes / MIB, fit.available_bytes / MIB, fitting)
    return plans[fit.tile], fitting


def coarse_pass(model: TSSatMVSNet, ref: ViewInput, sources: list[ViewInput], height_range: tuple[float, float],
                gsd: float, factor: int, workdir: Path, *, tile: int = 512, device="cpu",
                memory_limit_gib: float = 0.0, tile_workers: int = 1,
                worker_threads: int = 0) -> tuple[np.ndarray, int, float] | None:
    """Heights of the reference at 1/factor resolution over the whole range (None if too small).

    Returns (coarse heights, factor, share of pixels at a limit of the range).

    The views are decimated by block means (their RPCs scaled to match), inferred as usual
    at factor times the GSD, and the coarse height map is read back: 1/factor^2 of the
    work of the full pass and of the memory of one image.
    """
    from satpipe.io.raster import read_nodata_masked

    if min(ref.width, ref.height) // factor < 2 * SIZE_MULTIPLE:
        return None
    workdir.mkdir(parents=True, exist_ok=True)
    small = [write_decimated(v, factor, workdir / f"{v.id}.tif") for v in [ref, *sources]]
    try:
        result = infer_view(model, small[0], small[1:], height_range, gsd * factor, workdir / "heights.tif",
                            workdir / "confidence.tif", tile=tile, overlap=32, device=device,
                            memory_limit_gib=memory_limit_gib, tile_workers=tile_workers,
                            worker_threads=worker_threads)
    except ResourceError as exc:  # name the user's image, not the decimated copy
        raise ResourceError(f"{exc.problem} (coarse pass at 1/{factor})", ref.image) from None
    return read_nodata_masked(result.heights), factor, result.at_range_limit


def describe(result: ViewResult) -> dict[str, Any]:
    return {"valid_fraction": round(result.valid_fraction, 4), "at_range_limit": round(result.at_range_limit, 4),
            "tiles": result.tiles, "search_range_m": round(result.search_range_m, 2),
            "seconds": round(result.seconds, 2)}
