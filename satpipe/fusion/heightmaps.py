"""Per-view height maps to fuse: where they are, checks on them, and windows read from them.

A height map is a float32 raster in its view's own pixel grid (same width and height as
the view), heights in WGS84 ellipsoidal metres, nodata (or NaN) where there is no height.
They come from the scene's products["heights"] (what `satpipe infer` writes) or from any
folder of `<view_id>.tif`; confidences likewise from products["confidence"] or a folder.
Where `satpipe infer` refined its heights it also lists the network's heights before the
refiner (products["unrefined_heights"]): fusion's filters may read those.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from satpipe.errors import InputError
from satpipe.io.raster import open_raster, read_nodata_masked

log = logging.getLogger(__name__)

#: rows per strip when scanning a height map for its statistics
_SCAN_ROWS = 512


@dataclass
class HeightMap:
    """One view's height map (and optional confidence map), checked, with its height range."""

    view_index: int
    view_id: str
    rpc: dict[str, Any]  # canonical RPC dict of the view
    path: Path
    width: int
    height: int
    hmin: float  # smallest valid height in the map
    hmax: float  # largest valid height in the map
    valid: int  # number of pixels with a height
    confidence_path: Path | None = None
    check_path: Path | None = None  # heights the consistency and outlier filters read instead

    def rpc_model(self):
        from satpipe.geometry.rpc import RPCModel

        return RPCModel.from_dict(self.rpc)

    def read(self, window: tuple[int, int, int, int]) -> "HeightWindow":
        """The window (x0, y0, w, h) of heights (and confidences), NaN where there is none."""
        x0, y0, w, h = window
        heights = read_nodata_masked(self.path, window).astype(np.float64)  # (h, w)
        confidence = check = None
        if self.confidence_path is not None:
            confidence = read_nodata_masked(self.confidence_path, window)  # (h, w) float32
        if self.check_path is not None:
            check = np.where(np.isfinite(heights), read_nodata_masked(self.check_path, window), np.nan)  # (h, w)
        return HeightWindow(self.view_index, self.rpc_model(), x0, y0, heights, confidence, check)


@dataclass
class HeightWindow:
    """A window of one view's height map, with the view's camera."""

    view_index: int
    rpc: Any  # RPCModel
    x0: int  # image column of heights[:, 0]
    y0: int  # image row of heights[0, :]
    heights: np.ndarray  # (h, w) float64, NaN = no height
    confidence: np.ndarray | None = None  # (h, w) float32, NaN = none
    check_heights: np.ndarray | None = None  # (h, w) float64: what the filters read, if not heights

    def for_checks(self) -> "HeightWindow":
        """This window with the heights the consistency test reads."""
        if self.check_heights is None:
            return self
        return HeightWindow(self.view_index, self.rpc, self.x0, self.y0, self.check_heights, self.confidence)

    def sample(self, col: np.ndarray, row: np.ndarray) -> np.ndarray:
        """Bilinear heights at image (col, row) (pixel-centre convention); NaN where invalid.

        Nodata-aware: neighbours without a height drop out and the others are reweighted,
        provided the valid neighbours carry at least half of the weight (the point is
        nearer valid pixels than empty ones); otherwise, and outside the window, NaN.
        """
        rows, cols = self.heights.shape
        u = np.asarray(col, dtype=np.float64) - self.x0
        v = np.asarray(row, dtype=np.float64) - self.y0
        out = np.full(u.shape, np.nan)
        ok = np.isfinite(u) & np.isfinite(v) & (u > -1) & (u < cols) & (v > -1) & (v < rows)
        u, v = u[ok], v[ok]
        i0 = np.floor(u).astype(np.int64)
        j0 = np.floor(v).astype(np.int64)
        fu = u - i0
        fv = v - j0
        total = np.zeros(u.shape)
        wsum = np.zeros(u.shape)
        for dj, wv in ((0, 1.0 - fv), (1, fv)):
            for di, wu in ((0, 1.0 - fu), (1, fu)):
                i = i0 + di
                j = j0 + dj
                inside = (i >= 0) & (i < cols) & (j >= 0) & (j < rows)
                value = np.full(u.shape, np.nan)
                value[inside] = self.heights[j[inside], i[inside]]
                w = wu * wv
                good = np.isfinite(value)
                total[good] += w[good] * value[good]
                wsum[good] += w[good]
        with np.errstate(invalid="ignore", divide="ignore"):
            sampled = np.where(wsum >= 0.5, total / wsum, np.nan)
        out[ok] = sampled
        return out


