"""A second inference pass on views upsampled by an integer factor, averaged into the first.

The network's heights come out smoother than the surface by about two of its pixels (ridges
low, valleys high, the edges of steps blurred). Inferred on the views resampled to F times
as many pixels per side (bicubic; RPCs scaled to match; the GSD divided by F), that blur
shrinks to about 2/F of a view pixel; where texture is weak, the finer pass sees less of it
per pixel and is noisier. The two passes are therefore averaged: a view pixel gets the mean
of its first-pass height and the mean of its F x F fine heights where all of those are
valid and the two differ by at most `max_difference` (a couple of GSD: the fine pass's
outliers on weak texture would otherwise make the views disagree), and its first-pass
height alone elsewhere (confidence likewise). The blur matters only where the surface bends
(its error is about sigma^2 / 2 times the Laplacian, sigma ~ 2 px), and on smooth slopes the
fine pass's noise would outweigh it, so the fine pass's weight is one half where the first
pass's Laplacian (of its 3x3 mean) reaches `curvature` and falls in proportion below it.
Memory stays at a few strips of rows: the upsampled images are written in strips, and the
averaging reads both height maps in strips.
"""

from __future__ import annotations

from contextlib import ExitStack
from pathlib import Path

import numpy as np
from rasterio.errors import RasterioIOError
from rasterio.windows import Window

from satpipe.errors import InputError, ResourceError
from satpipe.io.raster import open_raster, read_intensity
from satpipe.mvs.inference import ViewInput, ViewResult, infer_view, open_view_raster
from satpipe.mvs.view_strips import write_view_strips


def write_upsampled(view: ViewInput, factor: int, path: Path, strip_rows: int = 64) -> ViewInput:
    """The view resampled to `factor` times its pixels per side (bicubic, pixel-centre aligned), with its RPC.

    A fine pixel is valid (else NaN) where the 3x3 source pixels around it are all valid, so no
    value interpolated from nodata is matched. Written in strips of `strip_rows` source rows,
    each read with two rows of margin: the same values as resampling the whole image at once.
    """
    import cv2
    from scipy.ndimage import binary_erosion

    w, h = view.width * factor, view.height * factor
    rpc = view.rpc.scaled(1.0 / factor)
    with ExitStack() as stack:
        src = stack.enter_context(open_raster(view.image))
        dst = open_view_raster(stack, path, w, h, "float32", float("nan"), rpc, "intensity", None)
        for r0 in range(0, view.height, strip_rows):
            r1 = min(r0 + strip_rows, view.height)
            a, b = max(r0 - 2, 0), min(r1 + 2, view.height)
            try:
                values, valid = read_intensity(src, Window(0, a, view.width, b - a))
            except RasterioIOError:
                raise InputError("pixels could not be read: file truncated or corrupt?", view.image) from None
            values = np.where(valid, values, 0.0).astype(np.float32)
            fine = cv2.resize(values, (w, (b - a) * factor), interpolation=cv2.INTER_CUBIC)
            sure = binary_erosion(valid, np.ones((3, 3), bool), border_value=1)
            sure = sure.repeat(factor, axis=0).repeat(factor, axis=1)
            rows = slice((r0 - a) * factor, (r1 - a) * factor)
            dst.write(np.where(sure, fine, np.nan)[rows], 1, window=Window(0, r0 * factor, w, (r1 - r0) * factor))
    return ViewInput(view.id, path, rpc, w, h)


def _block_mean(fine: np.ndarray, factor: int) -> np.ndarray:
    """(h F, w F) -> (h, w) means of F x F blocks; NaN where any of a block is."""
    h, w = fine.shape[0] // factor, fine.shape[1] // factor
    return fine[:h * factor, :w * factor].reshape(h, factor, w, factor).mean(axis=(1, 3))


def fine_weight(heights: np.ndarray, curvature: float) -> np.ndarray:
    """(h, w) weights of the fine pass, from first-pass heights with two rows and columns of margin.

    heights: (h + 4, w + 4) metres. One half where |Laplacian| of the 3x3 mean reaches
    `curvature` (metres per pixel^2), in proportion below; 0 where the 5x5 around a pixel
    holds a NaN; one half everywhere when `curvature` <= 0.
    """
    from scipy.ndimage import laplace, uniform_filter

    h, w = heights.shape[0] - 4, heights.shape[1] - 4
    if curvature <= 0:
        return np.full((h, w), 0.5)
    finite = np.isfinite(heights)
    smooth = uniform_filter(np.where(finite, heights, 0.0), 3, mode="nearest")
    bend = np.abs(laplace(smooth, mode="nearest"))[2:-2, 2:-2]
    whole = uniform_filter(finite.astype(np.float64), 5, mode="constant", cval=1.0)[2:-2, 2:-2] > 1 - 1e-9
    return np.where(whole, 0.5 * np.minimum(1.0, bend / curvature), 0.0)


