"""From a stage's logits to its height, spread and confidence (soft-argmin).

P = softmax over the M hypotheses d_m; H = sum P_m d_m; sigma = sqrt(sum P_m (d_m - H)^2),
the spread that sets the next stage's range; confidence = the probability mass of the
hypotheses within 1.5 planes of the expected plane index (about four planes, as CasMVSNet).
"""

from __future__ import annotations

import torch


def regress_height(logits: torch.Tensor, hypotheses: torch.Tensor) -> dict[str, torch.Tensor]:
    """logits, hypotheses: (B, M, h, w) -> height, sigma, confidence: (B, 1, h, w) and prob (B, M, h, w)."""
    prob = torch.softmax(logits, dim=1)
    height = (prob * hypotheses).sum(dim=1, keepdim=True)
    var = (prob * (hypotheses - height) ** 2).sum(dim=1, keepdim=True)
    sigma = torch.sqrt(var.clamp(min=1e-12))
    m = torch.arange(prob.shape[1], device=prob.device, dtype=prob.dtype).view(1, -1, 1, 1)
    index = (prob * m).sum(dim=1, keepdim=True)
    near = ((m - index).abs() <= 1.5).to(prob.dtype)
    confidence = (prob * near).sum(dim=1, keepdim=True)
    return {"prob": prob, "height": height, "sigma": sigma, "confidence": confidence}


def height_quantiles(prob: torch.Tensor, hypotheses: torch.Tensor, q: float) -> tuple[torch.Tensor, torch.Tensor]:
    """The hypotheses at which the cumulative probability first reaches q and 1 - q: (B, 1, h, w) each.

    prob: (B, M, h, w) softmax over increasing hypotheses (B, M, h, w). Where a second mode
    holds more than q of the mass (a gorge floor under the rim the stage favoured), the
    quantiles reach it though the mean and spread do not.
    """
    cdf = prob.cumsum(dim=1)
    last = prob.shape[1] - 1
    low = (cdf < q).sum(dim=1, keepdim=True).clamp(max=last)
    high = (cdf < 1.0 - q).sum(dim=1, keepdim=True).clamp(max=last)
    return hypotheses.gather(1, low), hypotheses.gather(1, high)
