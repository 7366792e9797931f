"""Nodata-aware bilinear sampling of height windows and the multi-view consistency check."""

import numpy as np

from satpipe.fusion.consistency import ConsistencyThresholds, passes_consistency, view_agreement
from satpipe.fusion.heightmaps import HeightWindow
from test_fuse_synthetic import VIEWS, Surface, affine_rpc, ray_heights


def test_bilinear_sampling_is_pixel_centred_and_nodata_aware():
    h = np.arange(20, dtype=np.float64).reshape(4, 5)  # value = 5 * row + col
    win = HeightWindow(0, None, x0=10, y0=20, heights=h.copy())
    np.testing.assert_allclose(win.sample(np.array([10.0, 12.5, 11.25]), np.array([20.0, 21.5, 23.0])),
                               [0.0, 10.0, 16.25])
    assert np.isnan(win.sample(np.array([9.0, 15.0, np.nan]), np.array([20.0, 20.0, 20.0]))).all()
    h[1, 1] = np.nan
    win = HeightWindow(0, None, x0=0, y0=0, heights=h)
    # near the empty pixel: NaN; nearer its valid neighbours: the reweighted valid ones
    assert np.isnan(win.sample(np.array([1.1]), np.array([1.1])))[0]
    np.testing.assert_allclose(win.sample(np.array([1.9]), np.array([1.0])), [7.0], atol=1e-9)
    # around (1.9, 1.8): (col 2, row 1) = 7 w .18, (1, 2) = 11 w .08, (2, 2) = 12 w .72; (1, 1) dropped
    expect = (0.18 * 7 + 0.08 * 11 + 0.72 * 12) / 0.98
    np.testing.assert_allclose(win.sample(np.array([1.9]), np.array([1.8])), [expect], atol=1e-9)


def _agree(*args):
    return view_agreement(*args)[0]


def _views(size=64):
    surface = Surface(5.0, 43.0, 100.0)
    rpcs = [affine_rpc(5.0, 43.0, 100.0, 0.5, size, *v) for v in VIEWS]
    maps = [ray_heights(r, surface, size, size) for r in rpcs]
    return surface, rpcs, maps


def test_exact_heights_agree_and_wrong_heights_do_not():
    _, rpcs, maps = _views()
    others = [HeightWindow(i, rpcs[i], 0, 0, maps[i]) for i in (1, 2)]
    rows, cols = np.mgrid[16:48:4, 16:48:4]
    col, row = cols.ravel().astype(float), rows.ravel().astype(float)
    h = maps[0][rows, cols].ravel()
    thr = ConsistencyThresholds(max_reprojection_px=1.0, max_height_diff_m=1.5, min_views=1)
    lon, lat = rpcs[0].localization(col, row, h)
    assert (_agree(rpcs[0], col, row, h, lon, lat, others, thr) == 2).all()
    # heights 5 m off: the point projects elsewhere in the other views and does not come back
    bad = h + 5.0
    lon, lat = rpcs[0].localization(col, row, bad)
    assert (_agree(rpcs[0], col, row, bad, lon, lat, others, thr) == 0).all()
    # one other view without heights (nodata): at most one agreement
    others[1].heights[:] = np.nan
    lon, lat = rpcs[0].localization(col, row, h)
    assert (_agree(rpcs[0], col, row, h, lon, lat, others, thr) == 1).all()


def test_small_errors_pass_within_the_thresholds():
    _, rpcs, maps = _views()
    others = [HeightWindow(1, rpcs[1], 0, 0, maps[1] + 0.05)]
    col, row = np.array([30.0, 31.0]), np.array([30.0, 33.0])
    h = maps[0][row.astype(int), col.astype(int)]
    lon, lat = rpcs[0].localization(col, row, h)
    strict = ConsistencyThresholds(max_reprojection_px=1e-4, max_height_diff_m=1.0, min_views=1)
    loose = ConsistencyThresholds(max_reprojection_px=1.0, max_height_diff_m=1.0, min_views=1)
    assert (_agree(rpcs[0], col, row, h, lon, lat, others, strict) == 0).all()
    assert (_agree(rpcs[0], col, row, h, lon, lat, others, loose) == 1).all()
    tight_dh = ConsistencyThresholds(max_reprojection_px=1.0, max_height_diff_m=0.01, min_views=1)
    assert (_agree(rpcs[0], col, row, h, lon, lat, others, tight_dh) == 0).all()


def test_a_view_that_reaches_a_point_and_disagrees_vetoes_it():
    _, rpcs, maps = _views()
    wrong = maps[2] + 20.0  # the third view saw another surface everywhere
    others = [HeightWindow(1, rpcs[1], 0, 0, maps[1]), HeightWindow(2, rpcs[2], 0, 0, wrong)]
    rows, cols = np.mgrid[16:48:4, 16:48:4]
    col, row = cols.ravel().astype(float), rows.ravel().astype(float)
    h = maps[0][rows, cols].ravel()
    lon, lat = rpcs[0].localization(col, row, h)
    thr = ConsistencyThresholds(max_reprojection_px=1.0, max_height_diff_m=1.5, min_views=1, min_view_share=0.6)
    agree, votes = view_agreement(rpcs[0], col, row, h, lon, lat, others, thr)
    assert (agree == 1).all() and (votes == 2).all()
    assert not passes_consistency(agree, votes, thr).any()
    lenient = ConsistencyThresholds(max_reprojection_px=1.0, max_height_diff_m=1.5, min_views=1, min_view_share=0.0)
    assert passes_consistency(agree, votes, lenient).all()
    # a view with no height where the point projects has no say: one agreeing view is enough
    others[1].heights[:] = np.nan
    agree, votes = view_agreement(rpcs[0], col, row, h, lon, lat, others, thr)
    assert (agree == 1).all() and (votes == 1).all()
    assert passes_consistency(agree, votes, thr).all()


def test_share_of_the_views_that_reach_a_point():
    agree = np.array([1, 1, 2, 2, 3, 3, 0])
    votes = np.array([1, 2, 3, 4, 4, 5, 0])
    most = ConsistencyThresholds(1.0, 1.0, min_views=1, min_view_share=0.6)
    np.testing.assert_array_equal(passes_consistency(agree, votes, most), [1, 0, 1, 0, 1, 1, 0])
    every = ConsistencyThresholds(1.0, 1.0, min_views=1, min_view_share=1.0)
    np.testing.assert_array_equal(passes_consistency(agree, votes, every), [1, 0, 0, 0, 0, 0, 0])
    two = ConsistencyThresholds(1.0, 1.0, min_views=2, min_view_share=0.0)
    np.testing.assert_array_equal(passes_consistency(agree, votes, two), [0, 0, 1, 1, 1, 1, 0])
    off = ConsistencyThresholds(1.0, 1.0, min_views=0, min_view_share=1.0)
    assert passes_consistency(agree, votes, off).all()
