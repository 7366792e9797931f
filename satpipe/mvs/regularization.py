"""A light 3D U-Net that turns a cost volume into per-hypothesis logits (one per stage).

Two stride-2 levels (in height and space) give a receptive field of about 20 voxels at a
cost close to half of one full-resolution 16-channel convolution. Volumes are laid out (B, C, h, w, M) in
channels-last memory and channel counts stay at multiples of 16: that is where CPU 3D
convolutions (oneDNN) run several times faster per FLOP than otherwise. The kernels are
3x3x3, so the axis order changes nothing in what the network can learn. Batch
normalisation sits on the coarse levels only: at full resolution it would cost as much as
the convolutions in training.
"""

from __future__ import annotations

import torch
from torch import nn

from satpipe.mvs.parity_deconv import parity_outputs


def conv3d_bn_relu(cin: int, cout: int, stride: int = 1, norm: bool = True) -> nn.Sequential:
    if not norm:
        return nn.Sequential(nn.Conv3d(cin, cout, 3, stride, 1), nn.ReLU(inplace=True))
    return nn.Sequential(nn.Conv3d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm3d(cout),
                         nn.ReLU(inplace=True))


def deconv3d_bn_relu(cin: int, cout: int, norm: bool = True) -> nn.Sequential:
    if not norm:
        return nn.Sequential(nn.ConvTranspose3d(cin, cout, 3, 2, 1, output_padding=1), nn.ReLU(inplace=True))
    return nn.Sequential(nn.ConvTranspose3d(cin, cout, 3, 2, 1, output_padding=1, bias=False),
                         nn.BatchNorm3d(cout), nn.ReLU(inplace=True))


class CostRegularization(nn.Module):
    """(B, C, h, w, M) cost volume, h, w, M multiples of 4 -> (B, M, h, w) logits.

    Encoder: two stride-2 levels (base, then 2 base channels); decoder: transposed
    convolutions back to the input resolution, with skips; a 1x1x1 convolution gives the
    logits. The full-resolution level has no 3x3x3 convolution of its own (the input volume
    is its skip), which keeps the cost near 3.5k multiply-adds per voxel.
    """

    def __init__(self, in_channels: int = 16, base: int = 16):
        super().__init__()
        self.down1 = conv3d_bn_relu(in_channels, base, stride=2)
        self.c1 = conv3d_bn_relu(base, base)
        self.down2 = conv3d_bn_relu(base, 2 * base, stride=2)
        self.c2 = conv3d_bn_relu(2 * base, 2 * base)
        self.up2 = deconv3d_bn_relu(2 * base, base)
        self.up1 = deconv3d_bn_relu(base, in_channels, norm=False)
        self.logits = nn.Conv3d(in_channels, 1, 1)
        self.to(memory_format=torch.channels_last_3d)

    def forward(self, volume: torch.Tensor) -> torch.Tensor:
        volume = volume.contiguous(memory_format=torch.channels_last_3d)
        x1 = self.c1(self.down1(volume))  # (B, base, h/2, w/2, M/2)
        x2 = self.c2(self.down2(x1))  # (B, 2base, h/4, w/4, M/4)
        if torch.is_grad_enabled() or self.training or volume.device.type != "cpu":
            x1 = x1 + self.up2(x2)
            x0 = volume + self.up1(x1)  # (B, C, h, w, M), channels-last memory
            out = self._logits(x0)
        else:
            out = self._inference_decoder(volume, x1, x2)
        return out.permute(0, 3, 1, 2).contiguous()  # (B, M, h, w)

    def _logits(self, x: torch.Tensor) -> torch.Tensor:
        """The 1x1x1 logits convolution of a (B, C, h, w, M) volume: (B, h, w, M).

        A matmul over the channels (what the channels-last memory holds innermost): the same
        weights, without the slow 1x1x1 kernel torch picks on one thread.
        """
        return torch.nn.functional.linear(x.permute(0, 2, 3, 4, 1), self.logits.weight.view(1, -1),
                                          self.logits.bias)[..., 0]

    def _inference_decoder(self, volume: torch.Tensor, x1: torch.Tensor, x2: torch.Tensor) -> torch.Tensor:
        """The decoder without autograd: (B, h, w, M) logits, the same values as the training path.

        The transposed convolutions run parity by parity (parity_deconv.py): up2's classes
        are added into the skip x1 in place, and up1's are reduced to logits at once, so
        the full-resolution decoder volume is never built. The 1x1x1 logits convolution is
        linear, so it splits into w . volume + b plus w . relu(up1(x1)) per parity class.
        """
        up2_conv, up2_pointwise = self.up2[0], self.up2[1:]
        for index, y in parity_outputs(x2, up2_conv):
            x1[index].add_(up2_pointwise(y))
        out = self._logits(volume)  # (B, h, w, M): w . volume + b
        w = self.logits.weight.view(-1)  # (C,)
        up1_conv, up1_pointwise = self.up1[0], self.up1[1:]
        for index, y in parity_outputs(x1, up1_conv):
            out[index[:1] + index[2:]] += up1_pointwise(y).permute(0, 2, 3, 4, 1) @ w
        return out
