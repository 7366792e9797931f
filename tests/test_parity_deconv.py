"""The transposed convolution computed parity by parity equals torch's, and so does the U-Net's inference decoder."""

import pytest
import torch
from torch import nn

from satpipe.mvs.parity_deconv import parity_kernel, parity_outputs
from satpipe.mvs.regularization import CostRegularization


@pytest.mark.parametrize("shape", [(1, 16, 6, 5, 4), (2, 8, 3, 7, 2), (1, 4, 1, 1, 1)])
def test_parity_outputs_rebuild_the_transposed_convolution(shape):
    torch.manual_seed(0)
    conv = nn.ConvTranspose3d(shape[1], 5, 3, 2, 1, output_padding=1).to(memory_format=torch.channels_last_3d)
    x = torch.randn(shape).contiguous(memory_format=torch.channels_last_3d)
    with torch.no_grad():
        expected = conv(x)  # (B, 5, 2h, 2w, 2M)
        rebuilt = torch.full_like(expected, float("nan"))
        for index, y in parity_outputs(x, conv):
            rebuilt[index] = y
    assert torch.allclose(rebuilt, expected, atol=1e-5)


def test_parity_kernel_holds_the_taps_of_its_class():
    weight = torch.arange(2 * 3 * 27, dtype=torch.float32).view(2, 3, 3, 3, 3)  # (Cin, Cout, 3, 3, 3)
    k = parity_kernel(weight, (0, 1, 1))
    assert k.shape == (3, 2, 1, 2, 2)
    # output parity 1 reads input i through tap 2 and input i + 1 through tap 0
    assert torch.equal(k[:, :, 0, 0, 1], weight[:, :, 1, 2, 0].t())
    assert torch.equal(k[:, :, 0, 1, 0], weight[:, :, 1, 0, 2].t())


def test_parity_outputs_refuse_another_transposed_convolution():
    with pytest.raises(ValueError, match="kernel 3, stride 2"):
        next(parity_outputs(torch.zeros(1, 2, 2, 2, 2), nn.ConvTranspose3d(2, 2, 2, 2)))


@pytest.mark.parametrize("threads", [1, 2])
def test_inference_decoder_matches_the_training_path(threads):
    torch.manual_seed(1)
    reg = CostRegularization(in_channels=16, base=16)
    for p in reg.parameters():
        p.data.normal_(0.0, 0.2)
    for m in reg.modules():
        if isinstance(m, nn.BatchNorm3d):
            m.running_mean.normal_(0.0, 0.1)
            m.running_var.uniform_(0.5, 1.5)
    reg.eval()
    volume = torch.randn(1, 16, 8, 12, 16)
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        with torch.enable_grad():
            expected = reg(volume)  # (B, M, h, w): the autograd path, torch's transposed convolutions
        with torch.no_grad():
            fast = reg(volume)
    finally:
        torch.set_num_threads(before)
    assert fast.shape == (1, 16, 8, 12)
    assert torch.allclose(fast, expected, atol=1e-4)
