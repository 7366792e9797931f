"""The terrain's height range from sparse matches, for scenes whose only prior is the RPCs.

An RPC is fitted for a kilometre or more of heights, the terrain of a scene spans tens or
hundreds of metres. Searched over the RPCs' range, tie-point matching guided by the
geometry finds little (the epipolar segments are hundreds of pixels long) and a footprint
taken at the range's middle lies hundreds of metres off the ground. So without a DEM or a
range from the user, the crop asks the images: SIFT keypoints of the first view and of each
other one (views read decimated to at most `max_side` pixels), matched by descriptor alone
(Lowe's ratio test, mutual best), each match intersected through the RPCs (the height along
the first view's ray at which the other view sees its keypoint) and kept when its offset
across the epipolar curve is the pair's common one (the relative pointing error). The
matched heights' 0.5-99.5 % range, widened on each side by its span and at least 50 m, is
the scene's: keypoints are sparse on the extremes (a narrow gorge's floor is hidden from the
tilted views, roofs are smooth), and a range too wide costs little (inference's coarse pass
narrows each tile's), one too narrow loses the terrain outside it.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from rasterio.enums import Resampling
from rasterio.windows import Window as RioWindow

from satpipe.adjustment.tiepoints import to_uint8
from satpipe.errors import InputError
from satpipe.io.raster import open_raster, read_intensity

log = logging.getLogger(__name__)

Window = tuple[int, int, int, int]  # x, y, w, h


@dataclass
class ViewPatch:
    """A view's image window to match in: the file, its RPC, the window in its pixels."""

    path: Path
    rpc: object
    window: Window


@dataclass
class HeightEstimate:
    """Heights (m) where the views' matches meet, and what they rest on."""

    low: float  # the range to search: the 0.5 % height less the margin
    high: float  # the 99.5 % height plus the margin
    median: float
    matches: int  # matches kept over all pairs


@dataclass
class _Decimated:
    image: np.ndarray  # (h, w) uint8
    valid: np.ndarray  # (h, w) uint8
    scale: tuple[float, float]  # full-resolution pixels per decimated pixel along (x, y)
    x0: int
    y0: int

    @property
    def factor(self) -> float:
        return max(self.scale)

    def to_full(self, xy: np.ndarray) -> np.ndarray:
        """(N, 2) decimated pixel centres -> (N, 2) full-resolution image (col, row)."""
        return (xy + 0.5) * np.asarray(self.scale) - 0.5 + [self.x0, self.y0]


def _read(patch: ViewPatch, max_side: int) -> _Decimated:
    x0, y0, w, h = patch.window
    factor = max(1.0, max(w, h) / max_side)
    shape = (max(1, round(h / factor)), max(1, round(w / factor)))
    with open_raster(patch.path) as ds:
        try:
            values, valid = read_intensity(ds, RioWindow(x0, y0, w, h), out_shape=shape,
                                           resampling=Resampling.average)
        except (OSError, ValueError) as exc:
            raise InputError(f"pixels could not be read ({exc})", patch.path) from None
    return _Decimated(to_uint8(np.where(valid, values, np.nan), (1.0, 99.0)), valid.astype(np.uint8),
                      (w / shape[1], h / shape[0]), x0, y0)


