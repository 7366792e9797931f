"""TS-SatMVSNet: the three-stage cascade, assembled from the modules of satpipe.mvs.

    images (N views) -> FPN features at 1/4, 1/2, 1
    stage s: hypotheses (uniform, then SIPM or uniform around the previous height)
             -> RPC warping + variance cost volume -> 3D U-Net -> softmax -> soft-argmin
             -> height correction (HCM, optional)
Heights handed to the warping are float64 metres; everything the network learns from is
relative: heights in GSD units above the scene's lowest height, images normalised per tile.
The switches `sipm` and `hcm` (and the training-only `slope_loss`) give the paper's
ablation: baseline (SatMVS UCS-Net with RPC warping), +SIPM, +HCM, full.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn
from torch.profiler import record_function

from satpipe.errors import ConfigError
from satpipe.geometry.rpc_torch import TorchRPC
from satpipe.mvs.cost_volume import seen_around, variance_cost_volume
from satpipe.mvs.features import FeaturePyramid
from satpipe.mvs.height_correction import HeightCorrection
from satpipe.mvs.hypotheses import MARGIN, first_stage_hypotheses, refined_hypotheses
from satpipe.mvs.regression import height_quantiles, regress_height
from satpipe.mvs.regularization import CostRegularization
from satpipe.mvs.warping import build_warp_lattices

SCALES = (4, 2, 1)
#: the input size must be a multiple of this (1/4 features, then two U-Net halvings)
SIZE_MULTIPLE = 16
ARCH_VERSION = 1


@dataclass
class ModelConfig:
    """Network settings. Fields in ARCH_FIELDS change the weights; the others may differ at inference."""

    planes: list[int] = field(default_factory=lambda: [64, 32, 8])
    feature_channels: int = 16
    feature_base: int = 8
    reg_base: int = 16
    sipm: bool = True
    hcm: bool = True
    slope_loss: bool = True
    slope_temperature: float = 1.0  # GSD units
    # stages 2-3 half-range = range_scale * sigma: one number for both, or [stage 2, stage 3]
    range_scale: float | list[float] = 1.5
    radius_floor_gsd: list[float] = field(default_factory=lambda: [4.0, 1.0])  # stages 2, 3
    # stage 2 also reaches the first stage's q and 1 - q height quantiles (0: H +/- r alone)
    range_quantile: float = 0.0
    warp_step: int = 32  # warp lattice spacing, full-resolution pixels
    warp_degree: int = 3  # warp polynomial degree in height
    plane_chunk: int = 16  # hypotheses warped at a time
    # a pixel's height is kept only if sources see every first-stage plane within this many
    # planes of its likeliest one (-1: no such test)
    coverage_planes: int = 3

    def stage_range_scale(self, stage: int) -> float:
        """range_scale of refined stage `stage` (1: the second stage, 2: the third)."""
        if isinstance(self.range_scale, list):
            return self.range_scale[stage - 1]
        return self.range_scale

    def validate(self) -> None:
        if len(self.planes) != 3 or any(p < 4 or p % 4 for p in self.planes):
            raise ConfigError(f"model.planes must be three multiples of 4 (>= 4), got {self.planes}")
        if len(self.radius_floor_gsd) != 2 or any(f <= 0 for f in self.radius_floor_gsd):
            raise ConfigError("model.radius_floor_gsd must be two positive numbers (stages 2 and 3)")
        if self.feature_channels < 1 or self.reg_base < 1 or self.feature_base < 1:
            raise ConfigError("model channel counts must be positive")
        scales = self.range_scale if isinstance(self.range_scale, list) else [self.range_scale] * 2
        if len(scales) != 2 or any(r <= 0 for r in scales) or self.slope_temperature <= 0:
            raise ConfigError("model.range_scale (one number or two, for stages 2 and 3) and "
                              "model.slope_temperature must be positive")
        if self.warp_step < 1 or not 1 <= self.warp_degree <= 6 or self.plane_chunk < 1:
            raise ConfigError("model.warp_step >= 1, 1 <= warp_degree <= 6 and plane_chunk >= 1 are required")
        if not 0.0 <= self.range_quantile < 0.5:
            raise ConfigError(f"model.range_quantile must be in [0, 0.5), got {self.range_quantile}")
        if self.coverage_planes < -1:
            raise ConfigError(f"model.coverage_planes must be >= -1, got {self.coverage_planes}")


ARCH_FIELDS = ("feature_channels", "feature_base", "reg_base", "hcm")


class TSSatMVSNet(nn.Module):
    """The network. forward() takes normalised images, TorchRPCs, the height range and the GSD."""

    def __init__(self, config: ModelConfig | None = None):
        super().__init__()
        self.config = config or ModelConfig()
        self.config.validate()
        c = self.config
        self.features = FeaturePyramid(c.feature_channels, c.feature_base)
        self.regularization = nn.ModuleList(CostRegularization(c.feature_channels, c.reg_base) for _ in SCALES)
        self.correction = nn.ModuleList(HeightCorrection() for _ in SCALES) if c.hcm else None

    def architecture(self) -> dict:
        """What the weights depend on: the ARCH_FIELDS, a version, and every parameter's name and shape."""
        arch = {k: getattr(self.config, k) for k in ARCH_FIELDS}
        arch["version"] = ARCH_VERSION
        arch["tensors"] = [[k, list(v.shape)] for k, v in self.state_dict().items()]
        return arch

    def architecture_hash(self) -> str:
        return hashlib.sha256(json.dumps(self.architecture(), sort_keys=True).encode()).hexdigest()[:16]

    def forward(self, images: list[torch.Tensor], rpcs: list[TorchRPC], height_range: torch.Tensor,
                gsd: torch.Tensor, masks: list[torch.Tensor | None] | None = None) -> dict:
        """Run the cascade.

        images: N tensors (B, 1, H_i, W_i), reference first, sizes multiples of 16, normalised.
        masks: optional N tensors (B, 1, H_i, W_i), 1 where an image has pixels (0 beyond its
        edges in a padded window, or on nodata); sources are not matched outside theirs.
        rpcs: N TorchRPC (B cameras each) valid in those images' pixel coordinates.
        height_range: (B, 2) metres (float64); gsd: (B,) metres (float64).
        Returns {"stages": [per stage: height (GSD units above lo), sigma (GSD units),
        confidence, covered; stage 1 also at_limit and seen_around], "height": (B, 1, H, W)
        metres float64, "confidence": (B, 1, H, W), "covered": (B, 1, H, W) bool, where a source
        sees the last stage's heights and, around the first stage's likeliest plane, every
        plane (`coverage_planes`), "at_limit": (B, 1, H/4, W/4) bool}.
        """
        c = self.config
        ref_img = images[0]
        B, _, H, W = ref_img.shape
        if H % SIZE_MULTIPLE or W % SIZE_MULTIPLE:
            raise ConfigError(f"reference size {W}x{H} is not a multiple of {SIZE_MULTIPLE}")
        lo = height_range[:, 0].to(torch.float64)
        hi = height_range[:, 1].to(torch.float64)
        gsd = gsd.to(torch.float64).reshape(B)
        pad = MARGIN * (hi - lo)
        with record_function("features"):
            feats = [self.features(img) for img in images]  # N x 3 levels
        src_sizes = [tuple(img.shape[-2:]) for img in images[1:]]
        src_masks = [[None] * 3 for _ in images[1:]]
        if masks is not None:  # per source and stage: the mask averaged onto the stage's grid
            # (none where the window is all image: the warping then skips its sampling)
            src_masks = [[None] * 3 if m is None or bool(m.all()) else
                         [F.avg_pool2d(m.to(images[0].dtype), f) if f > 1 else m.to(images[0].dtype) for f in SCALES]
                         for m in masks[1:]]
        with record_function("rpc_lattice"):
            lattices = build_warp_lattices(rpcs[0], rpcs[1:], src_sizes, H, W, lo - pad, hi + pad,
                                           step=c.warp_step, degree=c.warp_degree)
        stages = []
        center = sigma = extent = None
        # without autograd, each stage's volumes are freed as soon as they are used; the heap is
        # trimmed once per view (satpipe.mvs.inference), not here: a trim inside the pass
        # returns pages the next stage faults in again, a quarter of the tile's time
        inference = not torch.is_grad_enabled()
        for s, scale in enumerate(SCALES):
            ref_feat = feats[0][s]
            h, w = ref_feat.shape[-2:]
            with record_function("hypotheses"):
                if s == 0:
                    hyp = first_stage_hypotheses(lo, hi, c.planes[0], h, w)
                else:
                    center_up = F.interpolate(center, size=(h, w), mode="bilinear", align_corners=False)
                    sigma_up = F.interpolate(sigma, size=(h, w), mode="bilinear", align_corners=False)
                    reach = None
                    if s == 1 and extent is not None:  # (B, 1, h, w) metres each, onto this stage's grid
                        reach = tuple(F.interpolate(e, size=(h, w), mode="bilinear", align_corners=False)
                                      for e in extent)
                    hyp = refined_hypotheses(center_up, sigma_up, lo, hi, gsd, c.planes[s], sipm=c.sipm,
                                             range_scale=c.stage_range_scale(s),
                                             floor_gsd=c.radius_floor_gsd[s - 1], extent=reach)
            with record_function("cost_volume"):
                # each field in the padded pixel positions of its source's features at this stage
                fields = [lattice.in_pixels(*f[s].shape[-2:]).field(h, w, scale)
                          for lattice, f in zip(lattices, feats[1:])]
                volume, seen = variance_cost_volume(ref_feat, [f[s] for f in feats[1:]], fields, hyp,
                                                    chunk=c.plane_chunk, src_masks=[m[s] for m in src_masks])
                covered = seen.any(dim=-1)  # (B, 1, h, w): some source sees the pixel at some height
                del fields
            with record_function("regularization"):
                logits = self.regularization[s](volume)
            if inference:
                del volume  # (B, C, h, w, M): freed now, not when the next stage's volume is made
            with record_function("regression"):
                g = gsd.view(-1, 1, 1, 1)
                hyp_rel = ((hyp - lo.view(-1, 1, 1, 1)) / g).to(logits.dtype)  # GSD units above lo
                out = regress_height(logits, hyp_rel)
                height_rel = out["height"]
                if self.correction is not None:
                    height_rel = self.correction[s](height_rel)
            stages.append({"height": height_rel, "raw_height": out["height"], "sigma": out["sigma"],
                           "confidence": out["confidence"], "covered": covered})
            if s == 0:  # the most likely plane is one of the two outermost: the range may miss the terrain
                if c.range_quantile > 0:
                    extent = height_quantiles(out["prob"].detach(), hyp, c.range_quantile)
                best = out["prob"].argmax(dim=1, keepdim=True)
                stages[0]["at_limit"] = (best <= 1) | (best >= c.planes[0] - 2)
                stages[0]["seen_around"] = seen_around(seen, best, c.coverage_planes)
            del seen
            center = (lo.view(-1, 1, 1, 1) + g * height_rel.detach().to(torch.float64))
            sigma = g * out["sigma"].detach().to(torch.float64)
        final = stages[-1]
        # the product of the stages' confidences: a pixel is sure when every stage was sure
        # (on validation scenes it ranks errors better than the last stage's alone)
        confidence = final["confidence"]
        for st in stages[:-1]:
            confidence = confidence * F.interpolate(st["confidence"], size=(H, W), mode="bilinear",
                                                    align_corners=False)
        # covered at the last stage, and the first stage's likeliest height not at a coverage edge
        covered = final["covered"] & (F.interpolate(stages[0]["seen_around"].to(ref_img.dtype), size=(H, W),
                                                    mode="nearest") > 0.5)
        return {"stages": stages, "height": center, "confidence": confidence,
                "covered": covered, "at_limit": stages[0]["at_limit"]}