def _scan(path: Path, width: int, height: int) -> tuple[float, float, int]:
    """(min, max, count) of the valid heights of a map, read strip by strip."""
    hmin, hmax, count = math.inf, -math.inf, 0
    for y0 in range(0, height, _SCAN_ROWS):
        strip = read_nodata_masked(path, (0, y0, width, min(_SCAN_ROWS, height - y0)))
        good = np.isfinite(strip)
        n = int(good.sum())
        if n:
            hmin = min(hmin, float(strip[good].min()))
            hmax = max(hmax, float(strip[good].max()))
            count += n
    return hmin, hmax, count


def _check_size(path: Path, view, what: str) -> None:
    with open_raster(path) as ds:
        if (ds.width, ds.height) != (view.width, view.height):
            raise InputError(
                f"{what} is {ds.width}x{ds.height} pixels but view {view.id!r} is "
                f"{view.width}x{view.height}: height maps must be in their view's own geometry", path)


def _listed(scene, product: str, folder: str | Path | None) -> dict[str, Path]:
    """view id -> file, from a folder of <view_id>.tif or from the scene's product list."""
    if folder is not None:
        folder = Path(folder)
        if not folder.is_dir():
            raise InputError("height/confidence folder not found", folder)
        found = {v.id: folder / f"{v.id}.tif" for v in scene.views if (folder / f"{v.id}.tif").is_file()}
        strangers = sorted(p.stem for p in folder.glob("*.tif") if p.stem not in found)
        if strangers:
            log.warning("%s: ignoring %d file(s) that name no view of the scene: %s", folder, len(strangers),
                        ", ".join(strangers[:5]))
        return found
    entry = scene.products.get(product) if scene.products else None
    if not entry:
        return {}
    if not isinstance(entry, dict):
        raise InputError(f"products[{product!r}] must map view ids to files", scene.root)
    return {vid: scene.product_path(product, vid) for vid in entry if vid in scene.view_ids}


def open_height_maps(scene, heights_dir=None, confidence_dir=None, *, need_confidence: bool = False,
                     check_unrefined: bool = False) -> list[HeightMap]:
    """Find, check and scan the scene's height maps (one per view that has one).

    With check_unrefined, a view's products["unrefined_heights"] (when the scene lists it and
    the heights are the scene's own) becomes its map's check_path.

    Refuses: no height map at all, a map whose size differs from its view, a map with no
    valid height, and (with need_confidence) a view without its confidence map.
    """
    heights = _listed(scene, "heights", heights_dir)
    if not heights:
        if heights_dir is None:
            raise InputError("no height maps to fuse: the scene lists no products['heights'] "
                             "(run satpipe infer first, or give --heights DIR)", scene.root)
        raise InputError("no height maps here: expected <view_id>.tif for the scene's views "
                         f"({', '.join(scene.view_ids[:5])})", heights_dir)
    confidences = _listed(scene, "confidence", confidence_dir) if (need_confidence or confidence_dir) else {}
    checks = _listed(scene, "unrefined_heights", None) if check_unrefined and heights_dir is None else {}
    maps = []
    for index, view in enumerate(scene.views):
        if view.id not in heights:
            log.warning("view %s has no height map; it is used for nothing", view.id)
            continue
        path = heights[view.id]
        _check_size(path, view, "height map")
        conf = confidences.get(view.id)
        if need_confidence and conf is None:
            raise InputError(f"a confidence threshold was given but view {view.id!r} has no confidence map",
                             confidence_dir or scene.root)
        if conf is not None:
            _check_size(conf, view, "confidence map")
        check = checks.get(view.id)
        if check is not None:
            _check_size(check, view, "unrefined height map")
        hmin, hmax, count = _scan(path, view.width, view.height)
        if count == 0:
            raise InputError("height map has no valid height (all nodata)", path)
        maps.append(HeightMap(index, view.id, view.rpc, path, view.width, view.height, hmin, hmax, count, conf,
                              check))
    return maps
