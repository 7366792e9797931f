"""Variance cost volume over N views, built block by block.

For every reference pixel and height hypothesis, the reference feature and the warped
source features are compared by their per-channel variance (MVSNet). Sources that do not
see a voxel (outside their window or their image) are left out of that voxel's variance,
so a view that covers only part of the tile still helps where it can; a voxel no source
sees gets the mean cost of its pixel's other hypotheses (neutral), not the variance 0 of
the reference alone, which would read as a perfect match.

The volume is built `chunk` hypotheses at a time. Without autograd on CPU each chunk is
further cut into blocks of rows of about `BLOCK_VOXELS` voxels: the sum and the sum of squares over
the views are accumulated in place in the block's buffers, which stay in the CPU caches
(a few MiB), and the variance is written straight into the channels-last volume. With
autograd (training) a chunk is one block, out-of-place, as the backward pass needs.
"""

from __future__ import annotations

import torch

from satpipe.mvs.sampling import GridSampler, RowSampler, sampler_for
from satpipe.mvs.warping import WarpField, warp_features

#: voxels per block without autograd: 16-channel float32 buffers of 4 MiB
BLOCK_VOXELS = 1 << 16


def variance_cost_volume(ref_feat: torch.Tensor, src_feats: list[torch.Tensor], fields: list[WarpField],
                         heights: torch.Tensor, chunk: int = 16,
                         src_masks: list[torch.Tensor | None] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Cost volume (B, C, h, w, M) float32 (channels-last memory) and coverage (B, 1, h, w, M) bool.

    ref_feat: (B, C, h, w). src_feats[i]: (B, C, hs_i, ws_i), the features of the source
    window fields[i] maps into, in their padded pixel positions (`WarpField.in_pixels(hs_i, ws_i)`).
    heights: (B, M, h, w) hypotheses in metres, float64.
    src_masks[i]: optional (B, 1, hs_i, ws_i), 1 where source window i holds image pixels.
    The hypothesis axis is last so that 3D convolutions see large leading dimensions (fast
    CPU kernels). The coverage says which voxels at least one source sees.
    """
    B, C, h, w = ref_feat.shape
    M = heights.shape[1]
    out = torch.empty(B, C, h, w, M, dtype=ref_feat.dtype, device=ref_feat.device,
                      memory_format=torch.channels_last_3d)
    hyp_all = heights.permute(0, 2, 3, 1)  # (B, h, w, M)
    inplace = not torch.is_grad_enabled()
    seen = torch.empty(B, 1, h, w, M, dtype=torch.bool, device=ref_feat.device)
    # (B, C, h, w, 1), voxel-major like the warped features, so that sums run along memory
    ref_all = ref_feat.permute(0, 2, 3, 1).contiguous().unsqueeze(3).permute(0, 4, 1, 2, 3)
    ref_sq_all = ref_all * ref_all
    samplers = [sampler_for(f, m) for f, m in zip(src_feats, src_masks or [None] * len(src_feats))]
    fields = [f.to(ref_feat.dtype) for f in fields]
    for m0 in range(0, M, chunk):
        mc = min(chunk, M - m0)
        # blocks sized for CPU caches; a GPU takes the chunk whole (fewer launches and syncs)
        rows = max(1, BLOCK_VOXELS // (B * w * mc)) if inplace and ref_feat.device.type == "cpu" else h
        for r0 in range(0, h, rows):
            r1 = min(r0 + rows, h)
            hyp = hyp_all[:, r0:r1, :, m0:m0 + mc].contiguous()  # (B, hb, w, mc)
            block = (slice(None), slice(None), slice(r0, r1), slice(None), slice(m0, m0 + mc))
            count = _block_variance(ref_all[:, :, r0:r1], ref_sq_all[:, :, r0:r1], samplers,
                                    [f.rows(r0, r1) for f in fields], hyp, out, block, inplace)
            seen[block] = count > 1.5
    if not bool(seen.all()):
        out = _fill_unseen(out, seen, inplace)
    return out, seen


def seen_around(seen: torch.Tensor, plane: torch.Tensor, radius: int) -> torch.Tensor:
    """(B, 1, h, w) bool: every hypothesis within `radius` planes of `plane` is seen by a source.

    seen: (B, 1, h, w, M) the cost volume's coverage; plane: (B, 1, h, w) integer index of a
    pixel's likeliest hypothesis. A pixel whose likeliest height lies next to heights no
    source sees was decided by the edge of the sources' coverage, not by a match: typically
    ground outside every source's footprint, where the estimate slides to the nearest height
    at which some source still sees the ray. radius < 0: every pixel passes.
    """
    if radius < 0:
        return torch.ones_like(plane, dtype=torch.bool)
    M = seen.shape[-1]
    offset = torch.arange(M, device=seen.device).view(1, 1, 1, 1, M) - plane.unsqueeze(-1)
    near = offset.abs() <= radius  # (B, 1, h, w, M)
    return ~(near & ~seen).any(dim=-1)


def _block_variance(ref: torch.Tensor, ref_sq: torch.Tensor, samplers: list[RowSampler | GridSampler],
                    fields: list[WarpField], hyp: torch.Tensor, out: torch.Tensor, block: tuple[slice, ...],
                    inplace: bool) -> torch.Tensor | int:
    """Write the variance of one block into out[block]; return its view counts.

    ref, ref_sq: (B, C, hb, w, 1) reference features and their squares; hyp: (B, hb, w, mc).
    The counts are (B, 1, hb, w, mc), or an int where every view sees the whole block.
    """
    total = total_sq = None
    whole = 1  # the reference and the sources that see every voxel of the block
    partial = None  # (B, 1, hb, w, mc): how many of the other sources see each voxel
    for sampler, field in zip(samplers, fields):
        warped, valid = warp_features(sampler, field, hyp)  # (B, C, hb, w, mc), (B, 1, hb, w, mc) or None
        if total is None:
            total_sq = torch.addcmul(ref_sq, warped, warped)
            total = warped.add_(ref) if inplace else warped + ref
        elif inplace:
            total.add_(warped)
            total_sq.addcmul_(warped, warped)
        else:
            total = total + warped
            total_sq = total_sq + warped * warped
        if valid is None:
            whole += 1
        elif partial is None:
            partial = valid
        else:
            partial = partial.add_(valid) if inplace else partial + valid
    count = whole if partial is None else (partial.add_(whole) if inplace else partial + whole)
    if inplace:
        mean = total.div_(count)
        out[block] = total_sq.div_(count).sub_(mean.mul_(mean))  # both voxel-major: a plain copy
    else:
        mean = total / count
        out[block] = total_sq / count - mean * mean
    return count


def _fill_unseen(volume: torch.Tensor, seen: torch.Tensor, inplace: bool) -> torch.Tensor:
    """Give voxels no source sees the mean cost of their pixel's seen hypotheses.

    With the reference alone a voxel's variance is 0, which would read as a perfect match;
    the mean of the pixel's other hypotheses (of the whole volume where the pixel has none)
    makes it neutral instead. volume: (B, C, h, w, M); seen: (B, 1, h, w, M) bool.
    Without autograd only the pixels with an unseen voxel are gathered and rewritten.
    """
    if not inplace:
        sf = seen.to(volume.dtype)
        n = sf.sum(dim=-1, keepdim=True)  # (B, 1, h, w, 1)
        weighted = volume * sf
        pixel_mean = weighted.sum(dim=-1, keepdim=True) / n.clamp(min=1.0)  # (B, C, h, w, 1)
        all_mean = weighted.sum(dim=(2, 3, 4), keepdim=True) / sf.sum(dim=(2, 3, 4), keepdim=True).clamp(min=1.0)
        fill = torch.where(n > 0, pixel_mean, all_mean)  # (B, C, h, w, 1)
        return torch.where(seen, volume, fill)
    # unseen voxels hold exactly 0 (the reference alone), so plain sums are sums over seen voxels
    voxels = volume.permute(0, 2, 3, 4, 1)  # (B, h, w, M, C), a view of the channels-last memory
    seen_v = seen[:, 0]  # (B, h, w, M)
    all_mean = voxels.sum(dim=(1, 2, 3)) / seen_v.sum(dim=(1, 2, 3)).clamp(min=1).to(volume.dtype)[:, None]  # (B, C)
    partial = ~seen_v.all(dim=-1)  # (B, h, w): pixels with an unseen voxel
    b, i, j = partial.nonzero(as_tuple=True)
    cols = voxels[b, i, j]  # (n, M, C)
    sf = seen_v[b, i, j].to(volume.dtype).unsqueeze(-1)  # (n, M, 1)
    n = sf.sum(dim=1, keepdim=True)  # (n, 1, 1)
    pixel_mean = (cols * sf).sum(dim=1, keepdim=True) / n.clamp(min=1.0)  # (n, 1, C)
    fill = torch.where(n > 0, pixel_mean, all_mean[b].unsqueeze(1))
    voxels[b, i, j] = torch.where(sf > 0, cols, fill)
    return volume
