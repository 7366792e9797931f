"""Slope-guided interval partition (SIPM): where to put a stage's hypotheses around H.

A pixel's range [H - r, H + r] is split into a lower part [H - r, H] and an upper part
[H, H + r]. The M hypotheses are shared between them in proportion to how far the pixel's
3x3 patch falls below (S_min) and rises above (S_max) the centre:
    M_up = round(M * S_max / (S_max + S_min)), clamped to [1, M - 1], M_down = M - M_up,
with an even split on flat ground (S_max + S_min = 0). Inside each part the hypotheses sit
at the centres of equal sub-intervals, so they are strictly increasing and an even split
gives exactly the uniform bin-centred hypotheses of the baseline.
"""

from __future__ import annotations

import torch


def plane_split(s_max: torch.Tensor, s_min: torch.Tensor, planes: int, eps: float = 1e-6) -> torch.Tensor:
    """(B, 1, h, w) slope extrema -> (B, 1, h, w) int64 number of hypotheses in the upper part."""
    total = s_max + s_min
    frac = torch.where(total > eps, s_max / total.clamp(min=eps), torch.full_like(total, 0.5))
    up = torch.round(frac * planes).long()
    if planes % 2 == 1:
        up = torch.where(total > eps, up, torch.full_like(up, planes // 2))
    return up.clamp(1, planes - 1)


def partition_hypotheses(center: torch.Tensor, radius: torch.Tensor, n_up: torch.Tensor, planes: int,
                         radius_up: torch.Tensor | None = None) -> torch.Tensor:
    """Hypotheses (B, M, h, w) from centre H, half-range r (B, 1, h, w) and the upper count n_up.

    radius_up: the upper part's extent where it differs from the lower one's (r below H,
    radius_up above); None: r on both sides.
    """
    m = torch.arange(planes, device=center.device, dtype=center.dtype).view(1, -1, 1, 1)
    n_down = (planes - n_up).to(center.dtype)
    n_up = n_up.to(center.dtype)
    lower = center - radius + (m + 0.5) * radius / n_down
    upper = center + (m - n_down + 0.5) * (radius if radius_up is None else radius_up) / n_up
    return torch.where(m < n_down, lower, upper)


def uniform_hypotheses(center: torch.Tensor, radius: torch.Tensor, planes: int,
                       radius_up: torch.Tensor | None = None) -> torch.Tensor:
    """The baseline: M bin-centred hypotheses over [H - r, H + r] (H + radius_up above), (B, M, h, w)."""
    m = torch.arange(planes, device=center.device, dtype=center.dtype).view(1, -1, 1, 1)
    return center - radius + (m + 0.5) * ((radius + (radius if radius_up is None else radius_up)) / planes)
