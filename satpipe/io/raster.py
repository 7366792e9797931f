"""Raster reading and writing through rasterio, with checks and atomic writes.

Images carry their RPC in the GeoTIFF RPC tags; height maps, confidences and DSMs are
float32 with nodata written in the file.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import rasterio
from rasterio.enums import ColorInterp, Resampling
from rasterio.errors import NotGeoreferencedWarning, RasterioIOError
from rasterio.windows import Window

from satpipe.errors import InputError
from satpipe.io.atomic import atomic_path


#: GDAL block cache (MiB) while a stage streams rasters window by window. GDAL's default,
#: 5 % of the RAM, keeps every block read or written until the cache is full, so a stage
#: that reads whole images in strips would grow with the image size.
GDAL_CACHE_MB = 64


def limited_gdal_cache(mb: int = GDAL_CACHE_MB):
    """A rasterio.Env capping GDAL's block cache, so streaming a large raster keeps memory flat."""
    return rasterio.Env(GDAL_CACHEMAX=mb)


def open_raster(path: str | os.PathLike):
    """Open a raster for reading, turning every failure into one InputError naming the file."""
    path = Path(path)
    if not path.exists():
        raise InputError("file not found", path)
    if path.is_file() and path.stat().st_size == 0:
        raise InputError("file is empty (0 bytes)", path)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", NotGeoreferencedWarning)
            ds = rasterio.open(path)
    except RasterioIOError as exc:
        raise InputError(f"not a readable raster ({_short(exc)})", path) from None
    if ds.width <= 0 or ds.height <= 0 or ds.count <= 0:
        ds.close()
        raise InputError("raster has no pixels", path)
    return ds


def _short(exc: Exception) -> str:
    msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    return msg[:200]


def read_band(path: str | os.PathLike, window: tuple[int, int, int, int] | None = None,
              *, band: int = 1, dtype=None, boundless: bool = False, fill_value=0) -> np.ndarray:
    """Read one band, optionally a window (x, y, w, h), as a 2-D array.

    `boundless` reads windows that reach outside the image, filled with `fill_value`.
    """
    with open_raster(path) as ds:
        if band > ds.count:
            raise InputError(f"has {ds.count} band(s), band {band} was asked for", path)
        win = None if window is None else Window(*window)
        try:
            arr = ds.read(band, window=win, boundless=boundless, fill_value=fill_value)
        except (RasterioIOError, ValueError) as exc:
            raise InputError(f"pixels could not be read ({_short(exc)}): file truncated or corrupt?", path) from None
    return arr if dtype is None else arr.astype(dtype, copy=False)


def read_intensity(ds, window: Window | None = None, *, saturated: bool = False,
                   out_shape: tuple[int, int] | None = None, resampling=None) -> tuple[np.ndarray, np.ndarray]:
    """(h, w) float32 intensity of an open image (a window of it) and its (h, w) valid mask.

    out_shape (h, w) reads the window resampled to that size (rasterio `resampling`,
    nearest by default).
    One band: that band. Several (RGB, multispectral): the mean of the bands, so that no
    colour is favoured and the noise averages down; an alpha band is not a colour, and a
    pixel it gives 0 is invalid. A pixel is valid where every band is finite and not that
    band's nodata, and with `saturated`, below the maximum of an integer type in every band.
    Raises rasterio's errors as they come: callers name the file.
    """
    alpha = [i + 1 for i, ci in enumerate(ds.colorinterp) if ci == ColorInterp.alpha]
    bands = [b for b in range(1, ds.count + 1) if b not in alpha] or [1]
    size = {} if out_shape is None else {"out_shape": (len(bands), *out_shape),
                                         "resampling": resampling or Resampling.nearest}
    arr = ds.read(bands, window=window, **size)  # (n, h, w)
    valid = np.ones(arr.shape[1:], dtype=bool)
    for k, b in enumerate(bands):
        nodata = ds.nodatavals[b - 1]
        if nodata is not None and np.isfinite(nodata):
            valid &= arr[k] != nodata
    if saturated and np.issubdtype(arr.dtype, np.integer):
        valid &= (arr != np.iinfo(arr.dtype).max).all(axis=0)
    values = arr[0].astype(np.float32) if len(bands) == 1 else arr.mean(axis=0, dtype=np.float32)
    valid &= np.isfinite(values)
    if alpha and alpha[0] not in bands:
        alpha_size = {} if out_shape is None else {"out_shape": out_shape, "resampling": Resampling.nearest}
        valid &= ds.read(alpha[0], window=window, **alpha_size) != 0
    return values, valid


def read_image_intensity(path: str | os.PathLike, *, saturated: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """`read_intensity` of a whole image file, a read failure turned into one InputError naming it."""
    with open_raster(path) as ds:
        try:
            return read_intensity(ds, saturated=saturated)
        except (RasterioIOError, ValueError) as exc:
            raise InputError(f"pixels could not be read ({_short(exc)}): file truncated or corrupt?", path) from None


def read_nodata_masked(path: str | os.PathLike, window=None) -> np.ndarray:
    """Read band 1 as float32 with nodata (and NaN) turned into NaN."""
    with open_raster(path) as ds:
        win = None if window is None else Window(*window)
        try:
            arr = ds.read(1, window=win).astype(np.float32)
        except (RasterioIOError, ValueError) as exc:
            raise InputError(f"pixels could not be read ({_short(exc)})", path) from None
        nodata = ds.nodata
    if nodata is not None and not np.isnan(nodata):
        arr[arr == nodata] = np.nan
    return arr


def write_raster(path: str | os.PathLike, array: np.ndarray, *, rpc=None, crs=None, transform=None,
                 nodata: float | None = None, tags: dict[str, Any] | None = None,
                 band_descriptions: list[str] | None = None, cog: bool = False,
                 overwrite: bool = True, units: str | None = None) -> Path:
    """Write a GeoTIFF atomically.

    array: (H, W) or (B, H, W). rpc: an RPCModel (written in the RPC tags).
    cog: tiled, compressed, with overviews (a Cloud-Optimized layout).
    """
    from satpipe.io.rpc_formats import rpc_to_rasterio

    path = Path(path)
    arr = array[None] if array.ndim == 2 else array
    count, height, width = arr.shape
    profile: dict[str, Any] = dict(driver="GTiff", width=width, height=height, count=count, dtype=arr.dtype)
    if crs is not None:
        profile["crs"] = crs
    if transform is not None:
        profile["transform"] = transform
    if nodata is not None:
        profile["nodata"] = nodata
    if cog or width * height > 1 << 22:
        profile.update(tiled=True, blockxsize=256, blockysize=256)
    if cog:
        profile.update(compress="deflate", predictor=3 if np.issubdtype(arr.dtype, np.floating) else 2)
    with atomic_path(path, overwrite=overwrite) as tmp:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", NotGeoreferencedWarning)
            with rasterio.open(tmp, "w", **profile) as dst:
                dst.write(arr)
                if rpc is not None:
                    dst.rpcs = rpc_to_rasterio(rpc)
                if tags:
                    dst.update_tags(**{k: str(v) for k, v in tags.items()})
                if band_descriptions:
                    for i, d in enumerate(band_descriptions, start=1):
                        dst.set_band_description(i, d)
                if units:
                    for i in range(1, count + 1):
                        dst.set_band_unit(i, units)
                if cog:
                    factors = [f for f in (2, 4, 8, 16, 32) if min(width, height) // f >= 64]
                    if factors:
                        dst.build_overviews(factors, rasterio.enums.Resampling.average)
                        dst.update_tags(ns="rio_overview", resampling="average")
    return path
