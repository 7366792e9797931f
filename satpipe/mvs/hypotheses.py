"""Per-stage height hypotheses: uniform over the scene range, then H +/- r from the previous stage.

Stage 1 samples the scene's height range [lo, hi] with M_1 bin-centred planes. Later stages
centre on the previous (corrected, upsampled) height H with half-range
r = clamp(range_scale * sigma, floor, (hi - lo) / 2), the floor given in GSD units so that
fine stages never collapse to nothing; hypotheses are placed by SIPM (slope-guided) or
uniformly (baseline), then kept within the range widened by `margin`. Optionally the range
also reaches given heights below and above H (the previous stage's quantiles), each side
on its own.
"""

from __future__ import annotations

import torch

from satpipe.mvs.sipm import partition_hypotheses, plane_split, uniform_hypotheses
from satpipe.mvs.slope import slope_extrema

#: fraction of the scene height range added on both sides for the fine stages
MARGIN = 0.05


def first_stage_hypotheses(lo: torch.Tensor, hi: torch.Tensor, planes: int, h: int, w: int) -> torch.Tensor:
    """(B,) range in metres -> (B, M, h, w) float64 bin-centred planes."""
    m = torch.arange(planes, dtype=torch.float64, device=lo.device).view(1, -1, 1, 1)
    step = ((hi - lo) / planes).view(-1, 1, 1, 1)
    return (lo.view(-1, 1, 1, 1) + (m + 0.5) * step).expand(-1, -1, h, w)


def stage_radius(sigma: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor, gsd: torch.Tensor, range_scale: float,
                 floor_gsd: float) -> torch.Tensor:
    """Half-range r (B, 1, h, w) metres: range_scale * sigma, at least floor_gsd GSDs, at most half the range."""
    cap = ((hi - lo) / 2).view(-1, 1, 1, 1)
    return torch.minimum(torch.clamp(range_scale * sigma, min=0.0).maximum(floor_gsd * gsd.view(-1, 1, 1, 1)), cap)


def refined_hypotheses(center: torch.Tensor, sigma: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor,
                       gsd: torch.Tensor, planes: int, *, sipm: bool, range_scale: float,
                       floor_gsd: float, extent: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
    """Hypotheses (B, M, h, w) float64 metres around centre H (B, 1, h, w) metres, sigma in metres.

    extent: heights (B, 1, h, w) metres the range must reach below and above H besides
    H +/- r (`height_quantiles` of the previous stage), each side capped like r.
    """
    radius = stage_radius(sigma, lo, hi, gsd, range_scale, floor_gsd)
    radius_up = None
    if extent is not None:
        cap = ((hi - lo) / 2).view(-1, 1, 1, 1)
        radius_up = torch.minimum(torch.maximum(radius, extent[1] - center), cap)
        radius = torch.minimum(torch.maximum(radius, center - extent[0]), cap)
    if sipm:
        s_max, s_min = slope_extrema(center)
        hyp = partition_hypotheses(center, radius, plane_split(s_max, s_min, planes), planes, radius_up)
    else:
        hyp = uniform_hypotheses(center, radius, planes, radius_up)
    pad = MARGIN * (hi - lo).view(-1, 1, 1, 1)
    return torch.maximum(torch.minimum(hyp, hi.view(-1, 1, 1, 1) + pad), lo.view(-1, 1, 1, 1) - pad)
