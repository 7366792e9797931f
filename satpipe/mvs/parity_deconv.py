"""A stride-2 transposed 3D convolution as eight small forward convolutions (inference).

ConvTranspose3d(kernel 3, stride 2, padding 1, output_padding 1) writes the output voxel
2i + p of each axis (parity p) from input i alone through tap 1 when p = 0, and from inputs
i and i + 1 through taps 2 and 0 when p = 1. Each of the 8 parity classes of the output is
therefore a forward convolution with a 1- or 2-wide kernel over the input padded by one
voxel at the far end: 27 taps in all, the multiply-adds of the transposed convolution, but
on oneDNN's fast forward kernels (on CPU about 4x faster than its transposed one). The
caller consumes each class as it comes (adds it into a skip, reduces it to logits), so the
interleaved full-resolution output need never be written.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterator

import torch
import torch.nn.functional as F
from torch import nn

#: per output parity, the transposed kernel's taps for input offsets 0 and 1
_TAPS = {0: (1,), 1: (2, 0)}


def parity_kernel(weight: torch.Tensor, parity: tuple[int, int, int]) -> torch.Tensor:
    """Forward-convolution kernel (Cout, Cin, 1 + pa, 1 + pb, 1 + pc) of one output parity.

    weight: (Cin, Cout, 3, 3, 3), a ConvTranspose3d's weight.
    """
    kernel = weight
    for axis, p in enumerate(parity):
        kernel = kernel.index_select(2 + axis, torch.tensor(_TAPS[p], device=weight.device))
    return kernel.transpose(0, 1).contiguous(memory_format=torch.channels_last_3d)


def parity_outputs(x: torch.Tensor, conv: nn.ConvTranspose3d) -> Iterator[tuple[tuple[slice, ...], torch.Tensor]]:
    """Yield (index, y) for the 8 output parities: y == conv(x)[index], (B, Cout, h, w, M).

    x: (B, Cin, h, w, M), channels-last. index selects the voxels (2i + pa, 2j + pb, 2m + pc)
    of the (B, Cout, 2h, 2w, 2M) output. y is a view of a slightly larger channels-last buffer.
    """
    if (conv.kernel_size, conv.stride, conv.padding, conv.output_padding, conv.groups, conv.dilation) != (
            (3, 3, 3), (2, 2, 2), (1, 1, 1), (1, 1, 1), 1, (1, 1, 1)):
        raise ValueError("parity_outputs needs ConvTranspose3d(kernel 3, stride 2, padding 1, output_padding 1)")
    B, C, h, w, m = x.shape
    # the input padded by one voxel at the far end of each axis (oneDNN's own padding picks
    # slower kernels for these small convolutions)
    padded = torch.empty(B, C, h + 1, w + 1, m + 1, dtype=x.dtype, device=x.device,
                         memory_format=torch.channels_last_3d)
    padded[:, :, :h, :w, :m] = x
    padded[:, :, h] = 0.0
    padded[:, :, :, w] = 0.0
    padded[..., m] = 0.0
    for parity in itertools.product((0, 1), repeat=3):
        kernel = parity_kernel(conv.weight, parity)
        if kernel.shape[2:] == (2, 1, 1):
            # torch sends kernels whose last two axes are 1 wide to its slow 3D convolution
            # when it runs on one thread; a zero second tap on the last axis keeps this one
            # on oneDNN with the same values
            kernel = F.pad(kernel, (0, 1)).contiguous(memory_format=torch.channels_last_3d)
        y = F.conv3d(padded, kernel, conv.bias)
        index = (slice(None), slice(None)) + tuple(slice(p, None, 2) for p in parity)
        yield index, y[:, :, :h, :w, :m]
