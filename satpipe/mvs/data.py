"""Training and validation samples: WHU-TLC-layout folders and synthetic scene folders.

A source of data is a set of "view groups": views of the same ground, each with an image, an
RPC and (for the views that can be a reference) the true height each pixel sees.
  - WHU-TLC layout (`satpipe.io.whu_tlc`): every sample name is one small view group.
  - scene folders (`satpipe synth`): one large view group per scene, with its GT heights
    listed in scene.json products["gt_heights"].
A training sample is a random crop: a reference view (any view: view-order augmentation),
a P x P window of it with enough valid truth, and for every other view the window that
covers it over the sample's height range (satpipe.geometry.footprint.view_window), with
the RPCs cropped to match. Radiometric jitter (gain, gamma, noise, per view) comes before
the per-window normalisation the network always sees. Each sample's randomness comes from
(seed, epoch, index), so a run is reproducible and validation crops never change.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from satpipe.errors import ConfigError, InputError
from satpipe.geometry.rpc import RPCModel
from satpipe.geometry.rpc_torch import TorchRPC
from satpipe.mvs.radiometry import normalize_radiometry

log = logging.getLogger(__name__)

#: source windows and crops are padded to multiples of this (the network's size multiple)
MULTIPLE = 16


@dataclass
class DataConfig:
    """Where the samples come from and how they are cut."""

    whu_tlc: list[str] = field(default_factory=list)  # WHU-TLC-layout roots
    scenes: list[str] = field(default_factory=list)  # scene folders with gt/heights
    val_scenes: list[str] = field(default_factory=list)  # scene folders kept for validation
    train_split: str = "train"
    val_split: str = "val"
    patch: int = 128  # reference crop size (multiple of 16)
    source_size: int = 0  # fixed source window size (multiple of 16; 0: 1.5 patch + 32, rounded up)
    views: int = 3  # views per sample (reference + sources)
    crops_per_scene: int = 64  # crops drawn from each scene folder per epoch
    val_crops_per_scene: int = 8
    view_order: bool = True  # any view may be the reference
    jitter: bool = True  # radiometric jitter
    min_valid: float = 0.5  # least fraction of valid truth in a crop
    tight_range_prob: float = 0.5  # else the group's whole height range is searched

    def validate(self) -> None:
        if self.patch < 32 or self.patch % MULTIPLE:
            raise ConfigError(f"data.patch must be a multiple of {MULTIPLE} and >= 32, got {self.patch}")
        if self.source_size and (self.source_size < self.patch or self.source_size % MULTIPLE):
            raise ConfigError(f"data.source_size must be a multiple of {MULTIPLE} and >= data.patch")
        if self.views < 2:
            raise ConfigError("data.views must be at least 2")
        if not (self.whu_tlc or self.scenes):
            raise ConfigError("no training data: set data.whu_tlc and/or data.scenes")


@dataclass
class ViewGroup:
    """Views of one piece of ground."""

    name: str
    images: list[np.ndarray]  # (H, W) each, any numeric type
    rpcs: list[RPCModel]
    heights: list[np.ndarray | None]  # (H, W) float32, NaN invalid; None: cannot be a reference
    height_range: tuple[float, float]
    gsd: float


# ----------------------------------------------------------------------------- loading
def _gsd_of(rpc: RPCModel, width: int, height: int, alt: float) -> float:
    from satpipe.geometry.angles import ground_sampling_distance

    lon, lat = rpc.localization((width - 1) / 2.0, (height - 1) / 2.0, alt)
    return float(ground_sampling_distance(rpc, lon, lat, alt))


def load_whu_tlc(root: str | Path, split: str) -> list[ViewGroup]:
    """Every sample of a WHU-TLC-layout split as a view group."""
    from satpipe.io.whu_tlc import list_samples, read_sample

    groups = []
    for name in list_samples(root, split):
        s = read_sample(root, split, name)
        rpcs = [RPCModel.from_dict(d) for d in s.rpcs]
        finite = [h[np.isfinite(h)] for h in s.heights if np.isfinite(h).any()]
        if not finite:
            log.warning("%s/%s/%s has no valid heights; skipped", root, split, name)
            continue
        lo = min(float(f.min()) for f in finite)
        hi = max(float(f.max()) for f in finite)
        gsd = _gsd_of(rpcs[0], s.images[0].shape[1], s.images[0].shape[0], 0.5 * (lo + hi))
        groups.append(ViewGroup(f"{Path(root).name}/{split}/{name}", list(s.images), rpcs, list(s.heights),
                                (lo, hi), gsd))
    if not groups:
        raise InputError(f"no usable samples in split {split!r}", root)
    return groups


def load_scene_group(folder: str | Path) -> ViewGroup:
    """A synthetic (or any) scene folder whose scene.json lists products['gt_heights']."""
    from satpipe.io.raster import read_image_intensity, read_nodata_masked
    from satpipe.io.scene import load_scene

    scene = load_scene(folder)
    if "gt_heights" not in scene.products:
        raise InputError("scene lists no 'gt_heights' product: it cannot be used for training", folder)
    images, rpcs, heights = [], [], []
    for v in scene.views:
        images.append(read_image_intensity(v.image)[0])
        rpcs.append(v.rpc_model())
        try:
            heights.append(read_nodata_masked(scene.product_path("gt_heights", v.id)))
        except InputError:
            heights.append(None)
    gsd = scene.gsd or _gsd_of(rpcs[0], scene.views[0].width, scene.views[0].height, sum(scene.height_range) / 2)
    return ViewGroup(str(folder), images, rpcs, heights, scene.height_range, float(gsd))


# ------------------------------------------------------------------------------ crops
def _read_window(image: np.ndarray, x0: int, y0: int, w: int, h: int) -> tuple[np.ndarray, np.ndarray]:
    """Boundless window of an in-memory image: values (float32, 0 outside) and the inside mask."""
    out = np.zeros((h, w), np.float32)
    valid = np.zeros((h, w), bool)
    H, W = image.shape
    xa, ya, xb, yb = max(x0, 0), max(y0, 0), min(x0 + w, W), min(y0 + h, H)
    if xa < xb and ya < yb:
        out[ya - y0:yb - y0, xa - x0:xb - x0] = image[ya:yb, xa:xb]
        valid[ya - y0:yb - y0, xa - x0:xb - x0] = True
    return out, valid


def _round_up(n: int, m: int = MULTIPLE) -> int:
    return int(math.ceil(n / m) * m)


def default_source_size(patch: int) -> int:
    return _round_up(int(1.5 * patch) + 32)


def source_window(ref_rpc: RPCModel, ref_window: tuple[int, int, int, int], src_rpc: RPCModel,
                  lo: float, hi: float, margin: int = 8, size: int | None = None) -> tuple[int, int, int, int]:
    """(x0, y0, w, h) of the source covering the reference window over [lo, hi].

    Without `size`, the covering window rounded up to multiples of 16; with it, a size x size
    window centred on the covering one (fixed shapes keep CPU kernels cached; what falls
    outside is masked by the warping).
    """
    from satpipe.geometry.footprint import view_window

    x0, y0, w, h = view_window(ref_rpc, ref_window, src_rpc, lo, hi, margin)
    W, H = (size, size) if size else (_round_up(w), _round_up(h))
    return x0 - (W - w) // 2, y0 - (H - h) // 2, W, H


def _jitter(img: np.ndarray, valid: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Per-view gain, gamma and noise (before normalisation), as between real acquisitions."""
    v = img[valid]
    if v.size == 0:
        return img
    lo, hi = np.percentile(v, [1, 99])
    span = max(float(hi - lo), 1e-6)
    x = np.clip((img - lo) / span, 0.0, None)
    x = x ** rng.uniform(0.8, 1.25)
    x = x * rng.uniform(0.7, 1.4) + rng.normal(0.0, rng.uniform(0.0, 0.02), img.shape)
    return (x * span + lo).astype(np.float32)


