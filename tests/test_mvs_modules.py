"""Unit tests of the network's modules: FPN, slope maps, SIPM, HCM, regression, U-Net, losses."""

import pytest
import torch

from satpipe.mvs.features import FeaturePyramid
from satpipe.mvs.height_correction import HeightCorrection
from satpipe.mvs.hypotheses import first_stage_hypotheses, refined_hypotheses
from satpipe.mvs.losses import downsample_truth, height_loss, slope_direction_loss, total_loss
from satpipe.mvs.regression import height_quantiles, regress_height
from satpipe.mvs.regularization import CostRegularization
from satpipe.mvs.sipm import partition_hypotheses, plane_split, uniform_hypotheses
from satpipe.mvs.slope import VERTICAL, slope_direction, slope_extrema, slope_map

F64 = torch.float64


def test_feature_pyramid_shapes_and_pixel_centres():
    torch.manual_seed(0)
    fpn = FeaturePyramid(16, 8).eval()
    out = fpn(torch.randn(2, 1, 64, 96))
    assert [tuple(o.shape) for o in out] == [(2, 16, 16, 24), (2, 16, 32, 48), (2, 16, 64, 96)]
    # each downsampling convolution is centred on input pixel 2i + 0.5 (pixel-centre convention):
    # with a box kernel, a ramp x -> x comes out as i -> 2i + 0.5
    for level in (fpn.level1, fpn.level2):
        conv = torch.nn.Conv2d(1, 1, level[0][0].kernel_size, level[0][0].stride, level[0][0].padding, bias=False)
        conv.weight.data.fill_(1.0 / conv.weight.numel())
        ramp = torch.arange(32.0).expand(1, 1, 32, 32)
        out = conv(ramp)[0, 0, 4].detach()
        assert torch.allclose(out[1:-1], 2 * torch.arange(16.0)[1:-1] + 0.5)


def _patch(values):
    return torch.tensor(values, dtype=F64).view(1, 1, 3, 3)


def test_slope_direction_codes_follow_the_paper():
    # the highest neighbour's position gives the code; rows grow downwards
    positions = {0: (2, 2), 1: (2, 1), 2: (2, 0), 3: (1, 2), 5: (1, 0), 6: (0, 2), 7: (0, 1), 8: (0, 0)}
    for code, (r, c) in positions.items():
        h = torch.zeros(1, 1, 3, 3, dtype=F64)
        h[0, 0, r, c] = 5.0
        assert slope_direction(h)[0, 1, 1].item() == code
    centre_high = _patch([[0, 1, 0], [1, 3, 1], [0, 2, 0]])
    assert slope_direction(centre_high)[0, 1, 1].item() == VERTICAL
    assert slope_direction(torch.zeros(1, 1, 3, 3))[0, 1, 1].item() == VERTICAL


def test_slope_and_extrema():
    h = _patch([[1, 2, 3], [4, 5, 9], [0, 6, 7]])
    assert slope_map(h)[0, 0, 1, 1].item() == 4.0  # |9 - 5|
    s_max, s_min = slope_extrema(h)
    assert s_max[0, 0, 1, 1].item() == 4.0 and s_min[0, 0, 1, 1].item() == 5.0


def test_sipm_split_counts_and_monotone_hypotheses():
    M = 8
    s_max = torch.tensor([0.0, 3.0, 1.0, 10.0, 0.0], dtype=F64).view(1, 1, 1, 5)
    s_min = torch.tensor([0.0, 1.0, 3.0, 0.0, 10.0], dtype=F64).view(1, 1, 1, 5)
    up = plane_split(s_max, s_min, M)
    assert up.flatten().tolist() == [4, 6, 2, 7, 1]  # even on flat ground, at least one per side
    centre = torch.full((1, 1, 1, 5), 100.0, dtype=F64)
    radius = torch.full((1, 1, 1, 5), 8.0, dtype=F64)
    hyp = partition_hypotheses(centre, radius, up, M)
    assert hyp.shape == (1, M, 1, 5)
    assert (hyp.diff(dim=1) > 0).all()
    assert (hyp >= 92.0).all() and (hyp <= 108.0).all()
    for j, n_up in enumerate(up.flatten().tolist()):
        assert int((hyp[0, :, 0, j] > 100.0).sum()) == n_up
    # the flat split equals the uniform baseline
    assert torch.allclose(hyp[..., :1], uniform_hypotheses(centre, radius, M)[..., :1])


