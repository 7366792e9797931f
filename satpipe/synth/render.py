"""Occlusion-correct rendering of a height field through an RPC camera, tile by tile.

Each image pixel's line of sight is the curve {rpc.localization(col, row, h)} for h from
the top of the terrain down to its bottom. It is marched from above the highest terrain
downward; the first sign change of (ray height - terrain height) is the first surface hit,
refined inside its bracket by Illinois false position (a safeguarded secant). The radiance there (bilinear) is the
pixel's value and the hit height is the true height the pixel sees (NaN where the ray
leaves the terrain grid or enters it through its side).

Speed without missing thin features:
- lines of sight are cubic polynomials in height, in terrain-grid coordinates, fitted at
  four heights on a coarse pixel lattice and interpolated bilinearly to every pixel;
- marching steps move at most half a cell horizontally, so no feature a cell wide is
  stepped over; where a dilated block maximum of the terrain (at several block sizes)
  proves a whole segment is in the clear, a long step (almost a block) is taken instead.
Rendering with the RPC that is written keeps the heights consistent with it.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from pyproj import Transformer
from scipy import ndimage

from satpipe.errors import GeometryError
from satpipe.geometry.rpc import RPCModel

log = logging.getLogger(__name__)

#: Chebyshev nodes on [-1, 1] where each line of sight is localized
_NODES = np.cos(np.pi * (np.arange(4) + 0.5) / 4)
_VANDER_INV = np.linalg.inv(np.vander(_NODES, 4, increasing=True))  # values at nodes -> coefficients


@dataclass(frozen=True)
class HeightGrid:
    """A north-up terrain grid: heights (H, W), cell size, CRS and the centre of cell (0, 0)."""

    heights: np.ndarray  # (H, W) float64 ellipsoidal metres, row 0 = north
    cell: float
    epsg: int
    x0: float  # easting of the centre of cell (0, 0)
    y0: float  # northing of the centre of cell (0, 0)

    @classmethod
    def from_terrain(cls, terrain) -> "HeightGrid":
        return cls(np.asarray(terrain.heights, dtype=np.float64), float(terrain.cell), int(terrain.epsg),
                   float(terrain.x0), float(terrain.y0))

    def xy(self, rows: np.ndarray, cols: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(easting, northing) of the centres of cells (rows, cols)."""
        return self.x0 + np.asarray(cols) * self.cell, self.y0 - np.asarray(rows) * self.cell


@dataclass(frozen=True)
class RenderSettings:
    """Tile size, ray lattice and marching parameters (defaults suit every preset)."""

    tile: int = 256  # image pixels per tile side
    ray_lattice: int = 8  # pixels between exactly localized lines of sight
    blocks: tuple[int, ...] = (4, 16, 64, 256)  # terrain cells per block of each clearance map level
    fine_step_cells: float = 0.5  # horizontal length of a fine marching step (cells)
    max_fine_step_m: float | None = None  # height length cap of a fine step (default 4 cells)
    refine_iterations: int = 8  # Illinois false-position steps after the bracket is found


def bilinear(grid: np.ndarray, ci: np.ndarray, ri: np.ndarray) -> np.ndarray:
    """Bilinear sample of a (H, W) grid at fractional (col, row) cell-centre coordinates; NaN outside."""
    h, w = grid.shape
    inside = (ci >= 0) & (ci <= w - 1) & (ri >= 0) & (ri <= h - 1)
    c = np.where(inside, ci, 0.0)
    r = np.where(inside, ri, 0.0)
    c0 = np.minimum(c.astype(np.int64), w - 2)
    r0 = np.minimum(r.astype(np.int64), h - 2)
    fc = c - c0
    fr = r - r0
    flat = grid.ravel()
    i = r0 * w + c0
    top = flat[i] * (1 - fc) + flat[i + 1] * fc
    bottom = flat[i + w] * (1 - fc) + flat[i + w + 1] * fc
    out = top * (1 - fr) + bottom * fr
    return np.where(inside, out, np.nan)


