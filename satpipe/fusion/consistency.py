"""Multi-view geometric consistency of height maps.

A reference pixel (col, row) with height h is localized at h (lon, lat), projected into
another view (col', row'), where that view's height map gives h' (bilinear, nodata-aware);
(col', row') is localized at h' and projected back into the reference view. The pixel is
consistent with that view when the round trip lands within `max_reprojection_px` of where
it started and |h' - h| <= `max_height_diff_m`. A pixel is kept when it is consistent with
at least `min_views` other views and with at least `min_view_share` of the other views that
hold a height where it projects: a view that does not reach the point has no say, one that
reaches it and saw another surface there does. That removes heights the views got wrong
together: a narrow gorge's floor, put at its rim by each view, agrees with some of them but
not with a view whose ray passes the rim elsewhere. The cost: where a single view is wrong,
the others' right heights there go too (with three views, the share asks all of them to
agree). Everything is float64.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from satpipe.geometry.crs import wrap_longitude


@dataclass(frozen=True)
class ConsistencyThresholds:
    """When two views agree on a pixel."""

    max_reprojection_px: float  # reference-image pixels
    max_height_diff_m: float  # metres
    min_views: int  # other views that must agree; 0 keeps every pixel
    min_view_share: float = 0.0  # share of the other views with a height there that must agree


def passes_consistency(agree: np.ndarray, votes: np.ndarray, thresholds: ConsistencyThresholds) -> np.ndarray:
    """(N,) bool: agreeing with min_views views and with min_view_share of the `votes` reaching ones."""
    if thresholds.min_views <= 0:
        return np.ones(agree.shape, dtype=bool)
    return (agree >= thresholds.min_views) & (agree >= np.ceil(thresholds.min_view_share * votes - 1e-9))


def view_agreement(ref_rpc, col: np.ndarray, row: np.ndarray, h: np.ndarray, lon: np.ndarray, lat: np.ndarray,
                   others: Sequence, thresholds: ConsistencyThresholds) -> tuple[np.ndarray, np.ndarray]:
    """(N,) other views consistent with each reference pixel, and (N,) other views with a height there.

    col, row, h: (N,) reference pixels and their heights; lon, lat: (N,) their localization
    (longitudes in the reference RPC's frame); others: HeightWindow of the other views,
    holding every pixel the points can project to.
    """
    counts = np.zeros(len(col), dtype=np.int64)
    votes = np.zeros(len(col), dtype=np.int64)
    for other in others:
        with np.errstate(invalid="ignore"):
            c_o, r_o = other.rpc.projection(wrap_longitude(lon, other.rpc.lon_offset), lat, h)  # (N,)
            h_o = other.sample(c_o, r_o)  # (N,) NaN where the other view has no height
            has_height = np.isfinite(h_o)
            votes += has_height
            seen = np.flatnonzero(has_height & (np.abs(h_o - h) <= thresholds.max_height_diff_m))
            if seen.size == 0:
                continue
            lon_o, lat_o = other.rpc.localization(c_o[seen], r_o[seen], h_o[seen], on_fail="nan")
            c_back, r_back = ref_rpc.projection(wrap_longitude(lon_o, ref_rpc.lon_offset), lat_o, h_o[seen])
            err = np.hypot(c_back - col[seen], r_back - row[seen])
        agree = err <= thresholds.max_reprojection_px  # NaN (failed localization) compares False
        counts[seen[agree]] += 1
    return counts, votes
