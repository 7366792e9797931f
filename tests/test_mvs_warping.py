"""RPC warping: the lattice warp matches the exact one, and true heights reproduce the reference."""

import numpy as np
import torch

from satpipe.geometry.rpc_torch import TorchRPC
from satpipe.mvs.cost_volume import seen_around, variance_cost_volume
from satpipe.mvs.sampling import sampler_for
from satpipe.mvs.warping import (build_warp_fields, build_warp_lattices, exact_source_coords, stage_pixel_grid,
                                 warp_features)
from tests.mvs_testkit import make_rpc, render

F64 = torch.float64


def _warp(feat, field, heights, mask=None):
    """warp_features on plain tensors: (B, C, hs, ws) features, a normalised field, an optional mask."""
    hs, ws = feat.shape[-2:]
    return warp_features(sampler_for(feat, mask), field.in_pixels(hs, ws), heights)


def _pair(size=96):
    ref = make_rpc(size, 2.5, nonlinear=2e-3)
    src = make_rpc(size, 2.5, tilt_row_deg=22, rotation_deg=5, shift=(4, -3), nonlinear=2e-3)
    return ref, src


def test_lattice_warp_matches_exact_warp():
    ref, src = _pair(128)
    tr, ts = TorchRPC.from_models(ref), TorchRPC.from_models(src)
    for scale in (4, 2, 1):
        h = w = 128 // scale
        (field,) = build_warp_fields(tr, [ts], [(128, 128)], h, w, scale, torch.tensor([700.0], dtype=F64),
                                     torch.tensor([1300.0], dtype=F64), step=32, degree=3)
        heights = torch.rand(1, h, w, 5, dtype=F64) * 600 + 700
        col, row = field.coords(heights, (128, 128))
        c, r = stage_pixel_grid(h, w, scale)
        ce, re = exact_source_coords(tr, ts, c[None, :, :, None].expand_as(heights),
                                     r[None, :, :, None].expand_as(heights), heights)
        err = torch.maximum((col - ce).abs(), (row - re).abs()).max().item()
        assert err < 1e-3, (scale, err)


def test_true_heights_reproduce_the_reference_view():
    size = 96
    ref, src = _pair(size)
    ref_img, ref_h = render(ref, size)
    src_img, _ = render(src, size)
    tr, ts = TorchRPC.from_models(ref), TorchRPC.from_models(src)
    (field,) = build_warp_fields(tr, [ts], [(size, size)], size, size, 1, torch.tensor([800.0], dtype=F64),
                                 torch.tensor([1200.0], dtype=F64))
    feat = torch.from_numpy(src_img)[None, None]
    truth = torch.from_numpy(ref_h)[None, :, :, None]
    warped, valid = _warp(feat, field, truth)
    ok = valid[0, 0, :, :, 0].numpy() > 0
    ok[:4], ok[-4:], ok[:, :4], ok[:, -4:] = False, False, False, False
    assert ok.mean() > 0.6
    err_true = np.abs(warped[0, 0, :, :, 0].numpy() - ref_img)[ok]
    wrong, _ = _warp(feat, field, truth + 25.0)
    err_wrong = np.abs(wrong[0, 0, :, :, 0].numpy() - ref_img)[ok]
    contrast = ref_img[ok].std()
    assert np.median(err_true) < 0.05 * contrast
    assert np.median(err_wrong) > 5 * np.median(err_true)


def test_cost_volume_is_lowest_at_the_true_height():
    size = 64
    ref, src = _pair(size)
    ref_img, ref_h = render(ref, size)
    src_img, _ = render(src, size)
    tr, ts = TorchRPC.from_models(ref), TorchRPC.from_models(src)
    (field,) = build_warp_fields(tr, [ts], [(size, size)], size, size, 1, torch.tensor([800.0], dtype=F64),
                                 torch.tensor([1200.0], dtype=F64))
    offsets = torch.arange(-20.0, 21.0, 4.0, dtype=F64)  # 11 hypotheses around the truth
    heights = torch.from_numpy(ref_h)[None, None] + offsets.view(1, -1, 1, 1)
    src = [torch.from_numpy(src_img)[None, None]]
    vol, seen = variance_cost_volume(torch.from_numpy(ref_img)[None, None], src, [field.in_pixels(size, size)],
                                     heights, chunk=4)
    assert vol.shape == (1, 1, size, size, 11) and seen.shape == vol.shape
    covered = seen.any(dim=-1)
    assert covered.float().mean() > 0.6
    assert vol.min() >= -1e-6  # a variance, also at the window borders
    with torch.no_grad():  # the in-place path gives the same volume
        vol2, _ = variance_cost_volume(torch.from_numpy(ref_img)[None, None], src, [field.in_pixels(size, size)],
                                       heights, chunk=4)
    assert torch.allclose(vol, vol2, atol=1e-6)
    # aggregated over the image, the variance is smallest at offset 0 (index 5)
    assert vol[0, 0][covered[0, 0]].mean(0).argmin().item() == 5


