"""The WHU-TLC `open_dataset_rpc` layout (as read by SatMVS): reader and writer.

    <root>/<split>/image/<k>/<name>.png    k = 0, 1, 2 (one folder per view)
    <root>/<split>/rpc/<k>/<name>.rpc      170 lines `KEY: value` (a unit after the value is read too)
    <root>/<split>/height/<k>/<name>.pfm   float32 heights in metres, rows stored bottom-up

The `.rpc` text holds the 10 offsets/scales (LINE_OFF, SAMP_OFF, LAT_OFF, LONG_OFF,
HEIGHT_OFF, LINE_SCALE, SAMP_SCALE, LAT_SCALE, LONG_SCALE, HEIGHT_SCALE), then the 80
forward coefficients (LINE_NUM, LINE_DEN, SAMP_NUM, SAMP_DEN, RPC00B order), then 80
inverse ones (LAT_NUM, LAT_DEN, LONG_NUM, LONG_DEN). The inverse polynomials take the
normalised line in the monomial slot of longitude and the sample in that of latitude;
satpipe's RPC dict puts the sample in the longitude slot, so the inverse terms are permuted
at this edge. HEIGHT_OFF +- HEIGHT_SCALE is the height range SatMVS searches. Values are
written with 17 significant digits, so a round trip is exact, and without units: GDAL takes
an `<image>.rpc` beside an image as that image's RPC (before its GeoTIFF tags) and passes
each value on as written, so "383.5 pixels" would reach rasterio users such as rpcm (S2P's
RPC reader), which cannot parse it.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from satpipe.errors import InputError
from satpipe.io.atomic import atomic_path, write_text

SPLITS = ("train", "val", "test")
_SCALARS = [
    ("LINE_OFF", "row_offset", "pixels"), ("SAMP_OFF", "col_offset", "pixels"),
    ("LAT_OFF", "lat_offset", "degrees"), ("LONG_OFF", "lon_offset", "degrees"),
    ("HEIGHT_OFF", "alt_offset", "meters"), ("LINE_SCALE", "row_scale", "pixels"),
    ("SAMP_SCALE", "col_scale", "pixels"), ("LAT_SCALE", "lat_scale", "degrees"),
    ("LONG_SCALE", "lon_scale", "degrees"), ("HEIGHT_SCALE", "alt_scale", "meters"),
]
_FORWARD = [("LINE_NUM_COEFF", "row_num"), ("LINE_DEN_COEFF", "row_den"),
            ("SAMP_NUM_COEFF", "col_num"), ("SAMP_DEN_COEFF", "col_den")]
_INVERSE = [("LAT_NUM_COEFF", "lat_num"), ("LAT_DEN_COEFF", "lat_den"),
            ("LONG_NUM_COEFF", "lon_num"), ("LONG_DEN_COEFF", "lon_den")]
#: monomial index with the first two variables swapped (an involution on the RPC00B order)
_SWAP_LP = np.array([0, 2, 1, 3, 4, 6, 5, 8, 7, 9, 10, 15, 14, 16, 12, 11, 13, 18, 17, 19])
#: height value written for "no height" (outside every height range, so SatMVS masks it)
NODATA = -9999.0


# --------------------------------------------------------------------------- RPC text
def rpc_text(rpc) -> str:
    """An RPCModel with inverse polynomials -> the 170-line WHU-TLC `.rpc` text."""
    if rpc.inverse is None:
        raise InputError("a WHU-TLC .rpc needs inverse polynomials (fit them with with_inverse=True)")
    lines = [f"{key}: {float(getattr(rpc, attr))!r}" for key, attr, _ in _SCALARS]
    for key, attr in _FORWARD:
        lines += [f"{key}_{i + 1}: {float(v)!r}" for i, v in enumerate(getattr(rpc, attr))]
    for key, attr in _INVERSE:
        coeffs = np.asarray(rpc.inverse[attr])[_SWAP_LP]
        lines += [f"{key}_{i + 1}: {float(v)!r}" for i, v in enumerate(coeffs)]
    return "\n".join(lines) + "\n"


def parse_rpc_text(text: str, path=None) -> dict[str, Any]:
    """WHU-TLC `.rpc` text (90 or 170 values) -> canonical RPC dict (with 'inverse' when present)."""
    values = []
    for i, line in enumerate(text.splitlines()):
        if not line.strip():
            continue
        parts = line.split()
        if len(parts) < 2:
            raise InputError(f"line {i + 1} is not 'KEY: value'", path)
        try:
            values.append(float(parts[1]))
        except ValueError:
            raise InputError(f"line {i + 1}: {parts[1][:30]!r} is not a number", path) from None
    if len(values) not in (90, 170):
        raise InputError(f"a WHU-TLC .rpc holds 90 or 170 values, this one {len(values)}", path)
    out: dict[str, Any] = {attr: values[i] for i, (_, attr, _) in enumerate(_SCALARS)}
    for j, (_, attr) in enumerate(_FORWARD):
        out[attr] = values[10 + 20 * j:30 + 20 * j]
    if len(values) == 170:
        out["inverse"] = {attr: [float(v) for v in np.asarray(values[90 + 20 * j:110 + 20 * j])[_SWAP_LP]]
                          for j, (_, attr) in enumerate(_INVERSE)}
    return out


def write_rpc_file(path: str | os.PathLike, rpc) -> Path:
    """Write a 170-line `.rpc` file atomically."""
    return write_text(path, rpc_text(rpc))


def read_rpc_file(path: str | os.PathLike) -> dict[str, Any]:
    path = Path(path)
    try:
        text = path.read_text(encoding="ascii")
    except FileNotFoundError:
        raise InputError("RPC file not found", path) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read the RPC text ({exc})", path) from None
    return parse_rpc_text(text, path)


# --------------------------------------------------------------------------------- PFM
def write_pfm(path: str | os.PathLike, heights: np.ndarray, *, nodata: float = NODATA) -> Path:
    """Write a (H, W) float32 PFM ('Pf', little-endian, rows bottom-up); NaN becomes `nodata`."""
    arr = np.asarray(heights, dtype=np.float32)
    if arr.ndim != 2:
        raise InputError(f"a height map must be 2-D, got shape {arr.shape}", path)
    arr = np.where(np.isnan(arr), np.float32(nodata), arr).astype("<f4")
    header = f"Pf\n{arr.shape[1]} {arr.shape[0]}\n-1.0\n".encode("ascii")
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(header)
            f.write(np.ascontiguousarray(arr[::-1]).tobytes())
    return Path(path)


def read_pfm(path: str | os.PathLike, *, nodata: float | None = NODATA) -> np.ndarray:
    """Read a one-channel PFM as (H, W) float32, top row first; `nodata` values become NaN."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise InputError("height map not found", path) from None
    except OSError as exc:
        raise InputError(f"cannot read ({exc.strerror})", path) from None
    m = re.match(rb"(P[fF])\s+(\d+)\s+(\d+)\s+([-+0-9.eE]+)\s", raw)
    if not m:
        raise InputError("not a PFM file (bad header)", path)
    if m.group(1) != b"Pf":
        raise InputError("a colour PFM ('PF') is not a height map", path)
    width, height, scale = int(m.group(2)), int(m.group(3)), float(m.group(4))
    dtype = "<f4" if scale < 0 else ">f4"
    data = raw[m.end():]
    if len(data) != width * height * 4:
        raise InputError(f"PFM holds {len(data)} bytes, {width}x{height} needs {width * height * 4}", path)
    arr = np.frombuffer(data, dtype=dtype).reshape(height, width)[::-1].astype(np.float32)
    if nodata is not None:
        arr[arr == np.float32(nodata)] = np.nan
    return arr