def average_passes(ref: ViewInput, first: tuple[Path, Path], fine: tuple[Path, Path], factor: int,
                   max_difference: float, curvature: float, out_heights: Path, out_confidence: Path,
                   out_slope: Path | None = None, out_slope_direction: Path | None = None,
                   strip_rows: int = 256) -> int:
    """Write the weighted mean of the first pass (heights, confidence) and the block means of the
    fine one (`fine_weight`) where those heights differ by at most `max_difference` metres; the
    first pass elsewhere. `curvature` in metres per pixel^2.

    Returns the number of valid pixels (those of the first pass). Slope maps, when asked,
    are computed on the averaged heights (each strip read with a row of margin).
    """
    with ExitStack() as stack:
        first_h, first_c = (stack.enter_context(open_raster(p)) for p in first)
        fine_h, fine_c = (stack.enter_context(open_raster(p)) for p in fine)

        def averaged(a: int, b: int) -> tuple[np.ndarray, np.ndarray]:
            wide = first_h.read(1, window=Window(-2, a - 2, ref.width + 4, b - a + 4), boundless=True,
                                fill_value=np.nan).astype(np.float64)
            h1, c1 = wide[2:-2, 2:-2], first_c.read(1, window=Window(0, a, ref.width, b - a)).astype(np.float64)
            fine_win = Window(0, a * factor, ref.width * factor, (b - a) * factor)
            h2, c2 = (_block_mean(ds.read(1, window=fine_win).astype(np.float64), factor) for ds in (fine_h, fine_c))
            with np.errstate(invalid="ignore"):
                both = np.isfinite(h2) & np.isfinite(c2) & (np.abs(h2 - h1) <= max_difference)
            w = np.where(both, fine_weight(wide, curvature), 0.0)
            return (np.where(both, (1 - w) * h1 + w * h2, h1), np.where(both, (1 - w) * c1 + w * c2, c1))

        return write_view_strips(ref, averaged, out_heights, out_confidence, out_slope, out_slope_direction,
                                 strip_rows)


def upsampled_pass(model, ref: ViewInput, sources: list[ViewInput], height_range: tuple[float, float], gsd: float,
                   factor: int, first: ViewResult, workdir: Path, out_heights: Path, out_confidence: Path, *,
                   max_difference_gsd: float = 2.0, curvature_gsd: float = 0.05,
                   coarse: tuple[np.ndarray, int, float] | None = None,
                   out_slope: Path | None = None, out_slope_direction: Path | None = None,
                   **infer_options) -> ViewResult:
    """Infer the view again at `factor` times its resolution and write the average of both passes
    (where they differ by at most `max_difference_gsd` GSD; the fine pass weighing one half where
    the first's Laplacian reaches `curvature_gsd` GSD per pixel^2, less where it bends less).

    `first` is the first pass's result (its rasters in workdir or elsewhere, not the outputs);
    a coarse pass's map serves this pass too (its factor times `factor`), so both passes
    search the same heights. infer_options go to `infer_view` (tile, overlap, device, ...).
    """
    workdir.mkdir(parents=True, exist_ok=True)
    fine_views = [write_upsampled(v, factor, workdir / f"view_{v.id}.tif") for v in [ref, *sources]]
    fine_coarse = (coarse[0], coarse[1] * factor, coarse[2]) if coarse is not None else None
    try:
        fine = infer_view(model, fine_views[0], fine_views[1:], height_range, gsd / factor,
                          workdir / "fine_heights.tif", workdir / "fine_confidence.tif", coarse=fine_coarse,
                          **infer_options)
    except ResourceError as exc:  # name the user's image, not the upsampled copy
        raise ResourceError(f"{exc.problem} (upsampled pass at {factor}x)", ref.image) from None
    n_valid = average_passes(ref, (first.heights, first.confidence), (fine.heights, fine.confidence), factor,
                             max_difference_gsd * gsd, curvature_gsd * gsd, out_heights, out_confidence, out_slope,
                             out_slope_direction)
    return ViewResult(heights=out_heights, confidence=out_confidence, valid_fraction=n_valid / (ref.width * ref.height),
                      at_range_limit=first.at_range_limit, tiles=first.tiles + fine.tiles,
                      search_range_m=first.search_range_m, seconds=first.seconds + fine.seconds)
