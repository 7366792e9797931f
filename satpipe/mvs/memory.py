"""Peak memory of one inference tile, and the largest tile that fits the memory at hand.

A tile's forward pass holds, at its peak, the cost volume of its largest stage with the
U-Net's activations on it (bytes per voxel), and the image features of the reference tile
and of every source window (bytes per pixel: the 1, 1/2 and 1/4 pyramid levels and their
row tables). The constants are measured on CPU, float32, with the inference
path (no autograd): `bench/infer.py --memory-model` runs single tiles of several sizes and
view counts in fresh processes and fits them by least squares. `SAFETY` covers what the fit
leaves out (allocator slack, the GDAL block cache, the rasters being written).
"""

from __future__ import annotations

from dataclasses import dataclass

from satpipe.errors import ResourceError

SCALES = (4, 2, 1)
MIB = 1 << 20

#: fitted by `bench/infer.py --memory-model` over 8 tiles of 256-1024 px, 2-3 views, three
#: plane sets, after inference began sampling through row tables (satpipe.mvs.sampling:
#: one zero-bordered copy of each source's features per stage); times SAFETY they cover
#: every measured peak, the tightest by 15 % (docs/benchmarks.md, "## infer", run 11)
BYTES_PER_VOXEL = 118.0
BYTES_PER_PIXEL = 157.0
FIXED_BYTES = 111.0 * MIB
SAFETY = 1.25
#: tiles are not shrunk below this side (smaller tiles are mostly overlap)
MIN_TILE = 128


def stage_voxels(tile_w: int, tile_h: int, planes: list[int]) -> int:
    """Voxels of the largest stage's cost volume: planes x the stage grid (1/4, 1/2, 1)."""
    return max(p * (tile_w // f) * (tile_h // f) for p, f in zip(planes, SCALES))


def tile_peak_bytes(tile_w: int, tile_h: int, planes: list[int], window_pixels: list[int]) -> float:
    """Estimated peak bytes of one tile's forward pass (the fit, without the safety factor).

    window_pixels: the pixels of each source window the tile reads.
    """
    pixels = tile_w * tile_h + sum(window_pixels)
    return FIXED_BYTES + BYTES_PER_VOXEL * stage_voxels(tile_w, tile_h, planes) + BYTES_PER_PIXEL * pixels


@dataclass(frozen=True)
class TileFit:
    """The tile size chosen and what it needs, for the log and the error message."""

    tile: int
    needed_bytes: float  # with the safety factor
    available_bytes: float
    shrunk_from: int | None  # the requested tile when it did not fit


def fit_tile(tile: int, needed, available_bytes: float, multiple: int = 16, path=None) -> TileFit:
    """The requested tile if it fits, else the largest smaller one (multiples of `multiple`).

    needed(tile) -> peak bytes of a tile of that size (the fit above, for that tile's plan).
    Raises ResourceError naming the tile size and the memory needed when not even
    `MIN_TILE` (or the requested tile, if smaller) fits; `path` is the image it names.
    """
    need = SAFETY * needed(tile)
    if need <= available_bytes:
        return TileFit(tile, need, available_bytes, None)
    smallest = min(tile, MIN_TILE)
    t = tile
    while t > smallest:
        t = max(smallest, (int(t * 0.75) // multiple) * multiple)
        need_t = SAFETY * needed(t)
        if need_t <= available_bytes:
            return TileFit(t, need_t, available_bytes, tile)
    smaller = (f" and even a {smallest}-pixel tile about {SAFETY * needed(smallest) / MIB:.0f} MiB"
               if smallest < tile else "")
    raise ResourceError(f"not enough memory for inference: a {tile}-pixel tile needs about {need / MIB:.0f} MiB"
                        f"{smaller}, but only {available_bytes / MIB:.0f} MiB are available (free some memory, "
                        f"or use fewer planes or sources)", path)


def available_bytes(limit_gib: float = 0.0) -> float:
    """Memory a tile may use: what the system has available now, capped by `limit_gib` when > 0.

    On a Dask worker with a memory limit it is also capped by what the worker may still
    take before its nanny stops it: the workers of one machine share its memory, so the
    machine's free memory alone would let each of them plan for all of it.
    """
    import psutil

    avail = float(psutil.virtual_memory().available)
    headroom = dask_worker_headroom()
    if headroom is not None:
        avail = min(avail, headroom)
    return min(avail, limit_gib * (1 << 30)) if limit_gib > 0 else avail


def current_dask_worker():
    """The Dask worker this code runs on, or None (no import cost where distributed is not loaded)."""
    import sys

    if "distributed" not in sys.modules:
        return None
    from distributed import get_worker

    try:
        return get_worker()
    except ValueError:
        return None


def dask_worker_headroom() -> float | None:
    """Bytes this Dask worker may still use (its limit times the terminate fraction, less its RSS).

    None outside a worker, or for a worker without a memory limit.
    """
    worker = current_dask_worker()
    manager = getattr(worker, "memory_manager", None)
    limit = getattr(manager, "memory_limit", None)
    if not limit:
        return None
    import dask
    import psutil

    fraction = dask.config.get("distributed.worker.memory.terminate", 0.95) or 1.0  # False: never stopped
    return max(0.0, float(limit) * fraction - float(psutil.Process().memory_info().rss))
