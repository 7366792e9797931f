"""DSM cells from points anywhere in them: no moiré on slopes (the demo hillshade's stripes)."""

import numpy as np
import pytest

from satpipe.fusion.rasterize import rasterize
from satpipe.fusion.tiles import DSMGrid, GridWindow

RES = 2.5
N = 160


def _surface(x, y):
    return 40 * np.sin(x / 97.0) * np.cos(y / 131.0) + 12 * np.sin((x + y) / 23.0) + 0.2 * x


def _views_points():
    """Exact surface points on three pixel grids near the DSM's spacing, slightly turned and scaled."""
    xs, ys = [], []
    for turn, scale, shift in ((0.02, 0.985, 0.3), (-0.03, 1.01, 0.7), (0.0, 0.97, 0.1)):
        i, j = np.meshgrid(np.arange(-10, N + 10, dtype=float), np.arange(-10, N + 10, dtype=float))
        a, b = (i + shift) * RES * scale, (j + shift) * RES * scale
        xs.append((np.cos(turn) * a - np.sin(turn) * b).ravel())
        ys.append((N * RES - (np.sin(turn) * a + np.cos(turn) * b)).ravel())
    x, y = np.concatenate(xs), np.concatenate(ys)
    return x, y, _surface(x, y)


@pytest.mark.parametrize("aggregate", ["median", "mean"])
def test_sloped_cells_match_the_surface_at_their_centres(aggregate):
    grid = DSMGrid("", 0.0, N * RES, RES, N, N)
    window = GridWindow(0, 0, N, N)
    x, y, z = _views_points()
    cx, cy = np.meshgrid((np.arange(N) + 0.5) * RES, N * RES - (np.arange(N) + 0.5) * RES)
    truth = _surface(cx, cy)
    inner = (slice(4, -4), slice(4, -4))
    fixed = rasterize(grid, window, x, y, z, aggregate=aggregate)
    raw = rasterize(grid, window, x, y, z, aggregate=aggregate, centre=False)
    err_fixed = np.abs(fixed.height - truth)[inner]
    err_raw = np.abs(raw.height - truth)[inner]
    assert np.isfinite(err_fixed).all()
    # heights of points off the centre: errors of a few decimetres along the beat's lines
    assert np.median(err_raw) > 0.1 and np.percentile(err_raw, 99) > 0.5
    assert np.median(err_fixed) < 0.03 and np.percentile(err_fixed, 99) < 0.15
    # the count and the spread describe the points as they are
    assert np.array_equal(fixed.count, raw.count)
    assert np.allclose(fixed.std, raw.std, equal_nan=True)


def test_flat_ground_and_single_cells_are_unchanged():
    grid = DSMGrid("", 0.0, 4 * RES, RES, 4, 4)
    rng = np.random.default_rng(0)
    x, y = rng.uniform(0, 4 * RES, 200), rng.uniform(0, 4 * RES, 200)
    z = np.full(200, 123.0)
    cells = rasterize(grid, GridWindow(0, 0, 4, 4), x, y, z)
    assert np.allclose(cells.height, 123.0)
    one = rasterize(grid, GridWindow(1, 1, 1, 1), x, y, x * 0.5)  # one cell: no gradient, the plain median
    inside = (x >= RES) & (x < 2 * RES) & (y > 2 * RES) & (y <= 3 * RES)
    assert one.height[0, 0] == pytest.approx(np.median(x[inside] * 0.5))