def test_stage_ranges_floor_cap_and_first_stage():
    lo, hi = torch.tensor([500.0], dtype=F64), torch.tensor([900.0], dtype=F64)
    hyp1 = first_stage_hypotheses(lo, hi, 64, 4, 5)
    assert hyp1.shape == (1, 64, 4, 5) and abs(hyp1[0, 0, 0, 0].item() - 503.125) < 1e-9
    centre = torch.full((1, 1, 4, 4), 700.0, dtype=F64)
    tiny = torch.full((1, 1, 4, 4), 0.01, dtype=F64)
    gsd = torch.tensor([2.0], dtype=F64)
    hyp = refined_hypotheses(centre, tiny, lo, hi, gsd, 8, sipm=False, range_scale=1.5, floor_gsd=1.0)
    assert abs((hyp.max() - hyp.min()).item() - 2.0 * 2.0 * 7 / 8) < 1e-9  # floor: r = 1 GSD = 2 m
    huge = torch.full((1, 1, 4, 4), 1e4, dtype=F64)
    hyp = refined_hypotheses(centre, huge, lo, hi, gsd, 8, sipm=True, range_scale=1.5, floor_gsd=1.0)
    assert hyp.min() >= 500.0 - 20.0 and hyp.max() <= 900.0 + 20.0


def test_quantiles_reach_a_second_mode_that_the_mean_and_spread_miss():
    hyp = torch.arange(8, dtype=F64).view(1, 8, 1, 1) * 10.0  # 0, 10, ..., 70 m
    prob = torch.zeros(1, 8, 1, 1)
    prob[0, 1], prob[0, 6] = 0.1, 0.9  # a floor at 10 m under a rim at 60 m
    low, high = height_quantiles(prob, hyp, 0.05)
    assert (low.item(), high.item()) == (10.0, 60.0)
    low, high = height_quantiles(prob, hyp, 0.2)  # the floor holds less than 20 %
    assert (low.item(), high.item()) == (60.0, 60.0)
    out = regress_height(torch.log(prob.clamp(min=1e-12)), hyp.float())
    assert out["height"].item() - 1.5 * out["sigma"].item() > 10.0  # H - 1.5 sigma stays above the floor


def test_a_range_stretched_to_an_extent_on_one_side():
    lo, hi = torch.tensor([0.0], dtype=F64), torch.tensor([200.0], dtype=F64)
    gsd = torch.tensor([2.0], dtype=F64)
    centre = torch.full((1, 1, 1, 2), 100.0, dtype=F64)
    sigma = torch.full((1, 1, 1, 2), 0.01, dtype=F64)  # the floor: r = 1 GSD = 2 m
    kwargs = dict(range_scale=1.5, floor_gsd=1.0)
    for sipm in (False, True):
        plain = refined_hypotheses(centre, sigma, lo, hi, gsd, 8, sipm=sipm, **kwargs)
        inside = (torch.full_like(centre, 99.0), torch.full_like(centre, 101.0))
        assert torch.equal(refined_hypotheses(centre, sigma, lo, hi, gsd, 8, sipm=sipm, extent=inside, **kwargs),
                           plain)
        deep = (torch.full_like(centre, 60.0), torch.full_like(centre, 101.0))
        hyp = refined_hypotheses(centre, sigma, lo, hi, gsd, 8, sipm=sipm, extent=deep, **kwargs)
        assert (hyp.diff(dim=1) > 0).all()
        assert hyp.min() <= 65.0 and hyp.max() <= 102.0  # bin-centred: the lowest half a bin above 60 m
        if sipm:  # each side keeps its planes: the upper ones where they were
            assert torch.equal(hyp[:, 4:], plain[:, 4:])


def test_height_correction_starts_gaussian_and_keeps_constants():
    hcm = HeightCorrection()
    expected = torch.tensor([[1.0, 2.0, 1.0], [2.0, 4.0, 2.0], [1.0, 2.0, 1.0]]) / 16
    assert torch.allclose(hcm.kernel.detach(), expected)
    flat = torch.full((1, 1, 6, 6), 2345.0)
    assert torch.allclose(hcm(flat), flat)
    spike = torch.zeros(1, 1, 5, 5)
    spike[0, 0, 2, 2] = 16.0
    assert torch.allclose(hcm(spike)[0, 0, 1:4, 1:4], expected * 16)
    with torch.no_grad():
        hcm.kernel.mul_(3.0)
    assert torch.allclose(hcm(flat), flat)  # applied with unit sum


