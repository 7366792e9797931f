"""Image footprints on the ground and image windows covering a ground area.

`footprint` localizes an image's outline at a height; `image_window` projects an area of
interest (a lon/lat ring) at several heights of a range and returns the integer pixel window
that covers it at every one of them. Pixel convention: (col, row) = (0, 0) is the centre of
the top-left pixel, so an image of width W spans cols [-0.5, W - 0.5].
The polygon helpers are plain numpy, for small rings (footprints, AOIs) in planar or lon/lat
coordinates.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from satpipe.errors import GeometryError

Window = tuple[int, int, int, int]  # (x0, y0, width, height) in pixels


def _as_ring(ring) -> np.ndarray:
    """(N, 2) float64 vertices of a ring, without the repeated closing vertex."""
    pts = np.asarray(ring, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise GeometryError(f"a ring must be a list of (x, y) pairs, got an array of shape {pts.shape}")
    if len(pts) > 1 and np.array_equal(pts[0], pts[-1]):
        pts = pts[:-1]
    return pts


def _closed(pts: np.ndarray) -> list[tuple[float, float]]:
    out = [(float(x), float(y)) for x, y in pts]
    return out + [out[0]] if out else out


def densify_ring(ring, points_per_edge: int) -> np.ndarray:
    """(N * points_per_edge, 2) vertices: each edge cut into `points_per_edge` equal steps."""
    pts = _as_ring(ring)
    nxt = np.roll(pts, -1, axis=0)
    t = np.arange(points_per_edge, dtype=np.float64)[None, :, None] / points_per_edge  # (1, k, 1)
    return (pts[:, None, :] + t * (nxt - pts)[:, None, :]).reshape(-1, 2)


def window_outline(window: Window, points_per_edge: int = 1) -> np.ndarray:
    """(N, 2) (col, row) points on the pixel-edge outline of a window (x0, y0, w, h)."""
    x0, y0, w, h = window
    if w <= 0 or h <= 0:
        raise GeometryError(f"window {tuple(window)} is empty")
    corners = np.array([[x0 - 0.5, y0 - 0.5], [x0 + w - 0.5, y0 - 0.5],
                        [x0 + w - 0.5, y0 + h - 0.5], [x0 - 0.5, y0 + h - 0.5]], dtype=np.float64)
    return densify_ring(corners, max(1, int(points_per_edge)))


def window_footprint(rpc, window: Window, alt: float, *, points_per_edge: int = 1) -> list[tuple[float, float]]:
    """The outline of an image window (pixel edges) localized at height `alt`: a closed (lon, lat) ring."""
    outline = window_outline(window, points_per_edge)  # (N, 2) col, row
    lon, lat = rpc.localization(outline[:, 0], outline[:, 1], float(alt))
    return _closed(np.stack([lon, lat], axis=-1))


def footprint(rpc, width: int, height: int, alt: float, *, points_per_edge: int = 1) -> list[tuple[float, float]]:
    """The image outline (pixel edges) localized at height `alt`: a closed (lon, lat) ring.

    Vertices go top-left, top-right, bottom-right, bottom-left (image order), each edge cut
    into `points_per_edge` steps.
    """
    if width <= 0 or height <= 0:
        raise GeometryError(f"image size {width}x{height} is empty")
    return window_footprint(rpc, (0, 0, int(width), int(height)), alt, points_per_edge=points_per_edge)


def _heights(hmin: float, hmax: float, n_heights: int) -> np.ndarray:
    if not (math.isfinite(hmin) and math.isfinite(hmax)) or hmin > hmax:
        raise GeometryError(f"height range [{hmin}, {hmax}] is empty or inverted")
    return np.linspace(hmin, hmax, n_heights if hmax > hmin else 1)  # (K,)


def points_window(rpc, lon, lat, alt, margin_px: int = 0) -> Window:
    """Integer window (x0, y0, w, h) holding the projections of ground points, plus a margin.

    Every projected point has the pixels on both sides of it (floor and ceil) inside the
    window, and `margin_px` more pixels beyond.
    """
    margin = int(margin_px)
    if margin < 0:
        raise GeometryError(f"margin must be >= 0 pixels, got {margin_px}")
    col, row = rpc.projection(lon, lat, alt)
    if col.size == 0 or not (np.all(np.isfinite(col)) and np.all(np.isfinite(row))):
        raise GeometryError("the RPC does not project the area to finite image coordinates")
    x0 = math.floor(float(col.min())) - margin
    y0 = math.floor(float(row.min())) - margin
    x1 = math.ceil(float(col.max())) + margin  # last column, inclusive
    y1 = math.ceil(float(row.max())) + margin
    return x0, y0, x1 - x0 + 1, y1 - y0 + 1


def image_window(rpc, aoi_lonlat_ring, hmin: float, hmax: float, margin_px: int = 0, *,
                 points_per_edge: int = 16, n_heights: int = 5) -> Window:
    """Integer window (x0, y0, w, h) covering the AOI at every height of [hmin, hmax], plus a margin.

    The densified AOI outline is projected at `n_heights` heights spanning the range; the
    window holds every pixel within `margin_px` of the projected points' bounding box,
    rounded outward. It may reach outside the image: see `window_intersection`.
    """
    outline = densify_ring(aoi_lonlat_ring, points_per_edge)  # (N, 2) lon, lat
    heights = _heights(hmin, hmax, n_heights)[:, None]  # (K, 1)
    return points_window(rpc, outline[None, :, 0], outline[None, :, 1], heights, margin_px)


def view_window(src_rpc, src_window: Window, dst_rpc, hmin: float, hmax: float, margin_px: int = 0, *,
                points_per_edge: int = 16, n_heights: int = 5) -> Window:
    """Window of another view covering what `src_window` of a source view sees over [hmin, hmax].

    The source window's outline is localized at `n_heights` heights of the range (each pixel
    ray cut to the range) and projected into the destination view.
    """
    outline = window_outline(src_window, points_per_edge)  # (N, 2) col, row
    heights = _heights(hmin, hmax, n_heights)[:, None]  # (K, 1)
    lon, lat = src_rpc.localization(outline[None, :, 0], outline[None, :, 1], heights)  # (K, N)
    return points_window(dst_rpc, lon, lat, np.broadcast_to(heights, lon.shape), margin_px)


def window_intersection(window: Window, width: int, height: int) -> Window | None:
    """The part of `window` inside a width x height image, or None where they do not overlap."""
    x0, y0, w, h = (int(v) for v in window)
    ix0, iy0 = max(x0, 0), max(y0, 0)
    ix1, iy1 = min(x0 + w, int(width)), min(y0 + h, int(height))
    if ix1 <= ix0 or iy1 <= iy0:
        return None
    return ix0, iy0, ix1 - ix0, iy1 - iy0


def polygon_area(ring) -> float:
    """Signed area of a ring by the shoelace formula (positive when counter-clockwise)."""
    pts = _as_ring(ring)
    if len(pts) < 3:
        return 0.0
    x, y = pts[:, 0], pts[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


def clip_polygon(subject, clip) -> list[tuple[float, float]]:
    """Intersection of a polygon with a CONVEX polygon (Sutherland-Hodgman); a closed ring or [].

    Exact for convex subjects; footprints and AOI boxes are convex, which is what it is for.
    """
    clip_pts = _as_ring(clip)
    if polygon_area(clip_pts) < 0:
        clip_pts = clip_pts[::-1]
    out = _as_ring(subject)
    for a, b in zip(clip_pts, np.roll(clip_pts, -1, axis=0)):
        if len(out) == 0:
            break
        edge = b - a

        def side(p, a=a, edge=edge):  # > 0: left of the edge (inside a CCW polygon)
            return edge[0] * (p[..., 1] - a[1]) - edge[1] * (p[..., 0] - a[0])

        s = side(out)
        kept = []
        for i in range(len(out)):
            p, q = out[i], out[(i + 1) % len(out)]
            sp, sq = s[i], s[(i + 1) % len(out)]
            if sp >= 0:
                kept.append(p)
            if (sp >= 0) != (sq >= 0):
                kept.append(p + (sp / (sp - sq)) * (q - p))
        out = np.array(kept).reshape(-1, 2)
    if len(out) < 3 or abs(polygon_area(out)) == 0.0:
        return []
    return _closed(out)


def _local_metric(ring, lat0: float) -> np.ndarray:
    """lon/lat ring -> planar coordinates with lon scaled by cos(lat0) (areas in degree² of lat)."""
    pts = _as_ring(ring).copy()
    pts[:, 0] *= math.cos(math.radians(lat0))
    return pts


def overlap_fraction(ring_a, ring_b, *, lonlat: bool = True) -> float:
    """Area of (a ∩ b) divided by the area of a; b must be convex.

    With lonlat=True the rings are lon/lat degrees, and longitudes are scaled by the cosine of
    the mean latitude so that the ratio is a ratio of ground areas.
    """
    a = _as_ring(ring_a)
    b = _as_ring(ring_b)
    if lonlat:
        lat0 = float(np.mean(a[:, 1]))
        a, b = _local_metric(a, lat0), _local_metric(b, lat0)
    area_a = abs(polygon_area(a))
    if area_a == 0.0:
        return 0.0
    inter = clip_polygon(a, b)
    return abs(polygon_area(inter)) / area_a if inter else 0.0


def convex_hull(points) -> list[tuple[float, float]]:
    """Convex hull of (N, 2) points (Andrew's monotone chain): a closed counter-clockwise ring."""
    pts = sorted(set(map(tuple, np.asarray(points, dtype=np.float64).reshape(-1, 2).tolist())))
    if len(pts) < 3:
        return []

    def cross(o, a, b) -> float:
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    def half(seq) -> list:
        chain: list = []
        for p in seq:
            while len(chain) >= 2 and cross(chain[-2], chain[-1], p) <= 0:
                chain.pop()
            chain.append(p)
        return chain[:-1]

    hull = half(pts) + half(pts[::-1])
    return _closed(np.array(hull)) if len(hull) >= 3 else []


def stereo_footprint(views, alt: float) -> tuple[list[tuple[float, float]], list[int]]:
    """The ground at least two views see at height `alt`, as one convex ring.

    views: (rpc, width, height) per view. The ring is the convex hull of every pair's common
    ground (the two footprints cut by each other; footprints by their four corners, so
    convex and the cut exact). Also returns the indices of the views that share ground with
    no other view; the ring is [] when no two views share any.
    """
    rings = [footprint(rpc, width, height, alt) for rpc, width, height in views]
    shared = [False] * len(rings)
    corners = []
    for i in range(len(rings)):
        for j in range(i + 1, len(rings)):
            common = clip_polygon(rings[i], rings[j])
            if common:
                shared[i] = shared[j] = True
                corners.extend(common)
    if len(rings) == 1:
        return rings[0], []
    return (convex_hull(corners) if corners else []), [i for i, ok in enumerate(shared) if not ok]


def bbox_ring(min_lon: float, min_lat: float, max_lon: float, max_lat: float) -> list[tuple[float, float]]:
    """A lon/lat bounding box as a closed counter-clockwise ring."""
    return [(min_lon, min_lat), (max_lon, min_lat), (max_lon, max_lat), (min_lon, max_lat), (min_lon, min_lat)]


def ring_bounds(ring: Sequence[Sequence[float]]) -> tuple[float, float, float, float]:
    """(xmin, ymin, xmax, ymax) of a ring."""
    pts = _as_ring(ring)
    return float(pts[:, 0].min()), float(pts[:, 1].min()), float(pts[:, 0].max()), float(pts[:, 1].max())
