"""Broken images: empty, truncated, of another format, without RPC, with a corrupt block."""

from __future__ import annotations

import shutil

import numpy as np
import rasterio

from .conftest import (
    BBOX_ARGS,
    INFER_ARGS,
    SIZE,
    assert_fails,
    assert_no_result,
    assert_usage_error,
    corrupt_block,
    run_cli,
    write_view,
)


def _crop(capsys, images, out):
    return run_cli(capsys, "crop", *images, *BBOX_ARGS, "--out", out)


def test_zero_byte_tiff(capsys, tmp_path, views):
    bad = tmp_path / "empty.tif"
    bad.write_bytes(b"")
    out = tmp_path / "out"
    assert_fails(_crop(capsys, [bad, views[1]], out), 1, "empty.tif", "empty (0 bytes)")
    assert_no_result(out)


def test_truncated_tiff(capsys, tmp_path, views):
    bad = tmp_path / "cut.tif"
    data = views[0].read_bytes()
    bad.write_bytes(data[: len(data) // 2])
    out = tmp_path / "out"
    assert_fails(_crop(capsys, [views[1], bad], out), 1, "cut.tif", "not a readable raster")
    assert_no_result(out)


def test_tiff_header_only(capsys, tmp_path, views):
    bad = tmp_path / "head.tif"
    bad.write_bytes(views[0].read_bytes()[:16])
    out = tmp_path / "out"
    assert_fails(_crop(capsys, [bad, views[1]], out), 1, "head.tif", "not a readable raster")
    assert_no_result(out)


def test_random_bytes_named_tif(capsys, tmp_path, views):
    bad = tmp_path / "noise.tif"
    bad.write_bytes(np.random.default_rng(3).integers(0, 256, 5000, dtype=np.uint8).tobytes())
    out = tmp_path / "out"
    assert_fails(_crop(capsys, [bad, views[1]], out), 1, "noise.tif", "not a readable raster")
    assert_no_result(out)


def test_png_renamed_tif(capsys, tmp_path, views):
    bad = tmp_path / "photo.tif"
    with rasterio.open(bad, "w", driver="PNG", width=SIZE, height=SIZE, count=1, dtype="uint8") as ds:
        ds.write(np.full((1, SIZE, SIZE), 128, np.uint8))
    out = tmp_path / "out"
    assert_fails(_crop(capsys, [bad, views[1]], out), 1, "photo.tif", "no RPC")
    assert_no_result(out)


def test_image_without_rpc(capsys, tmp_path, views, rpcs):
    bad = write_view(tmp_path / "bare.tif", rpcs[0], tag_rpc=None)
    out = tmp_path / "out"
    assert_fails(_crop(capsys, [bad, views[1]], out), 1, "bare.tif", "has no RPC")
    assert_no_result(out)


def test_missing_image(capsys, tmp_path, views):
    out = tmp_path / "out"
    assert_fails(_crop(capsys, [views[0], tmp_path / "gone.tif"], out), 1, "gone.tif", "not found")
    assert_no_result(out)


def test_folder_given_as_image(capsys, tmp_path, views):
    out = tmp_path / "out"
    assert_usage_error(_crop(capsys, [views[0], tmp_path], out), "is a directory")
    assert_no_result(out)


def test_two_images_with_the_same_stem(capsys, tmp_path, views):
    (tmp_path / "a").mkdir()
    twin = shutil.copy(views[1], tmp_path / "a" / views[0].name)
    out = tmp_path / "out"
    assert_fails(_crop(capsys, [views[0], twin], out), 1, "same file stem", views[0].stem)
    assert_no_result(out)


def test_corrupt_block_in_crop(capsys, tmp_path, views):
    bad = corrupt_block(views[0], tmp_path / "v0.tif")
    out = tmp_path / "out"
    assert_fails(_crop(capsys, [bad, views[1]], out), 1, "v0.tif", "could not be read")
    assert_no_result(out)


def test_corrupt_block_in_crop_without_aoi_or_heights(capsys, tmp_path, views):
    """The height range from matches reads the pixels first: the same one error line."""
    bad = corrupt_block(views[1], tmp_path / "v1.tif")
    out = tmp_path / "out"
    assert_fails(run_cli(capsys, "crop", views[0], bad, "--out", out), 1, "v1.tif", "could not be read")
    assert_no_result(out)


def test_corrupt_block_in_infer(capsys, tmp_path, scene_copy, tiny_weights):
    corrupt_block(scene_copy / "images" / "v1.tif", tmp_path / "v1.tif")
    shutil.move(tmp_path / "v1.tif", scene_copy / "images" / "v1.tif")
    out = tmp_path / "out"
    outcome = run_cli(capsys, "infer", scene_copy, "--out", out, "--weights", tiny_weights, *INFER_ARGS)
    assert_fails(outcome, 1, "v1.tif", "could not be read")
    assert_no_result(out)


def test_corrupt_block_in_adjust(capsys, tmp_path, scene_copy):
    corrupt_block(scene_copy / "images" / "v1.tif", tmp_path / "v1.tif")
    shutil.move(tmp_path / "v1.tif", scene_copy / "images" / "v1.tif")
    out = tmp_path / "out"
    assert_fails(run_cli(capsys, "adjust", scene_copy, "--out", out), 1, "v1.tif", "could not be read")
    assert_no_result(out)
