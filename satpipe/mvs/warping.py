"""RPC warping: source features sampled where each reference pixel lands at each height.

A reference pixel (col, row) at height h is localized with the reference RPC and projected
with the source RPC (float64, satpipe.geometry.rpc_torch). Doing that for every pixel and
every hypothesis would cost one Newton solve per voxel; instead the warp is solved exactly
on a lattice (`WarpLattice`: every `step` full-resolution pixels, `degree + 1` Chebyshev
heights spanning the height range, once for all three stages) and a stage's `WarpField`
evaluates the composite map ref(col, row, h) -> src(col, row) by bilinear interpolation in
the image and a polynomial in h. The map is a smooth rational function, so this
reproduces the exact warp to well under 1e-3 px (tested against `exact_source_coords`),
and the RPC cost no longer grows with the number of pixels or hypotheses.

Stage grids follow the pixel-centre convention: stage pixel (i, j) at scale f is full-res
(col, row) = ((j + 0.5) f - 0.5, (i + 0.5) f - 0.5), which is what features.py produces.
Fields give positions normalised for grid_sample (align_corners=False), independent of the
stage; `in_pixels` turns them into the pixel positions of one stage's source features, which
satpipe.mvs.sampling samples.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from satpipe.geometry.rpc_torch import TorchRPC
from satpipe.mvs.sampling import GridSampler, RowSampler

_F64 = torch.float64


def pixel_coefficients(coef: torch.Tensor, height: int, width: int, axis: int) -> torch.Tensor:
    """Polynomial coefficients (B, K, ...) of normalised positions -> of padded pixel positions.

    A normalised position g maps to x = (g + 1) W / 2 - 0.5 in a map of width W, whether that
    is the window or its features at any stage scale; satpipe.mvs.sampling wants x + 1 (its
    zero border). `axis` holds the coordinate pair (x, y); coefficient 0 (axis 1) is the constant.
    """
    shape = [1] * coef.dim()
    shape[axis] = 2
    scale = torch.tensor([width / 2.0, height / 2.0], dtype=coef.dtype, device=coef.device).view(shape)
    out = coef * scale
    out[:, 0] += (scale + 0.5).select(1, 0)
    return out


def stage_pixel_grid(h: int, w: int, scale: float, device=None) -> tuple[torch.Tensor, torch.Tensor]:
    """Full-resolution (col, row) of the centres of an (h, w) stage grid at `scale`: two (h, w) float64."""
    rows = (torch.arange(h, dtype=_F64, device=device) + 0.5) * scale - 0.5
    cols = (torch.arange(w, dtype=_F64, device=device) + 0.5) * scale - 0.5
    return cols[None, :].expand(h, w), rows[:, None].expand(h, w)


def exact_source_coords(ref: TorchRPC, src: TorchRPC, col: torch.Tensor, row: torch.Tensor,
                        height: torch.Tensor, iters: int = 4) -> tuple[torch.Tensor, torch.Tensor]:
    """Reference (col, row, height), (B, ...) float64 -> source (col, row), every point solved."""
    lon, lat = ref.localization(col, row, height, iters=iters)
    return src.projection(lon, lat, height)


@dataclass
class WarpField:
    """The reference-to-source map on one stage grid, as per-pixel polynomials in height.

    coef: (B, degree + 1, h, w, 2) float64 coefficients in t = (height - mid) / half of the
    source position normalised for grid_sample (align_corners=False): g = 2 (x + 0.5) / W - 1
    for full-res source coordinate x and window size W (so any stage scale samples alike).
    """

    coef: torch.Tensor
    mid: torch.Tensor  # (B,) metres
    half: torch.Tensor  # (B,) metres

    def grid(self, heights: torch.Tensor) -> torch.Tensor:
        """(B, h, w, M) heights in metres, float64 -> normalised source (gx, gy): (B, h, w, M, 2) in coef's dtype."""
        return torch.view_as_real(self.complex_grid(heights))

    def complex_grid(self, heights: torch.Tensor) -> torch.Tensor:
        """The grid of `grid` as (B, h, w, M) complex numbers gx + i gy (the same memory).

        Horner's scheme on complex coefficients gives each position's two coordinates in
        one pass over long contiguous rows; with a trailing axis of 2 broadcast against
        (B, h, w, 1, 2) coefficients, the element-wise kernels would run inner loops two
        elements long, about four times slower. t is real (its imaginary part 0), so each
        complex product is the two real products exactly: the same values to the bit.
        """
        c = torch.view_as_complex(self.coef)  # (B, degree + 1, h, w)
        # converted once: a real operand would be converted again by every product
        t = ((heights - self.mid.view(-1, 1, 1, 1)) / self.half.view(-1, 1, 1, 1)).to(c.dtype)
        deg = c.shape[1] - 1
        g = c[:, deg].unsqueeze(3) * t
        for k in range(deg - 1, 0, -1):  # Horner, in place on the fresh g
            g.add_(c[:, k].unsqueeze(3)).mul_(t)
        return g.add_(c[:, 0].unsqueeze(3))

    def to(self, dtype: torch.dtype) -> "WarpField":
        """The field with its coefficients in `dtype`: float32 suffices for sampling.

        float32 rounds a position to about 6e-8 of its size: normalised (|g| <= 1), 2e-5 px in
        a 600-px window; in pixels (`in_pixels`, how inference samples), 4e-5 px at 600 px.
        """
        return WarpField(coef=self.coef.to(dtype), mid=self.mid, half=self.half)

    def in_pixels(self, height: int, width: int) -> "WarpField":
        """The field giving padded pixel positions (x + 1, y + 1) in a (height, width) map of the window.

        See `pixel_coefficients`; apply before `to(float32)`.
        """
        return WarpField(coef=pixel_coefficients(self.coef, height, width, -1), mid=self.mid, half=self.half)

    def rows(self, r0: int, r1: int) -> "WarpField":
        """The field of stage rows r0:r1 (a view, no copy)."""
        return WarpField(coef=self.coef[:, :, r0:r1], mid=self.mid, half=self.half)

    def coords(self, heights: torch.Tensor, src_size: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, h, w, M) heights -> full-res source (col, row) in a window of size (H, W) (for tests)."""
        g = self.grid(heights)
        H, W = src_size
        return (g[..., 0] + 1.0) * W / 2.0 - 0.5, (g[..., 1] + 1.0) * H / 2.0 - 0.5


@dataclass
class WarpLattice:
    """Warp coefficients into one source on a lattice of full-resolution reference pixels.

    coef: (B, K, 2, nh, nw) float64 at reference pixels (col, row) = (-0.5 + i step, -0.5 + j step).
    """

    coef: torch.Tensor
    step: float
    mid: torch.Tensor
    half: torch.Tensor

    def in_pixels(self, height: int, width: int) -> "WarpLattice":
        """The lattice of padded pixel positions in a (height, width) map (see `pixel_coefficients`).

        Cheaper than WarpField.in_pixels on the field it gives: the lattice is small, and the
        change commutes with the field's bilinear interpolation.
        """
        return WarpLattice(coef=pixel_coefficients(self.coef, height, width, 2), step=self.step, mid=self.mid,
                           half=self.half)

    def field(self, h: int, w: int, scale: float) -> WarpField:
        """The warp field of an (h, w) stage grid at `scale`, by bilinear interpolation of the lattice."""
        B, K, _, nh, nw = self.coef.shape
        cols, rows = stage_pixel_grid(h, w, scale, self.coef.device)
        gx = 2.0 * (cols + 0.5) / (self.step * (nw - 1)) - 1.0  # lattice node i <-> -1 + 2 i / (nw - 1)
        gy = 2.0 * (rows + 0.5) / (self.step * (nh - 1)) - 1.0
        grid = torch.stack([gx, gy], dim=-1).expand(B, h, w, 2)
        flat = F.grid_sample(self.coef.reshape(B, K * 2, nh, nw), grid, mode="bilinear", padding_mode="border",
                             align_corners=True)
        coef = flat.reshape(B, K, 2, h, w).permute(0, 1, 3, 4, 2).contiguous()  # (B, K, h, w, 2)
        return WarpField(coef=coef, mid=self.mid, half=self.half)


def build_warp_lattices(ref: TorchRPC, srcs: list[TorchRPC], src_sizes: list[tuple[int, int]], H: int, W: int,
                        height_lo: torch.Tensor, height_hi: torch.Tensor, *, step: int = 32,
                        degree: int = 3) -> list[WarpLattice]:
    """Solve the warp from an H x W reference into each source exactly on a lattice, over [lo, hi] (B,).

    The lattice spans the reference from -0.5 to W - 0.5 (all stage grids) every `step`
    full-resolution pixels, at `degree + 1` Chebyshev heights; the reference localization is
    shared by all sources. Coefficients are for grid_sample-normalised source positions.
    """
    device = ref.device
    B = ref.batch
    nh = max(2, math.ceil(H / step) + 1)
    nw = max(2, math.ceil(W / step) + 1)
    cols = (-0.5 + step * torch.arange(nw, dtype=_F64, device=device))[None, :].expand(nh, nw)
    rows = (-0.5 + step * torch.arange(nh, dtype=_F64, device=device))[:, None].expand(nh, nw)
    lo = torch.as_tensor(height_lo, dtype=_F64, device=device).reshape(B)
    hi = torch.as_tensor(height_hi, dtype=_F64, device=device).reshape(B)
    mid = 0.5 * (lo + hi)
    half = torch.clamp(0.5 * (hi - lo), min=1e-3)
    K = degree + 1
    nodes = torch.cos(math.pi * (torch.arange(K, dtype=_F64, device=device) + 0.5) / K)  # (K,) in [-1, 1]
    heights = mid.view(B, 1, 1, 1) + half.view(B, 1, 1, 1) * nodes.view(1, K, 1, 1)
    heights = heights.expand(B, K, nh, nw).contiguous()
    lon, lat = ref.localization(cols.expand(B, K, nh, nw), rows.expand(B, K, nh, nw), heights)
    vander = nodes[:, None] ** torch.arange(K, dtype=_F64, device=device)[None, :]  # (K nodes, K powers)
    inv = torch.linalg.inv(vander)  # coefficients = inv @ values
    lattices = []
    for src, (Hs, Ws) in zip(srcs, src_sizes):
        sc, sr = src.projection(lon, lat, heights)  # (B, K, nh, nw)
        vals = torch.stack([2.0 * (sc + 0.5) / Ws - 1.0, 2.0 * (sr + 0.5) / Hs - 1.0], dim=2)  # (B, K, 2, nh, nw)
        coef = torch.einsum("pk,bkcyx->bpcyx", inv, vals).contiguous()
        lattices.append(WarpLattice(coef=coef, step=float(step), mid=mid, half=half))
    return lattices


def build_warp_fields(ref: TorchRPC, srcs: list[TorchRPC], src_sizes: list[tuple[int, int]], h: int, w: int,
                      scale: float, height_lo: torch.Tensor, height_hi: torch.Tensor, *, step: int = 32,
                      degree: int = 3) -> list[WarpField]:
    """The warp fields of one (h, w) stage grid at `scale` (a lattice built for that grid alone)."""
    H, W = int(round(h * scale)), int(round(w * scale))
    return [lat.field(h, w, scale) for lat in build_warp_lattices(ref, srcs, src_sizes, H, W, height_lo, height_hi,
                                                                  step=step, degree=degree)]


def warp_features(sampler: RowSampler | GridSampler, field: WarpField,
                  heights: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Sample source features at the hypotheses.

    sampler: the features (B, C, hs, ws) of the source window the field was built for, with
    the window's optional mask (1 where it holds image pixels, 0 beyond the image's edges or
    on nodata), satpipe.mvs.sampling; field: that window's field `in_pixels(hs, ws)`.
    heights: (B, h, w, M) float64 metres.
    Returns features (B, C, h, w, M), zero where the hypothesis falls outside the window or
    the mask, and a validity mask (B, 1, h, w, M) float32, or None when every hypothesis falls
    inside the window and there is no mask (the common case, checked with one pass).
    """
    gc = field.complex_grid(heights).to(sampler.dtype.to_complex())
    pos = torch.view_as_real(gc)  # (B, h, w, M, 2), the same memory: x + i y
    lo, hi = torch.aminmax(pos.reshape(-1, 2), dim=0)  # NaN makes both NaN, and the tests below False
    size = (sampler.width, sampler.height)
    inside = all(bool(lo[k] >= 0.5) and bool(hi[k] <= size[k] + 0.5) for k in range(2))
    if inside and not sampler.has_mask:
        return sampler.features_at(sampler.locate(pos)), None
    x, y = pos[..., 0], pos[..., 1]
    valid = (x >= 0.5) & (x <= size[0] + 0.5) & (y >= 0.5) & (y <= size[1] + 0.5)  # NaN compares False
    gc.masked_fill_(~valid, 0)  # the border's corner: a position every sampler takes
    taps = sampler.locate(pos)
    if sampler.has_mask:
        valid &= sampler.mask_at(taps) > 0.5
    return sampler.features_at(taps, valid), valid.unsqueeze(1).to(sampler.dtype)