# --------------------------------------------------------------------------------- PNG
def write_png(path: str | os.PathLike, image: np.ndarray) -> Path:
    """Write a (H, W) uint8 or uint16 grey image as PNG, atomically."""
    import cv2

    arr = np.asarray(image)
    if arr.ndim != 2 or arr.dtype not in (np.uint8, np.uint16):
        raise InputError(f"PNG images here are 2-D uint8/uint16, got {arr.dtype} {arr.shape}", path)
    ok, buf = cv2.imencode(".png", arr)
    if not ok:
        raise InputError("PNG encoding failed", path)
    with atomic_path(path) as tmp:
        tmp.write_bytes(buf.tobytes())
    return Path(path)


def read_png(path: str | os.PathLike) -> np.ndarray:
    """Read a PNG as (H, W) grey (uint8 or uint16); colour images are averaged to grey."""
    import cv2

    path = Path(path)
    if not path.exists():
        raise InputError("image not found", path)
    arr = cv2.imdecode(np.frombuffer(path.read_bytes(), np.uint8), cv2.IMREAD_UNCHANGED)
    if arr is None:
        raise InputError("not a readable PNG", path)
    if arr.ndim == 3:
        arr = np.rint(arr[..., :3].astype(np.float64).mean(axis=2)).astype(arr.dtype)
    return arr