def test_source_mask_and_unseen_voxels_are_neutral():
    size = 64
    ref, src = _pair(size)
    ref_img, ref_h = render(ref, size)
    src_img, _ = render(src, size)
    tr, ts = TorchRPC.from_models(ref), TorchRPC.from_models(src)
    (field,) = build_warp_fields(tr, [ts], [(size, size)], size, size, 1, torch.tensor([800.0], dtype=F64),
                                 torch.tensor([1200.0], dtype=F64))
    mask = torch.ones(1, 1, size, size)
    mask[..., :, size // 2:] = 0.0  # the source's right half is beyond its image
    truth = torch.from_numpy(ref_h)[None, :, :, None]
    _, valid_all = _warp(torch.from_numpy(src_img)[None, None], field, truth)
    valid_all = torch.ones(1, 1, *truth.shape[1:]) if valid_all is None else valid_all
    warped, valid = _warp(torch.from_numpy(src_img)[None, None], field, truth, mask)
    assert valid.sum() < 0.7 * valid_all.sum() and (warped[valid.expand_as(warped) == 0] == 0).all()
    heights = torch.from_numpy(ref_h)[None, None] + torch.tensor([-8.0, 0.0, 8.0], dtype=F64).view(1, -1, 1, 1)
    with torch.no_grad():
        vol, seen = variance_cost_volume(torch.from_numpy(ref_img)[None, None],
                                         [torch.from_numpy(src_img)[None, None]], [field.in_pixels(size, size)],
                                         heights, src_masks=[mask])
    covered = seen.any(dim=-1)
    assert covered.float().mean() < 0.8
    # a pixel no source sees at any hypothesis gets one neutral (non-zero) cost everywhere
    unseen = ~covered[0, 0]
    col = vol[0, 0][unseen]  # (n, 3)
    assert unseen.any() and (col > 0).all() and torch.allclose(col, col[:, :1].expand_as(col))


def test_a_likeliest_plane_next_to_unseen_planes_is_not_covered():
    """seen_around: every plane within the radius of the likeliest one must be seen."""
    seen = torch.ones(1, 1, 1, 4, 8, dtype=torch.bool)  # four pixels, eight planes
    seen[0, 0, 0, 1, :3] = False  # pixel 1: planes 0-2 unseen
    seen[0, 0, 0, 2, 7] = False  # pixel 2: the top plane unseen
    seen[0, 0, 0, 3] = False  # pixel 3: nothing seen
    plane = torch.tensor([[[[7, 4, 4, 4]]]])
    assert seen_around(seen, plane, 1).tolist() == [[[[True, True, True, False]]]]
    assert seen_around(seen, plane, 2).tolist() == [[[[True, False, True, False]]]]
    assert seen_around(seen, plane, 3).tolist() == [[[[True, False, False, False]]]]
    assert seen_around(seen, plane, 0).tolist() == [[[[True, True, True, False]]]]
    assert seen_around(seen, plane, -1).all()


def test_blocked_inplace_cost_volume_matches_the_autograd_path(monkeypatch):
    """Inference builds the volume in small row blocks, in place; training in one out-of-place block.

    Both must give the same volume (float rounding) and coverage, also where a source's mask
    and window edges leave voxels unseen (the neutral fill) and with several sources.
    """
    import satpipe.mvs.cost_volume as cv

    size = 48
    ref = make_rpc(size, 2.5, nonlinear=2e-3)
    srcs = [make_rpc(size, 2.5, tilt_row_deg=22, rotation_deg=5, shift=(4, -3), nonlinear=2e-3),
            make_rpc(size, 2.5, tilt_row_deg=-18, shift=(-6, 2), nonlinear=2e-3)]
    ref_img, ref_h = render(ref, size)
    tr = TorchRPC.from_models(ref)
    torch.manual_seed(0)
    ref_feat = torch.randn(1, 3, size, size) + torch.from_numpy(ref_img)[None, None]
    feats, fields, masks = [], [], []
    for k, s in enumerate(srcs):
        img, _ = render(s, size)
        feats.append(torch.randn(1, 3, size, size) * 0.1 + torch.from_numpy(img)[None, None])
        (field,) = build_warp_fields(tr, [TorchRPC.from_models(s)], [(size, size)], size, size, 1,
                                     torch.tensor([800.0], dtype=F64), torch.tensor([1200.0], dtype=F64))
        fields.append(field.in_pixels(size, size))
        mask = torch.ones(1, 1, size, size)
        mask[..., : size // 3] = 0.0 if k == 0 else 1.0  # source 0 sees only its lower two thirds
        masks.append(mask)
    offsets = torch.linspace(-60.0, 60.0, 12, dtype=F64)
    heights = torch.from_numpy(ref_h)[None, None] + offsets.view(1, -1, 1, 1)
    heights[..., : size // 4, : size // 4] += 400.0  # a corner no source sees at any hypothesis
    expected, seen = variance_cost_volume(ref_feat, feats, fields, heights, chunk=5, src_masks=masks)
    covered = seen.any(dim=-1)
    assert not covered.all() and covered.float().mean() > 0.5 and not seen[covered.unsqueeze(-1).expand_as(seen)].all()
    monkeypatch.setattr(cv, "BLOCK_VOXELS", 7 * size)  # blocks of a row or two, ragged at the ends
    with torch.inference_mode():
        fast, fast_seen = variance_cost_volume(ref_feat, feats, fields, heights, chunk=5, src_masks=masks)
    assert fast.is_contiguous(memory_format=torch.channels_last_3d)
    assert torch.equal(fast_seen, seen)
    assert torch.allclose(fast, expected.detach(), rtol=1e-5, atol=1e-6)


def test_float32_field_and_the_all_inside_shortcut():
    size = 96
    ref, src = _pair(size)
    src_img, _ = render(src, size)
    tr, ts = TorchRPC.from_models(ref), TorchRPC.from_models(src)
    (field,) = build_warp_fields(tr, [ts], [(size, size)], size // 4, size // 4, 4, torch.tensor([800.0], dtype=F64),
                                 torch.tensor([1200.0], dtype=F64))
    heights = torch.rand(1, size // 4, size // 4, 3, dtype=F64) * 400 + 800
    # float32 coefficients move the sampling positions by far less than 1e-3 px
    col64, row64 = field.coords(heights, (size, size))
    col32, row32 = field.to(torch.float32).coords(heights, (size, size))
    assert max((col32 - col64).abs().max().item(), (row32 - row64).abs().max().item()) < 1e-3
    # the central quarter's hypotheses all land inside the source: no validity mask comes back
    feat = torch.from_numpy(src_img)[None, None]
    inner = 1000.0 + 20.0 * torch.rand(1, 8, 8, 3, dtype=F64)
    inner_field = field.to(torch.float32)
    inner_field.coef = inner_field.coef[:, :, 8:16, 8:16]
    warped, valid = _warp(feat, inner_field, inner)
    assert valid is None and warped.abs().sum() > 0
    # one NaN height brings the mask back, with that voxel unseen and zero
    inner = inner.clone()
    inner[0, 3, 4, 1] = float("nan")
    warped_nan, valid = _warp(feat, inner_field, inner)
    assert valid is not None and valid[0, 0, 3, 4, 1] == 0 and valid.sum() == valid.numel() - 1
    assert warped_nan[0, :, 3, 4, 1].abs().sum() == 0
    keep = valid.expand_as(warped) > 0
    assert torch.equal(warped_nan[keep], warped[keep])


def test_complex_horner_gives_the_real_polynomials_to_the_bit():
    size = 64
    ref, src = _pair(size)
    tr, ts = TorchRPC.from_models(ref), TorchRPC.from_models(src)
    (field,) = build_warp_fields(tr, [ts], [(size, size)], size // 2, size // 2, 2, torch.tensor([800.0], dtype=F64),
                                 torch.tensor([1200.0], dtype=F64))
    heights = torch.rand(1, size // 2, size // 2, 5, dtype=F64) * 400 + 800
    for f in (field, field.to(torch.float32)):
        t = ((heights - f.mid.view(-1, 1, 1, 1)) / f.half.view(-1, 1, 1, 1)).to(f.coef.dtype).unsqueeze(-1)
        expected = torch.zeros(*heights.shape, 2, dtype=f.coef.dtype)
        for k in range(f.coef.shape[1] - 1, -1, -1):  # (B, h, w, M, 2), one coordinate at a time
            expected = expected * t + f.coef[:, k].unsqueeze(3)
        got = f.grid(heights)
        assert got.shape == expected.shape and got.dtype == f.coef.dtype
        assert torch.equal(got, expected)


def test_pixel_positions_of_a_lattice_and_of_its_field_agree():
    """The change to pixel positions commutes with the lattice's interpolation (the model applies it there)."""
    size = 64
    ref, src = _pair(size)
    tr, ts = TorchRPC.from_models(ref), TorchRPC.from_models(src)
    (lattice,) = build_warp_lattices(tr, [ts], [(size, size)], size, size, torch.tensor([800.0], dtype=F64),
                                     torch.tensor([1200.0], dtype=F64))
    heights = torch.rand(1, size // 2, size // 2, 3, dtype=F64) * 400 + 800
    field = lattice.field(size // 2, size // 2, 2)
    via_field = field.in_pixels(size // 2, size // 2).grid(heights)
    via_lattice = lattice.in_pixels(size // 2, size // 2).field(size // 2, size // 2, 2).grid(heights)
    assert torch.allclose(via_field, via_lattice, rtol=0, atol=1e-9)
    col, row = field.coords(heights, (size // 2, size // 2))  # positions in the half-size map, x + 1
    assert torch.allclose(via_field[..., 0], col + 1, atol=1e-9)
    assert torch.allclose(via_field[..., 1], row + 1, atol=1e-9)