def test_regression_height_sigma_confidence():
    hyp = torch.arange(8.0).view(1, 8, 1, 1).expand(1, 8, 2, 2)
    logits = torch.full((1, 8, 2, 2), -1e4)
    logits[:, 3] = 0.0
    out = regress_height(logits, hyp)
    assert torch.allclose(out["height"], torch.full((1, 1, 2, 2), 3.0))
    assert out["sigma"].max() < 1e-3 and torch.allclose(out["confidence"], torch.ones(1, 1, 2, 2))
    flat = regress_height(torch.zeros(1, 8, 1, 1), hyp[..., :1, :1])
    assert abs(flat["height"].item() - 3.5) < 1e-6
    assert abs(flat["sigma"].item() - (63 / 12) ** 0.5) < 1e-5
    assert abs(flat["confidence"].item() - 0.5) < 1e-6  # planes 2..5 of 8


def test_regularization_shapes_and_layout():
    reg = CostRegularization(16, 16).eval()
    vol = torch.randn(1, 16, 8, 12, 16)
    assert reg(vol).shape == (1, 16, 8, 12)


def test_losses_and_slope_gradient_is_nonzero():
    torch.manual_seed(1)
    gt = torch.cumsum(torch.rand(1, 1, 16, 16), dim=-1) * 3  # rising to the right
    valid = torch.ones_like(gt, dtype=torch.bool)
    pred = (gt + torch.randn_like(gt)).requires_grad_(True)
    loss = slope_direction_loss(pred, gt, valid)
    loss.backward()
    assert loss.item() > 0 and pred.grad.abs().sum() > 0
    # a prediction with the true directions scores better than a mirrored one
    assert slope_direction_loss(gt * 5, gt, valid) < slope_direction_loss(gt.flip(-1) * 5, gt, valid)
    assert height_loss(gt, gt, valid).item() == 0.0
    g4, v4 = downsample_truth(gt, valid, 4)
    assert g4.shape == (1, 1, 4, 4) and v4.all()
    holes = valid.clone()
    holes[..., 0, 0] = False
    _, v4 = downsample_truth(gt, holes, 4)
    assert not v4[0, 0, 0, 0] and v4.sum() == 15
    stages = [torch.zeros(1, 1, 4, 4, requires_grad=True), torch.zeros(1, 1, 8, 8, requires_grad=True),
              torch.zeros(1, 1, 16, 16, requires_grad=True)]
    total, parts = total_loss(stages, gt, valid, slope_loss=True)
    total.backward()
    assert parts["slope"] > 0 and all(s.grad.abs().sum() > 0 for s in stages)
    _, parts = total_loss(stages, gt, valid, slope_loss=False)
    assert parts["slope"] == 0.0


@pytest.mark.parametrize("planes", [[64, 32, 8], [16, 8, 4]])
def test_model_config_validation(planes):
    from satpipe.mvs.model import ModelConfig

    ModelConfig(planes=planes).validate()


def test_model_config_refuses_bad_planes():
    from satpipe.errors import ConfigError
    from satpipe.mvs.model import ModelConfig

    with pytest.raises(ConfigError, match="multiples of 4"):
        ModelConfig(planes=[64, 30, 8]).validate()


def test_regularization_inference_path_matches_autograd_path():
    """Without autograd the skips are added in place: the logits must not change."""
    torch.manual_seed(3)
    reg = CostRegularization(16, 16).eval()
    vol = torch.randn(1, 16, 8, 12, 16).contiguous(memory_format=torch.channels_last_3d)
    expected = reg(vol)
    with torch.inference_mode():
        fast = reg(vol.clone())
    assert torch.allclose(fast, expected.detach(), rtol=1e-5, atol=1e-6)


def test_range_scale_one_number_or_one_per_refined_stage():
    from satpipe.config import from_dict
    from satpipe.errors import ConfigError
    from satpipe.mvs.model import ModelConfig

    both = from_dict(ModelConfig, {"range_scale": 2.0})
    assert (both.stage_range_scale(1), both.stage_range_scale(2)) == (2.0, 2.0)
    split = from_dict(ModelConfig, {"range_scale": [2.0, 1.5]})
    assert (split.stage_range_scale(1), split.stage_range_scale(2)) == (2.0, 1.5)
    for bad in ([2.0, -1.0], [2.0], [1.0, 1.0, 1.0], 0.0):
        with pytest.raises(ConfigError, match="range_scale"):
            from_dict(ModelConfig, {"range_scale": bad})