class ClearanceMap:
    """Per block of `block` cells, the highest terrain within one block around it (padded by one block).

    A point in block b sees no terrain above that value within `block` - 1.5 cells of it
    (bilinear support included), so a ray segment that short, ending above it, is clear.
    """

    def __init__(self, heights: np.ndarray, block: int):
        h, w = heights.shape
        nb_r, nb_c = -(-h // block), -(-w // block)
        padded = np.full((nb_r * block, nb_c * block), -np.inf)
        padded[:h, :w] = heights
        bmax = padded.reshape(nb_r, block, nb_c, block).max(axis=(1, 3))
        bmax = np.pad(bmax, 1, constant_values=-np.inf)
        self.values = ndimage.maximum_filter(bmax, size=3, mode="constant", cval=-np.inf)
        self.block = block

    def lookup(self, ci: np.ndarray, ri: np.ndarray) -> np.ndarray:
        nb_r, nb_c = self.values.shape
        bc = np.floor((ci + 0.5) / self.block).astype(np.int64) + 1
        br = np.floor((ri + 0.5) / self.block).astype(np.int64) + 1
        ok = (bc >= 0) & (bc < nb_c) & (br >= 0) & (br < nb_r)
        out = np.full(ci.shape, -np.inf)
        out[ok] = self.values[br[ok], bc[ok]]
        return out


class RayLattice:
    """Lines of sight of an image as cubics in normalised height, in terrain cell coordinates."""

    def __init__(self, rpc: RPCModel, width: int, height: int, grid: HeightGrid, hlo: float, hhi: float,
                 step: int):
        self.hmid = (hlo + hhi) / 2
        self.hhalf = (hhi - hlo) / 2
        self.step = step
        cols = np.arange(0, width - 1 + step, step, dtype=np.float64)
        rows = np.arange(0, height - 1 + step, step, dtype=np.float64)
        C, R = np.meshgrid(cols, rows)  # (nr, nc)
        to_grid = Transformer.from_crs("EPSG:4326", f"EPSG:{grid.epsg}", always_xy=True)
        ci_nodes, ri_nodes = [], []
        for s in _NODES:
            lon, lat = rpc.localization(C, R, self.hmid + s * self.hhalf, on_fail="nan")
            e, n = to_grid.transform(lon, lat)
            ci_nodes.append((np.asarray(e) - grid.x0) / grid.cell)
            ri_nodes.append((grid.y0 - np.asarray(n)) / grid.cell)
        # (nr, nc, 4) cubic coefficients in s, for the grid column and row
        self.coef_c = np.einsum("kj,jrc->rck", _VANDER_INV, np.stack(ci_nodes))
        self.coef_r = np.einsum("kj,jrc->rck", _VANDER_INV, np.stack(ri_nodes))
        if not (np.all(np.isfinite(self.coef_c)) and np.all(np.isfinite(self.coef_r))):
            raise GeometryError("the RPC could not be localized over the whole image and height range")

    def pixels(self, cols: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 4) coefficients for pixels (cols, rows), bilinear between lattice lines of sight."""
        fc = cols / self.step
        fr = rows / self.step
        nr, nc, _ = self.coef_c.shape
        c0 = np.minimum(fc.astype(np.int64), nc - 2)
        r0 = np.minimum(fr.astype(np.int64), nr - 2)
        wc = (fc - c0)[:, None]
        wr = (fr - r0)[:, None]

        def interp(coef):
            top = coef[r0, c0] * (1 - wc) + coef[r0, c0 + 1] * wc
            bottom = coef[r0 + 1, c0] * (1 - wc) + coef[r0 + 1, c0 + 1] * wc
            return top * (1 - wr) + bottom * wr

        return interp(self.coef_c), interp(self.coef_r)


def _cubic(coef: np.ndarray, s: np.ndarray) -> np.ndarray:
    return ((coef[:, 3] * s + coef[:, 2]) * s + coef[:, 1]) * s + coef[:, 0]


def _inside(ci: np.ndarray, ri: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    return (ci >= 0) & (ci <= shape[1] - 1) & (ri >= 0) & (ri <= shape[0] - 1)


def _march_tile(cc: np.ndarray, cr: np.ndarray, heights: np.ndarray, levels: list[ClearanceMap],
                hmid: float, hhalf: float, cell: float, settings: RenderSettings):
    """First surface hit of N rays: returns (s above the hit, s below it, hit mask), each (N,).

    cc, cr: (N, 4) cubic coefficients of the grid column/row along the ray, in s in [-1, 1]
    with height = hmid + s * hhalf. Each ray keeps a level: 0 takes a fine step and tests
    the terrain; level k > 0 tries a step of almost a block of clearance map k and takes it
    (and climbs a level) when the map proves it clear, else drops a level.
    """
    n = cc.shape[0]
    # horizontal motion of each ray, cells per unit of s (max over the ray, 5% margin)
    rate = np.zeros(n)
    for sv in (-1.0, 0.0, 1.0):
        dc = cc[:, 1] + 2 * cc[:, 2] * sv + 3 * cc[:, 3] * sv * sv
        dr = cr[:, 1] + 2 * cr[:, 2] * sv + 3 * cr[:, 3] * sv * sv
        rate = np.maximum(rate, np.hypot(dc, dr))
    rate = rate * 1.05 + 1e-12
    max_fine_m = settings.max_fine_step_m if settings.max_fine_step_m is not None else 4 * cell
    steps = np.empty((n, 1 + len(levels)))  # (N, L+1) s step of each level
    steps[:, 0] = np.minimum(settings.fine_step_cells / rate, max_fine_m / hhalf)
    for k, cmap in enumerate(levels, start=1):
        steps[:, k] = np.maximum((cmap.block - 1.5) / rate, steps[:, 0])
    top = len(levels)

    s_hi = np.ones(n)
    s_lo = np.full(n, np.nan)
    hit = np.zeros(n, dtype=bool)
    # compacted state of the rays still marching
    ids = np.arange(n)
    c_a, r_a, st = cc, cr, steps
    s = np.ones(n)
    level = np.full(n, top)
    # the current point is inside the grid and above the terrain (the top is above it all)
    inside_above = _inside(_cubic(cc, s), _cubic(cr, s), heights.shape)
    while ids.size:
        m = ids.size
        s_new = s - st[np.arange(m), level]
        ci = _cubic(c_a, s_new)
        ri = _cubic(r_a, s_new)
        z_new = hmid + s_new * hhalf
        clear = np.zeros(m, dtype=bool)
        for k, cmap in enumerate(levels, start=1):
            sel = np.flatnonzero(level == k)
            if sel.size:
                clear[sel] = cmap.lookup(ci[sel], ri[sel]) < z_new[sel]
        clear &= s_new >= -1.0
        fine = np.flatnonzero(level == 0)
        terrain = bilinear(heights, ci[fine], ri[fine])
        below = np.zeros(m, dtype=bool)
        below[fine] = z_new[fine] <= terrain
        found = below & inside_above
        # a ray under the surface without a verified point above it came in through the grid's side
        done = below | ((level == 0) & (s_new < -1.0))
        hit[ids[found]] = True
        s_hi[ids[found]] = s[found]
        s_lo[ids[found]] = s_new[found]
        moved = clear | ((level == 0) & ~below)
        s = np.where(moved, s_new, s)
        inside_above = np.where(moved, _inside(ci, ri, heights.shape), inside_above)
        level = np.where(clear, np.minimum(level + 1, top), np.where(level == 0, 1, level - 1))
        if done.any():
            keep = ~done
            ids, c_a, r_a, st = ids[keep], c_a[keep], r_a[keep], st[keep]
            s, level, inside_above = s[keep], level[keep], inside_above[keep]
    return s_hi, s_lo, hit


def _refine(s_hi, s_lo, cc, cr, heights, hmid, hhalf, iterations):
    """Root of f(s) = ray height - terrain height in [s_lo, s_hi] (f(s_hi) > 0 >= f(s_lo)).

    Illinois false position: the bracket is kept, and the end that stays put twice has its
    value halved, so convergence is superlinear even where f bends.
    """
    def f(sv):
        t = bilinear(heights, _cubic(cc, sv), _cubic(cr, sv))
        out = hmid + sv * hhalf - t
        return np.where(np.isnan(out), 1.0, out)  # outside the grid counts as clear

    f_hi = f(s_hi)
    f_lo = f(s_lo)
    last = np.zeros(s_hi.size, dtype=np.int8)  # +1: the upper end moved last, -1: the lower one
    for _ in range(iterations):
        denom = f_hi - f_lo
        with np.errstate(divide="ignore", invalid="ignore"):
            sm = np.where(denom > 0, s_hi - f_hi * (s_hi - s_lo) / denom, 0.5 * (s_hi + s_lo))
        fm = f(sm)
        up = fm > 0
        f_lo = np.where(up & (last == 1), 0.5 * f_lo, f_lo)
        f_hi = np.where(~up & (last == -1), 0.5 * f_hi, f_hi)
        s_hi = np.where(up, sm, s_hi)
        f_hi = np.where(up, fm, f_hi)
        s_lo = np.where(up, s_lo, sm)
        f_lo = np.where(up, f_lo, fm)
        last = np.where(up, 1, -1).astype(np.int8)
    denom = f_hi - f_lo
    with np.errstate(divide="ignore", invalid="ignore"):
        s_star = np.where(denom > 0, s_hi - f_hi * (s_hi - s_lo) / denom, 0.5 * (s_hi + s_lo))
    return np.clip(s_star, np.minimum(s_lo, s_hi), np.maximum(s_lo, s_hi))


class LineOfSightTracer:
    """First surface hits of an image's lines of sight over a height grid.

    What `render_view` sees, for any image positions: the same ray lattice, clearance maps,
    marching and refinement, so a traced position and a rendered pixel agree.
    height_range: the marching range (default: the terrain's min and max, 1 m beyond).
    """

    def __init__(self, rpc: RPCModel, width: int, height: int, grid: HeightGrid, *,
                 settings: RenderSettings | None = None, height_range: tuple[float, float] | None = None):
        self.settings = settings or RenderSettings()
        self.rpc, self.width, self.height, self.grid = rpc, width, height, grid
        z = grid.heights
        if height_range is None:
            height_range = (float(np.nanmin(z)) - 1.0, float(np.nanmax(z)) + 1.0)
        hlo, hhi = height_range
        self.lattice = RayLattice(rpc, width, height, grid, hlo, hhi, self.settings.ray_lattice)
        self.levels = [ClearanceMap(z, b) for b in self.settings.blocks]

    def first_hits(self, cols: np.ndarray, rows: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Rays of image positions (cols, rows) (N,) -> (idx, ci, ri, h) of those that hit.

        idx: (K,) indices of the rays that meet the terrain; ci, ri: (K,) grid column and
        row of the hit (cell-centre coordinates); h: (K,) its height.
        """
        lat = self.lattice
        z = self.grid.heights
        coef_c, coef_r = lat.pixels(np.asarray(cols, dtype=np.float64), np.asarray(rows, dtype=np.float64))
        s_hi, s_lo, hit = _march_tile(coef_c, coef_r, z, self.levels, lat.hmid, lat.hhalf, self.grid.cell,
                                      self.settings)
        idx = np.flatnonzero(hit)
        s_star = _refine(s_hi[idx], s_lo[idx], coef_c[idx], coef_r[idx], z, lat.hmid, lat.hhalf,
                         self.settings.refine_iterations)
        return idx, _cubic(coef_c[idx], s_star), _cubic(coef_r[idx], s_star), lat.hmid + s_star * lat.hhalf


def render_view(rpc: RPCModel, width: int, height: int, grid: HeightGrid, radiance: np.ndarray, *,
                settings: RenderSettings | None = None,
                height_range: tuple[float, float] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Render one view: (radiance image (height, width) float32, seen heights (height, width) float32, NaN = none).

    radiance: (H, W) float32 on the terrain grid. height_range: the marching range
    (default: the terrain's min and max, 1 m beyond).
    """
    if radiance.shape != grid.heights.shape:
        raise GeometryError(f"radiance grid {radiance.shape} differs from the height grid {grid.heights.shape}")
    tracer = LineOfSightTracer(rpc, width, height, grid, settings=settings, height_range=height_range)
    rad = np.asarray(radiance, dtype=np.float32)
    image = np.zeros((height, width), dtype=np.float32)
    seen = np.full((height, width), np.nan, dtype=np.float32)
    t = tracer.settings.tile
    for r0 in range(0, height, t):
        for c0 in range(0, width, t):
            rr, cc_ = np.mgrid[r0:min(r0 + t, height), c0:min(c0 + t, width)]
            cols = cc_.ravel().astype(np.float64)
            rows = rr.ravel().astype(np.float64)
            idx, ci, ri, h = tracer.first_hits(cols, rows)
            values = np.zeros(cols.size, dtype=np.float32)
            heights_out = np.full(cols.size, np.nan, dtype=np.float32)
            values[idx] = bilinear(rad, ci, ri)
            heights_out[idx] = h
            image[rr, cc_] = values.reshape(rr.shape)
            seen[rr, cc_] = heights_out.reshape(rr.shape)
    missing = int(np.isnan(seen).sum())
    if missing:
        log.info("render: %d of %d pixels see no terrain (nodata)", missing, seen.size)
    return image, seen
