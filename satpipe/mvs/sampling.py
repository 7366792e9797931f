"""Bilinear sampling of a source's features at padded pixel positions, for inference and for training.

Positions are padded pixel coordinates: (x + 1, y + 1) for pixel coordinates (x, y) with
pixel centres at integers, so that a border one pixel wide lies at -1 and at the size. Both
samplers give grid_sample's values with align_corners=False and zero padding: a position
half a pixel or less beyond the outermost centres blends with zeros, and (0, 0), the
border's corner, samples zero alone (where callers put positions that see nothing).

`RowSampler` (inference): grid_sample on a CPU gathers every channel of every corner on its
own and returns the samples channels-first, which the cost volume (voxel-major, channels
last) then has to transpose. Here the map is stored once as a table of rows, one per pixel
with its C channels side by side, zero rows all round; a sample is the weighted sum of four
whole rows, which torch's `embedding_bag` ("sum" with per-sample weights) computes in one
pass, and the samples come out voxel-major: the cost volume of a 544-pixel tile about 12 %
faster (docs/benchmarks.md).

`GridSampler` (training, and GPUs): grid_sample itself, whose backward pass (a scatter into
the features) is faster than embedding_bag's (training ran about a quarter slower with row
gathers).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F


@dataclass
class Taps:
    """The four corner rows of each sample and their bilinear weights."""

    index: torch.Tensor  # (n, 4) int32 rows: upper left, upper right, lower left, lower right
    weight: torch.Tensor  # (n, 4), in the positions' dtype
    shape: tuple[int, ...]  # (B, *S): the positions' shape without the trailing 2


class RowSampler:
    """Samples of features (B, C, hs, ws) (and optionally a mask (B, 1, hs, ws)) as weighted row sums."""

    def __init__(self, feat: torch.Tensor, mask: torch.Tensor | None = None):
        self.channels, self.height, self.width = feat.shape[1:]
        self.dtype, self.has_mask = feat.dtype, mask is not None
        self.rows = _rows(feat)  # (B * (hs + 2) * (ws + 2), C)
        self.mask_rows = None if mask is None else _rows(mask.to(feat.dtype)).view(-1)

    def locate(self, pos: torch.Tensor) -> Taps:
        """Taps of positions pos (B, *S, 2) (x, y), each in [0, ws + 1) x [0, hs + 1).

        float32 positions are exact integers up to 2^24, far beyond any map.
        """
        B = pos.shape[0]
        corner = pos.floor()  # (B, *S, 2)
        frac = pos - corner
        rest = 1.0 - frac
        corner = corner.to(torch.int32)
        stride = self.width + 2
        base = corner[..., 1] * stride + corner[..., 0]  # (B, *S): the upper left corner's row
        if B > 1:
            per_map = (self.height + 2) * stride
            base += (torch.arange(B, dtype=torch.int32, device=pos.device) * per_map).view(B, *[1] * (base.dim() - 1))
        base = base.view(-1)
        index = torch.empty(base.numel(), 4, dtype=torch.int32, device=pos.device)
        weight = torch.empty(base.numel(), 4, dtype=pos.dtype, device=pos.device)
        fx, fy = frac[..., 0].reshape(-1), frac[..., 1].reshape(-1)
        gx, gy = rest[..., 0].reshape(-1), rest[..., 1].reshape(-1)
        # a column at a time: broadcasting along the trailing 4 runs inner loops 4 elements long
        for k, (offset, wx, wy) in enumerate([(0, gx, gy), (1, fx, gy), (stride, gx, fy), (stride + 1, fx, fy)]):
            torch.add(base, offset, out=index[:, k])
            torch.mul(wx, wy, out=weight[:, k])
        return Taps(index=index, weight=weight, shape=tuple(pos.shape[:-1]))

    def mask_at(self, taps: Taps) -> torch.Tensor:
        """The mask's bilinear samples (B, *S)."""
        corners = self.mask_rows.index_select(0, taps.index.view(-1)).view(taps.index.shape)  # (n, 4)
        ones = torch.ones(4, dtype=taps.weight.dtype, device=taps.weight.device)
        return (corners.mul_(taps.weight) @ ones).view(taps.shape)  # a product: twice a sum's speed over 4

    def features_at(self, taps: Taps, valid: torch.Tensor | None = None) -> torch.Tensor:
        """Samples (B, C, *S), a view of voxel-major memory (B, *S, C); zero where `valid` (B, *S) is False.

        With `valid`, the taps' weights are zeroed in place where it is False.
        """
        weight = taps.weight if valid is None else taps.weight.mul_(valid.view(-1, 1))
        out = F.embedding_bag(taps.index, self.rows, per_sample_weights=weight, mode="sum")  # (n, C)
        out = out.view(*taps.shape, self.channels)
        return out.permute(0, out.dim() - 1, *range(1, out.dim() - 1))


class GridSampler:
    """The same samples by grid_sample, for autograd: (B, C, *S) channels-first."""

    def __init__(self, feat: torch.Tensor, mask: torch.Tensor | None = None):
        self.height, self.width = feat.shape[2:]
        self.dtype, self.has_mask = feat.dtype, mask is not None
        # channels-last: the 4 corners' channels grid_sample reads lie together in memory
        self.feat = feat.contiguous(memory_format=torch.channels_last)
        self.mask = None if mask is None else mask.to(feat.dtype)

    def locate(self, pos: torch.Tensor) -> torch.Tensor:
        """Positions pos (B, *S, 2) normalised for grid_sample: g = 2 (x + 0.5) / W - 1 = (2 p - 1) / W - 1."""
        size = torch.tensor([self.width, self.height], dtype=pos.dtype, device=pos.device)
        return (2.0 * pos - 1.0) / size - 1.0

    def _sample(self, image: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
        B, shape = grid.shape[0], grid.shape[1:-1]
        out = F.grid_sample(image, grid.reshape(B, 1, -1, 2), mode="bilinear", padding_mode="zeros",
                            align_corners=False)  # (B, C, 1, n)
        return out.view(B, image.shape[1], *shape)

    def mask_at(self, grid: torch.Tensor) -> torch.Tensor:
        return self._sample(self.mask, grid)[:, 0]

    def features_at(self, grid: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
        out = self._sample(self.feat, grid)
        return out if valid is None else out * valid.unsqueeze(1).to(out.dtype)


def sampler_for(feat: torch.Tensor, mask: torch.Tensor | None = None) -> RowSampler | GridSampler:
    """Row gathers for inference on a CPU; grid_sample when gradients are recorded or on a GPU.

    (The row gathers' gain is measured on CPUs only; on a GPU grid_sample is the known kernel.)
    """
    if torch.is_grad_enabled() or feat.device.type != "cpu":
        return GridSampler(feat, mask)
    return RowSampler(feat, mask)


def _rows(feat: torch.Tensor) -> torch.Tensor:
    """(B, C, hs, ws) -> (B * (hs + 2) * (ws + 2), C) contiguous rows, a zero row all round each map.

    Contiguous, as embedding_bag's fast kernel reads each row as one vector (a strided view
    falls back to a path about four times slower).
    """
    B, C, hs, ws = feat.shape
    rows = feat.new_zeros(B, hs + 2, ws + 2, C)
    rows[:, 1:-1, 1:-1] = feat.permute(0, 2, 3, 1)  # one transposing copy (F.pad first: twice the time)
    return rows.view(-1, C)
