"""Writing a view's final rasters strip by strip from a function that makes its heights.

Post-passes (the blend of an upsampled pass, the refiner) make a view's heights and
confidence from rasters already written; this writes them, and the slope maps computed on
the new heights, in strips of rows, so memory stays at a strip whatever the image size.
"""

from __future__ import annotations

from contextlib import ExitStack
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from rasterio.windows import Window

from satpipe.mvs.inference import ViewInput, open_view_outputs
from satpipe.mvs.slope import slope_direction, slope_map


def write_view_strips(ref: ViewInput, produce: Callable[[int, int], tuple[np.ndarray, np.ndarray]],
                      out_heights: Path, out_confidence: Path, out_slope: Path | None = None,
                      out_slope_direction: Path | None = None, strip_rows: int = 256) -> int:
    """Write produce(a, b)'s (heights, confidence) of rows a..b, each (b - a, width), NaN where
    invalid. Each strip is asked for with a row of margin (the slopes' 3x3). Returns the count
    of valid heights."""
    with ExitStack() as stack:
        out_h, out_c, out_s, out_d = open_view_outputs(stack, ref, out_heights, out_confidence, out_slope,
                                                       out_slope_direction)
        n_valid = 0
        for r0 in range(0, ref.height, strip_rows):
            r1 = min(r0 + strip_rows, ref.height)
            a, b = max(r0 - 1, 0), min(r1 + 1, ref.height)
            heights, confidence = produce(a, b)
            rows = slice(r0 - a, r1 - a)
            win = Window(0, r0, ref.width, r1 - r0)
            out_h.write(heights[rows].astype(np.float32), 1, window=win)
            out_c.write(confidence[rows].astype(np.float32), 1, window=win)
            valid = np.isfinite(heights[rows])
            n_valid += int(valid.sum())
            if out_s is not None or out_d is not None:
                t = torch.from_numpy(np.ascontiguousarray(heights))[None, None]  # (1, 1, rows, w): NaN neighbours give NaN slopes
                if out_s is not None:
                    s = slope_map(t)[0, 0].numpy()[rows]
                    out_s.write(np.where(valid, s, np.nan).astype(np.float32), 1, window=win)
                if out_d is not None:
                    d = slope_direction(torch.nan_to_num(t, nan=-1e30))[0].numpy()[rows]
                    out_d.write(np.where(valid, d, 255).astype(np.uint8), 1, window=win)
    return n_valid