def make_crop(group: ViewGroup, rng: np.random.Generator, *, patch: int, views: int, view_order: bool,
              jitter: bool, min_valid: float, tight_range_prob: float,
              source_size: int | None = None) -> dict[str, Any] | None:
    """One training sample cut from a view group, or None when no crop with enough truth was found."""
    candidates = [i for i, h in enumerate(group.heights) if h is not None]
    if not candidates or len(group.images) < views:
        return None
    ref = int(rng.choice(candidates)) if view_order else candidates[0]
    others = [i for i in range(len(group.images)) if i != ref]
    if view_order:
        rng.shuffle(others)
    order = [ref] + others[:views - 1]
    H, W = group.images[ref].shape
    gt_full = group.heights[ref]
    for _ in range(10):
        x0 = int(rng.integers(0, max(W - patch, 0) + 1))
        y0 = int(rng.integers(0, max(H - patch, 0) + 1))
        gt, inside = _read_window(np.nan_to_num(gt_full, nan=-1e30), x0, y0, patch, patch)
        ok = inside & (gt > -1e29)
        if ok.mean() >= min_valid:
            break
    else:
        return None
    gt = np.where(ok, gt, np.nan).astype(np.float32)
    g_lo, g_hi = float(np.nanmin(gt)), float(np.nanmax(gt))
    if rng.random() < tight_range_prob:
        span = max(g_hi - g_lo, 4 * group.gsd)
        lo = g_lo - span * rng.uniform(0.05, 0.6) - 2 * group.gsd
        hi = g_hi + span * rng.uniform(0.05, 0.6) + 2 * group.gsd
    else:  # the group's whole range, widened at random as real height priors are
        glo, ghi = group.height_range
        span = max(ghi - glo, 4 * group.gsd)
        lo = min(glo, g_lo - group.gsd) - span * rng.uniform(0.0, 0.5)
        hi = max(ghi, g_hi + group.gsd) + span * rng.uniform(0.0, 0.5)
    ref_rpc = group.rpcs[ref]
    images, masks, rpcs = [], [], []
    for k, vi in enumerate(order):
        if k == 0:
            win = (x0, y0, patch, patch)
        else:
            win = source_window(ref_rpc, (x0, y0, patch, patch), group.rpcs[vi], lo, hi, size=source_size)
        img, inside = _read_window(group.images[vi].astype(np.float32), *win)
        if jitter:
            img = _jitter(img, inside, rng)
        images.append(normalize_radiometry(img, inside))
        masks.append(inside)
        rpcs.append(group.rpcs[vi].cropped(win[0], win[1]).to_dict())
    return {"images": images, "masks": masks, "rpcs": rpcs, "height_range": (lo, hi), "gsd": group.gsd, "gt": gt,
            "name": group.name, "window": (x0, y0)}


