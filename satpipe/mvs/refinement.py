"""Image-guided height refinement: sharpens a view's heights where its image shows the edge.

TS-SatMVSNet's heights are the surface blurred by about two pixels (costs are matched over
feature windows and smoothed by 3D U-Nets): roof edges and cliff tops spread into ramps four
to six pixels wide, while the reference image keeps them sharp. A small 2D network (dilated
residual convolutions, about 27k parameters) reads the image and the heights around each
pixel and moves the height, but only within the range its 5x5 neighbourhood already spans:
it can turn a ramp into a step, never invent a height the network did not find nearby.
Everything it reads is local (the image normalised by its 15x15 mean and spread, or that
image's gradient magnitude, or nothing of it: `image_input`; heights relative to their 9x9
mean in GSD units; the confidence), so a block refined with `margin()` pixels of context
around it gives the values the whole image would.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from satpipe.config import from_dict
from satpipe.errors import ConfigError, InputError
from satpipe.io.atomic import atomic_path

FORMAT = "satpipe.height_refiner.weights/1"
DEFAULT_NAME = "height_refiner.pt"


@dataclass
class RefinerConfig:
    """The refiner's shape (fixed by its weights)."""

    channels: int = 24
    dilations: list[int] = field(default_factory=lambda: [1, 2, 4, 8, 1])
    image_window: int = 15  # the image is normalised by its mean and spread over this window
    height_window: int = 9  # heights are read relative to their mean over this window
    clamp_window: int = 5  # a refined height stays within the min..max of this window
    #: what it reads of the image: the normalised intensity, its gradient magnitude (edges
    #: without their sign: bright and dark say nothing of high and low), or nothing
    image_input: Literal["intensity", "gradient", "none"] = "intensity"

    def validate(self) -> None:
        if self.channels < 1 or not self.dilations or any(d < 1 for d in self.dilations):
            raise ConfigError("refiner: channels >= 1 and dilations (>= 1 each) are required")
        if any(w < 1 or w % 2 == 0 for w in (self.image_window, self.height_window, self.clamp_window)):
            raise ConfigError("refiner: image_window, height_window and clamp_window must be odd and >= 1")
        if self.image_input not in ("intensity", "gradient", "none"):
            raise ConfigError(f"refiner: image_input must be intensity, gradient or none, got {self.image_input!r}")

    def margin(self) -> int:
        """Pixels of context a refined pixel depends on, on each side."""
        convs = 2 + sum(self.dilations)  # input and output convolutions, then the dilated blocks
        image = self.image_window // 2 + (1 if self.image_input == "gradient" else 0)
        return convs + max(image, self.height_window // 2) + self.clamp_window // 2


def _local_mean(x: torch.Tensor, valid: torch.Tensor, window: int) -> torch.Tensor:
    """(B, 1, H, W) mean of x over the valid pixels of each window (0 where none is)."""
    pad = window // 2
    num = F.avg_pool2d(torch.where(valid, x, 0.0), window, 1, pad, count_include_pad=False)
    den = F.avg_pool2d(valid.to(x.dtype), window, 1, pad, count_include_pad=False)
    return num / den.clamp_min(1e-6)


class HeightRefiner(nn.Module):
    """(image, heights, confidence, GSD) -> refined heights, all (B, 1, H, W)."""

    def __init__(self, config: RefinerConfig | None = None):
        super().__init__()
        self.config = config or RefinerConfig()
        self.config.validate()
        c = self.config.channels
        self.inp = nn.Conv2d(3 if self.config.image_input == "none" else 4, c, 3, padding=1)
        self.blocks = nn.ModuleList(nn.Conv2d(c, c, 3, padding=d, dilation=d) for d in self.config.dilations)
        self.out = nn.Conv2d(c, 1, 3, padding=1)
        nn.init.zeros_(self.out.weight)  # starts as the identity
        nn.init.zeros_(self.out.bias)

    def forward(self, image: torch.Tensor, heights: torch.Tensor, confidence: torch.Tensor,
                gsd: torch.Tensor) -> torch.Tensor:
        """image: raw intensities, NaN where none; heights: metres (float32 or 64), NaN where
        invalid; confidence: 0..1; gsd: (B,) metres. Returns heights, NaN where the input's are."""
        cfg = self.config
        g = gsd.to(torch.float64).view(-1, 1, 1, 1)
        img = image.to(torch.float64)
        seen = torch.isfinite(img)
        mean = _local_mean(img, seen, cfg.image_window)
        spread = (_local_mean(torch.where(seen, (img - mean) ** 2, 0.0), seen, cfg.image_window)).sqrt()
        img_n = torch.where(seen, (img - mean) / (spread + 1e-3 * mean.abs() + 1e-6), 0.0).clamp(-10, 10)
        h = heights.to(torch.float64)
        valid = torch.isfinite(h)
        around = _local_mean(h, valid, cfg.height_window)
        h_rel = torch.where(valid, (h - around) / g, 0.0).clamp(-20, 20)
        conf = torch.where(valid, torch.nan_to_num(confidence.to(torch.float64)), 0.0)
        if cfg.image_input == "gradient":  # central differences of the normalised image (0 where unseen)
            padded = F.pad(img_n, (1, 1, 1, 1), mode="replicate")
            gx = padded[..., 1:-1, 2:] - padded[..., 1:-1, :-2]
            gy = padded[..., 2:, 1:-1] - padded[..., :-2, 1:-1]
            img_n = torch.where(seen, torch.hypot(gx, gy), 0.0)
        channels = [h_rel, conf, valid.to(torch.float64)] if cfg.image_input == "none" else \
            [img_n, h_rel, conf, valid.to(torch.float64)]
        x = torch.cat(channels, 1).to(self.inp.weight.dtype)  # (B, 3 or 4, H, W)
        y = F.relu(self.inp(x))
        for block in self.blocks:
            y = F.relu(y + block(y))
        step = self.out(y).to(torch.float64) * g  # metres
        filled = torch.where(valid, h, around)
        pad = cfg.clamp_window // 2
        lo = -F.max_pool2d(-filled, cfg.clamp_window, 1, pad)
        hi = F.max_pool2d(filled, cfg.clamp_window, 1, pad)
        refined = torch.minimum(torch.maximum(h + step, lo), hi)
        return torch.where(valid, refined, h).to(heights.dtype)


def refine_block(refiner: HeightRefiner, image: np.ndarray, heights: np.ndarray, confidence: np.ndarray,
                 gsd: float, device: torch.device | str = "cpu") -> np.ndarray:
    """(h, w) arrays -> refined (h, w) float64 heights (NaN kept)."""
    def t(a: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(a, dtype=np.float64))[None, None].to(device)

    with torch.no_grad():
        out = refiner(t(image), t(heights), t(confidence), torch.tensor([gsd], dtype=torch.float64, device=device))
    return out[0, 0].cpu().numpy()


def default_refiner_path() -> Path:
    """The refiner weights shipped in the package (satpipe/weights/height_refiner.pt)."""
    return Path(str(resources.files("satpipe") / "weights" / DEFAULT_NAME))


def save_refiner(refiner: HeightRefiner, path: str | os.PathLike, info: dict[str, Any] | None = None) -> Path:
    """Write a refiner weights file atomically (float32 tensors, CPU)."""
    payload = {"format": FORMAT, "config": dataclasses.asdict(refiner.config),
               "state_dict": {k: v.detach().to("cpu").clone() for k, v in refiner.state_dict().items()},
               "info": dict(info or {})}
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)
    return Path(path)


def load_refiner(path: str | os.PathLike | None = None,
                 device: str | torch.device = "cpu") -> tuple[HeightRefiner, dict[str, Any]]:
    """The refiner of a weights file (default: the shipped one), in eval mode, and its info."""
    path = Path(path) if path is not None else default_refiner_path()
    if not path.exists():
        raise InputError("refiner weights file not found", path)
    from satpipe.mvs.weights_file import read_payload

    payload = read_payload(path, FORMAT, "height-refiner")
    try:
        refiner = HeightRefiner(from_dict(RefinerConfig, payload.get("config") or {}))
        refiner.load_state_dict(payload["state_dict"], strict=True)
    except (ConfigError, RuntimeError, KeyError, TypeError) as exc:
        raise InputError(f"refiner weights of another shape ({str(exc).splitlines()[0][:160]})", path) from None
    if not all(torch.isfinite(t).all() for t in refiner.state_dict().values()):
        raise InputError("refiner weights hold NaN or infinite values", path)
    info = payload.get("info")
    return refiner.to(device).eval(), dict(info) if isinstance(info, dict) else {}
