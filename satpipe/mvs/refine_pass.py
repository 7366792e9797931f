"""The refiner (satpipe.mvs.refinement) over a whole view: heights already inferred -> refined rasters.

Read and refined in strips of rows, each cut into column blocks, every piece with the
refiner's margin of context around it (boundless reads, NaN beyond the image), so memory
stays at a block whatever the image size and the pieces join without seams.
"""

from __future__ import annotations

import time
from contextlib import ExitStack
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from rasterio.windows import Window

from satpipe.io.raster import open_raster
from satpipe.mvs.inference import ViewInput, ViewResult, read_window
from satpipe.mvs.refinement import HeightRefiner, refine_block
from satpipe.mvs.view_strips import write_view_strips


def refine_view(refiner: HeightRefiner, ref: ViewInput, gsd: float, first: ViewResult, out_heights: Path,
                out_confidence: Path, out_slope: Path | None = None, out_slope_direction: Path | None = None,
                device: torch.device | str = "cpu", block: int = 512, strip_rows: int = 128) -> ViewResult:
    """Write the refined heights of `first` (its confidence unchanged) and, when asked, slope maps of them."""
    t0 = time.perf_counter()
    m = refiner.config.margin()
    with ExitStack() as stack:
        image = stack.enter_context(open_raster(ref.image))
        heights, confidence = (stack.enter_context(open_raster(p)) for p in (first.heights, first.confidence))

        def refined(a: int, b: int) -> tuple[np.ndarray, np.ndarray]:
            win = Window(-m, a - m, ref.width + 2 * m, b - a + 2 * m)
            values, seen = read_window(image, -m, a - m, ref.width + 2 * m, b - a + 2 * m)
            img = np.where(seen, values, np.nan)
            h = heights.read(1, window=win, boundless=True, fill_value=np.nan).astype(np.float64)
            c = confidence.read(1, window=win, boundless=True, fill_value=np.nan).astype(np.float64)
            out = np.empty((b - a, ref.width))
            for x0 in range(0, ref.width, block):
                x1 = min(x0 + block, ref.width)
                cols = slice(x0, x1 + 2 * m)  # padded coordinates: the block and its margins
                piece = refine_block(refiner, img[:, cols], h[:, cols], c[:, cols], gsd, device)
                out[:, x0:x1] = piece[m:m + b - a, m:m + x1 - x0]
            return out, c[m:m + b - a, m:m + ref.width]

        n_valid = write_view_strips(ref, refined, out_heights, out_confidence, out_slope, out_slope_direction,
                                    strip_rows)
    return replace(first, heights=out_heights, confidence=out_confidence,
                   valid_fraction=n_valid / (ref.width * ref.height),
                   seconds=first.seconds + time.perf_counter() - t0)
