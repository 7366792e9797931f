"""DSM rasters written window by window, then published as Cloud-Optimized GeoTIFFs.

A `StagedRaster` is a hidden tiled GeoTIFF beside the final file that takes one window at
a time (so memory holds one tile, never the whole DSM); `publish` copies it through GDAL's
COG driver (tiled, DEFLATE-compressed with a predictor, overviews) to a temporary name and
renames it into place, so the final file appears complete or not at all.
"""

from __future__ import annotations

import math
import os
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import rasterio
import rasterio.shutil
from rasterio.errors import RasterioIOError
from rasterio.windows import Window

from satpipe.errors import ResourceError
from satpipe.io.atomic import atomic_path

#: the COG's internal tile size (cells)
COG_BLOCK = 256
#: overviews stop once their larger side is at most this many cells
SMALLEST_OVERVIEW = 128


def overview_count(width: int, height: int) -> int:
    """Number of overview levels (each halves the size): at least one, until the larger side <= 128."""
    side = max(int(width), int(height))
    return max(1, math.ceil(math.log2(side / SMALLEST_OVERVIEW))) if side > SMALLEST_OVERVIEW else 1


class StagedRaster:
    """One band, written by windows into `.<name>.staging.tif`, published as a COG at `path`."""

    def __init__(self, path: str | os.PathLike, *, width: int, height: int, crs, transform, dtype,
                 nodata: float | None, units: str | None = None, description: str | None = None,
                 tags: dict[str, Any] | None = None, overview_resampling: str = "AVERAGE"):
        self.path = Path(path)
        self.staging = self.path.with_name(f".{self.path.name}.staging.tif")
        self.overview_resampling = overview_resampling
        self.width, self.height = int(width), int(height)
        profile = dict(driver="GTiff", width=self.width, height=self.height, count=1, dtype=dtype,
                       crs=crs, transform=transform, nodata=nodata, tiled=True, blockxsize=COG_BLOCK,
                       blockysize=COG_BLOCK, compress="deflate", zlevel=1, bigtiff="IF_SAFER")
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._ds = rasterio.open(self.staging, "w", **profile)
        except (RasterioIOError, OSError) as exc:
            raise ResourceError(f"cannot create a raster here ({exc})", self.staging) from None
        if units:
            self._ds.set_band_unit(1, units)
        if description:
            self._ds.set_band_description(1, description)
        if tags:
            self._ds.update_tags(**{k: str(v) for k, v in tags.items()})
        if nodata is not None:
            self._fill(nodata, dtype)

    def _fill(self, nodata: float, dtype) -> None:
        """Write nodata everywhere first, block row by block row, so unwritten cells are nodata."""
        for row0 in range(0, self.height, COG_BLOCK):
            rows = min(COG_BLOCK, self.height - row0)
            self._ds.write(np.full((rows, self.width), nodata, dtype=dtype), 1, window=Window(0, row0, self.width, rows))

    def write(self, array: np.ndarray, row0: int, col0: int) -> None:
        """Write a (rows, cols) block whose top-left cell is (row0, col0)."""
        rows, cols = array.shape
        try:
            self._ds.write(array.astype(self._ds.dtypes[0], copy=False), 1, window=Window(col0, row0, cols, rows))
        except (RasterioIOError, OSError) as exc:
            raise ResourceError(f"cannot write the raster ({exc})", self.staging) from None

    def publish(self, *, overwrite: bool = True) -> Path:
        """Copy the staging file as a COG to `path` (atomically) and remove the staging file."""
        self._ds.close()
        opts = dict(COMPRESS="DEFLATE", PREDICTOR="YES", BLOCKSIZE=str(COG_BLOCK), BIGTIFF="IF_SAFER",
                    OVERVIEWS="AUTO", OVERVIEW_COUNT=str(overview_count(self.width, self.height)),
                    OVERVIEW_RESAMPLING=self.overview_resampling, RESAMPLING=self.overview_resampling)
        try:
            with atomic_path(self.path, overwrite=overwrite) as tmp:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    rasterio.shutil.copy(self.staging, tmp, driver="COG", **opts)
        except RasterioIOError as exc:
            raise ResourceError(f"cannot write the Cloud-Optimized GeoTIFF ({exc})", self.path) from None
        finally:
            self.staging.unlink(missing_ok=True)
        return self.path

    def discard(self) -> None:
        """Drop the staging file (after a failure)."""
        if not self._ds.closed:
            self._ds.close()
        self.staging.unlink(missing_ok=True)
