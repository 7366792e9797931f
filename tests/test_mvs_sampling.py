"""Row-gather and grid_sample samplers: grid_sample's values (align_corners=False, zero padding)."""

import pytest
import torch
import torch.nn.functional as F

from satpipe.mvs.sampling import GridSampler, RowSampler, sampler_for


def _positions(B, hs, ws, shape, margin):
    """Padded pixel positions (B, *shape, 2) over the map and up to `margin` px beyond its outer centres."""
    g = torch.Generator().manual_seed(1)
    x = torch.rand(B, *shape, generator=g) * (ws - 1 + 2 * margin) - margin + 1.0
    y = torch.rand(B, *shape, generator=g) * (hs - 1 + 2 * margin) - margin + 1.0
    return torch.stack([x, y], dim=-1)


def _grid_sample(feat, pos):
    """Reference: plain grid_sample at the same positions, (B, C, *S)."""
    B, C, hs, ws = feat.shape
    x, y = pos[..., 0] - 1.0, pos[..., 1] - 1.0
    grid = torch.stack([2 * (x + 0.5) / ws - 1, 2 * (y + 0.5) / hs - 1], dim=-1).reshape(B, 1, -1, 2)
    out = F.grid_sample(feat, grid, mode="bilinear", padding_mode="zeros", align_corners=False)  # (B, C, 1, n)
    return out.view(B, C, *pos.shape[1:-1])


@pytest.mark.parametrize("kind", [RowSampler, GridSampler])
def test_samples_match_grid_sample_inside_and_half_a_pixel_beyond(kind):
    torch.manual_seed(0)
    feat = torch.randn(2, 5, 13, 17)  # two maps: the batch offset into the rows is exercised
    pos = _positions(2, 13, 17, (6, 7, 3), margin=0.5)
    sampler = kind(feat)
    got = sampler.features_at(sampler.locate(pos))
    assert got.shape == (2, 5, 6, 7, 3)
    assert torch.allclose(got, _grid_sample(feat, pos), atol=1e-5)
    # exactly on pixel centres the samples are the pixels
    centres = torch.tensor([[[1.0, 1.0], [17.0, 13.0], [4.0, 9.0]]])  # (1, 3, 2): (x + 1, y + 1)
    one = kind(feat[:1])
    got = one.features_at(one.locate(centres))[0]  # (C, 3)
    assert torch.allclose(got, torch.stack([feat[0, :, 0, 0], feat[0, :, 12, 16], feat[0, :, 8, 3]], dim=1))


@pytest.mark.parametrize("kind", [RowSampler, GridSampler])
def test_the_border_corner_and_invalid_positions_are_exact_zeros(kind):
    feat = torch.rand(1, 3, 8, 9) + 1.0
    mask = torch.ones(1, 1, 8, 9)
    mask[..., :, 4:] = 0.0
    sampler = kind(feat, mask)
    assert sampler.has_mask
    corner = sampler.locate(torch.zeros(1, 4, 2))
    if kind is RowSampler:  # the border's corner alone: zero without any mask
        assert torch.equal(sampler.features_at(corner), torch.zeros(1, 3, 4))
    pos = _positions(1, 8, 9, (50,), margin=0.5)
    taps = sampler.locate(pos)
    assert torch.allclose(sampler.mask_at(taps), _grid_sample(mask, pos)[:, 0], atol=1e-6)
    valid = sampler.mask_at(taps) > 0.5
    got = sampler.features_at(taps, valid)
    assert (got[:, :, ~valid[0]] == 0).all()
    assert torch.allclose(got[:, :, valid[0]], _grid_sample(feat, pos)[:, :, valid[0]], atol=1e-5)


def test_the_autograd_mode_picks_the_sampler_and_gradients_reach_the_features():
    feat = torch.randn(1, 4, 10, 11, requires_grad=True)
    assert isinstance(sampler_for(feat), GridSampler)
    with torch.no_grad():
        assert isinstance(sampler_for(feat), RowSampler)
    pos = _positions(1, 10, 11, (40,), margin=0.5)
    sampler = sampler_for(feat)
    weights = torch.randn(1, 4, 40)
    (sampler.features_at(sampler.locate(pos)) * weights).sum().backward()
    assert feat.grad.abs().sum() > 0