# ------------------------------------------------------------------------------ layout
@dataclass
class Sample:
    """One multi-view sample: per view k an image, an RPC dict and a height map (NaN = none)."""

    name: str
    images: list[np.ndarray]  # (H, W) uint8/uint16 each
    rpcs: list[dict[str, Any]]  # canonical RPC dicts (with 'inverse')
    heights: list[np.ndarray]  # (H, W) float32 each


def sample_paths(root: str | os.PathLike, split: str, name: str, view: int) -> tuple[Path, Path, Path]:
    base = Path(root) / split
    return (base / "image" / str(view) / f"{name}.png", base / "rpc" / str(view) / f"{name}.rpc",
            base / "height" / str(view) / f"{name}.pfm")


def write_sample(root: str | os.PathLike, split: str, sample: Sample, *, nodata: float = NODATA) -> None:
    """Write one sample's views under root/split (RPC dicts or RPCModels with inverse)."""
    from satpipe.geometry.rpc import RPCModel

    if not (len(sample.images) == len(sample.rpcs) == len(sample.heights)):
        raise InputError(f"sample {sample.name!r}: images, RPCs and heights differ in number of views")
    for k, (img, rpc, hgt) in enumerate(zip(sample.images, sample.rpcs, sample.heights)):
        if img.shape != hgt.shape:
            raise InputError(f"sample {sample.name!r} view {k}: image {img.shape} and height {hgt.shape} differ")
        model = rpc if isinstance(rpc, RPCModel) else RPCModel.from_dict(rpc)
        p_img, p_rpc, p_hgt = sample_paths(root, split, sample.name, k)
        write_png(p_img, img)
        write_rpc_file(p_rpc, model)
        write_pfm(p_hgt, hgt, nodata=nodata)


def list_samples(root: str | os.PathLike, split: str) -> list[str]:
    """Sample names of a split (those with an image in view folder 0), sorted."""
    folder = Path(root) / split / "image" / "0"
    if not folder.is_dir():
        raise InputError(f"no WHU-TLC split {split!r} here (missing image/0)", Path(root))
    return sorted(p.stem for p in folder.glob("*.png"))


def count_views(root: str | os.PathLike, split: str) -> int:
    folder = Path(root) / split / "image"
    return len([p for p in folder.iterdir() if p.is_dir() and p.name.isdigit()]) if folder.is_dir() else 0


def read_sample(root: str | os.PathLike, split: str, name: str, *, views: int | None = None,
                nodata: float | None = NODATA) -> Sample:
    """Read one sample (all its views unless `views` is given)."""
    n = count_views(root, split) if views is None else views
    if n == 0:
        raise InputError(f"no view folders under {split}/image", Path(root))
    images, rpcs, heights = [], [], []
    for k in range(n):
        p_img, p_rpc, p_hgt = sample_paths(root, split, name, k)
        images.append(read_png(p_img))
        rpcs.append(read_rpc_file(p_rpc))
        heights.append(read_pfm(p_hgt, nodata=nodata))
    return Sample(name=name, images=images, rpcs=rpcs, heights=heights)