class CropDataset(torch.utils.data.Dataset):
    """`length` crops drawn from view groups; crop i of epoch e depends only on (seed, e, i)."""

    def __init__(self, groups: list[ViewGroup], length: int, *, seed: int, patch: int, views: int,
                 augment: bool, min_valid: float = 0.5, tight_range_prob: float = 0.5, source_size: int = 0):
        if not groups:
            raise InputError("no view groups to draw samples from")
        self.groups = groups
        self.length = int(length)
        self.seed = int(seed)
        self.epoch = 0
        self.kw = dict(patch=patch, views=views, view_order=augment, jitter=augment, min_valid=min_valid,
                       tight_range_prob=tight_range_prob, source_size=source_size or default_source_size(patch))

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, index: int) -> dict[str, Any]:
        for attempt in range(20):
            rng = np.random.default_rng([self.seed, self.epoch, index, attempt])
            group = self.groups[int(rng.integers(len(self.groups)))] if attempt or len(self.groups) == 1 \
                else self.groups[index % len(self.groups)]
            crop = make_crop(group, rng, **self.kw)
            if crop is not None:
                return crop
        raise InputError(f"could not cut a crop with enough valid truth (sample {index}); "
                         "check the data's ground-truth heights and data.patch")


def collate(samples: list[dict[str, Any]]) -> dict[str, Any]:
    """Stack samples: sources padded (right/bottom) to the batch's largest window of each view."""
    n_views = len(samples[0]["images"])
    images, masks = [], []
    for k in range(n_views):
        h = max(s["images"][k].shape[0] for s in samples)
        w = max(s["images"][k].shape[1] for s in samples)
        batch = np.zeros((len(samples), 1, h, w), np.float32)
        mask = np.zeros((len(samples), 1, h, w), np.float32)
        for b, s in enumerate(samples):
            im = s["images"][k]
            batch[b, 0, :im.shape[0], :im.shape[1]] = im
            mask[b, 0, :im.shape[0], :im.shape[1]] = s["masks"][k]
        images.append(torch.from_numpy(batch))
        masks.append(torch.from_numpy(mask))
    rpcs = [TorchRPC.from_models([s["rpcs"][k] for s in samples]) for k in range(n_views)]
    gt = torch.from_numpy(np.stack([s["gt"] for s in samples])[:, None])
    return {
        "images": images,
        "masks": masks,  # 1 where a window holds image pixels
        "rpcs": rpcs,
        "height_range": torch.tensor([s["height_range"] for s in samples], dtype=torch.float64),
        "gsd": torch.tensor([s["gsd"] for s in samples], dtype=torch.float64),
        "gt": torch.nan_to_num(gt, nan=0.0),
        "valid": torch.isfinite(gt),
        "names": [s["name"] for s in samples],
    }


def build_groups(config: DataConfig, split: str) -> list[ViewGroup]:
    """The view groups of the training ('train') or validation ('val') data."""
    groups: list[ViewGroup] = []
    for root in config.whu_tlc:
        sp = config.train_split if split == "train" else config.val_split
        if (Path(root) / sp).is_dir():
            groups += load_whu_tlc(root, sp)
        elif split == "train":
            raise InputError(f"no split {sp!r} in this WHU-TLC folder", root)
    for folder in (config.scenes if split == "train" else config.val_scenes):
        groups.append(load_scene_group(folder))
    return groups