def _keypoints(view: _Decimated, max_keypoints: int, tile: int = 768, margin: int = 32
               ) -> tuple[np.ndarray, np.ndarray]:
    """SIFT keypoints and descriptors, detected tile by tile: OpenCV's SIFT doubles the image
    first, and the scale space of a whole 2048-px view would take a gigabyte."""
    h, w = view.image.shape
    mask = cv2.erode(view.valid, np.ones((9, 9), np.uint8))
    n_tiles = math.ceil(h / tile) * math.ceil(w / tile)
    sift = cv2.SIFT_create(nfeatures=max(1, max_keypoints // n_tiles), contrastThreshold=0.02)
    xy_parts, desc_parts = [], []
    for y0 in range(0, h, tile):
        for x0 in range(0, w, tile):
            ys = slice(max(0, y0 - margin), min(h, y0 + tile + margin))
            xs = slice(max(0, x0 - margin), min(w, x0 + tile + margin))
            kps, desc = sift.detectAndCompute(view.image[ys, xs], mask[ys, xs])
            if desc is None or not kps:
                continue
            xy = np.array([k.pt for k in kps], dtype=np.float64) + [xs.start, ys.start]
            core = (xy[:, 0] >= x0) & (xy[:, 0] < x0 + tile) & (xy[:, 1] >= y0) & (xy[:, 1] < y0 + tile)
            xy_parts.append(xy[core])
            desc_parts.append(desc[core].astype(np.float32))
    if not xy_parts:
        return np.zeros((0, 2)), np.zeros((0, 128), np.float32)
    return np.concatenate(xy_parts), np.concatenate(desc_parts)


def _mutual_matches(desc_a: np.ndarray, desc_b: np.ndarray, ratio: float) -> tuple[np.ndarray, np.ndarray]:
    if len(desc_a) < 2 or len(desc_b) < 2:
        return np.zeros(0, int), np.zeros(0, int)
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    ab = matcher.knnMatch(desc_a, desc_b, k=2)
    ba = matcher.knnMatch(desc_b, desc_a, k=1)
    back = np.array([m[0].trainIdx if m else -1 for m in ba])
    ia, ib = [], []
    for i, pair in enumerate(ab):
        if len(pair) == 2 and pair[0].distance < ratio * pair[1].distance and back[pair[0].trainIdx] == i:
            ia.append(i)
            ib.append(pair[0].trainIdx)
    return np.array(ia, dtype=int), np.array(ib, dtype=int)


def intersect_heights(rpc_a, rpc_b, pa: np.ndarray, pb: np.ndarray, h_lo: float, h_hi: float,
                      iterations: int = 3) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Heights of matches (pa in view a, pb in view b; (N, 2) col, row) and their epipolar offsets.

    Along view a's ray, view b's image of the ray is a nearly straight curve; the height is
    where pb projects onto it (secant steps on the local tangent, starting from the chord of
    [h_lo, h_hi]), the offset pb's signed distance across it (px of view b). Returns (N,)
    heights, (N,) offsets and (N,) metres of height per pixel along the curve.
    """
    def image_in_b(h: np.ndarray) -> np.ndarray:
        lon, lat = rpc_a.localization(pa[:, 0], pa[:, 1], h, on_fail="nan")
        return np.stack(rpc_b.projection(lon, lat, h), axis=-1)  # (N, 2)

    n = len(pa)
    lo, hi = np.full(n, float(h_lo)), np.full(n, float(h_hi))
    across = np.full(n, np.nan)
    m_per_px = np.full(n, np.nan)
    h = 0.5 * (lo + hi)
    for _ in range(iterations):
        p_lo, p_hi = image_in_b(lo), image_in_b(hi)
        e = p_hi - p_lo
        length = np.linalg.norm(e, axis=1)
        ok = np.isfinite(length) & (length > 1e-9)
        length = np.where(ok, length, 1.0)
        unit = e / length[:, None]
        t = np.sum((pb - p_lo) * unit, axis=1) / length  # 0..1 along [lo, hi]
        h = np.where(ok, lo + t * (hi - lo), np.nan)
        across = np.where(ok, unit[:, 0] * (pb[:, 1] - p_lo[:, 1]) - unit[:, 1] * (pb[:, 0] - p_lo[:, 0]), np.nan)
        m_per_px = np.where(ok, (hi - lo) / length, np.nan)
        half = np.maximum(0.05 * (hi - lo), 1.0)  # the next chord: a tenth of this one around h
        lo, hi = np.nan_to_num(h - half, nan=h_lo), np.nan_to_num(h + half, nan=h_hi)
    return h, across, m_per_px


def matched_height_range(first: ViewPatch, others: list[ViewPatch], rpc_range: tuple[float, float], *,
                         max_side: int = 2048, max_keypoints: int = 8000, ratio: float = 0.8,
                         min_matches: int = 20, margin_m: float = 50.0) -> HeightEstimate | None:
    """The heights the first view's matches with the others meet at; None when too few agree.

    The margin added on each side is the largest of `margin_m`, the 0.5-99.5 % span, and
    four decimated pixels of parallax in height.
    """
    lo_rpc, hi_rpc = rpc_range
    view_a = _read(first, max_side)
    xy_a, desc_a = _keypoints(view_a, max_keypoints)
    heights, precision = [], []
    for other in others:
        view_b = _read(other, max_side)
        xy_b, desc_b = _keypoints(view_b, max_keypoints)
        ia, ib = _mutual_matches(desc_a, desc_b, ratio)
        if ia.size < min_matches:
            log.info("height prior: %s-%s: %d matches, too few", first.path.name, other.path.name, ia.size)
            continue
        pa, pb = view_a.to_full(xy_a[ia]), view_b.to_full(xy_b[ib])
        h, across, m_per_px = intersect_heights(first.rpc, other.rpc, pa, pb, lo_rpc, hi_rpc)
        ok = np.isfinite(h) & np.isfinite(across)
        if ok.sum() < min_matches:
            continue
        # the common across offset is the relative pointing error; a false match lies anywhere
        centre = np.median(across[ok])
        spread = 1.4826 * np.median(np.abs(across[ok] - centre))
        tol = max(2.0 * max(view_a.factor, view_b.factor), 4.0 * spread)
        keep = ok & (np.abs(across - centre) <= tol) & (h >= lo_rpc) & (h <= hi_rpc)
        log.info("height prior: %s-%s: %d matches, %d agree (across offset %.1f px, tolerance %.1f px)",
                 first.path.name, other.path.name, ia.size, int(keep.sum()), centre, tol)
        if keep.sum() < min_matches:
            continue
        heights.append(h[keep])
        precision.append(np.median(m_per_px[keep]) * max(view_a.factor, view_b.factor))
    if not heights:
        return None
    h = np.concatenate(heights)
    p_lo, p50, p_hi = np.percentile(h, [0.5, 50.0, 99.5])
    margin = max(margin_m, p_hi - p_lo, 4.0 * max(precision))
    low, high = max(lo_rpc, p_lo - margin), min(hi_rpc, p_hi + margin)
    if not (math.isfinite(low) and math.isfinite(high) and low < high):
        return None
    return HeightEstimate(low=float(low), high=float(high), median=float(p50), matches=int(h.size))
