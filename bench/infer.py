"""Benchmark of `satpipe infer`: three-view throughput, peak RSS, time share per component.

Usage:  .venv/bin/python bench/infer.py [--sizes 1024,4096] [--tiles 256,512,1024] [--threads N]
        .venv/bin/python bench/infer.py --memory-model    # fit the constants of satpipe/mvs/memory.py
        .venv/bin/python bench/infer.py --tile-cpu        # CPU seconds of one tile (compare checkouts)

The benchmark makes its own scene: three views (nadir, -22 and +22 degrees along track,
2.5 m GSD) of a textured ground with relief, images rendered by resampling one ground
texture through each view's RPC. Speed and memory do not depend on what the weights have
learned, so the shipped weights are used when present and a freshly initialised network
otherwise. Each configuration runs in its own process (peak RSS is that process's
ru_maxrss); the time is that of run_infer for one reference view with two sources, without
interpreter start-up. The component shares come from torch's profiler on one tile.
--memory-model runs single tiles (sizes 256-1024, two and three views, three plane sets) in
fresh processes, measures each forward pass's peak RSS above the RSS before it, and fits
the fixed, per-voxel and per-pixel terms of satpipe.mvs.memory by least squares.
--tile-cpu times one 512-pixel tile's forward pass on one thread in CPU seconds (best of two
after a warm-up), which other jobs on the machine disturb less than wall time; run it in two
checkouts to compare code versions.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

LAT0, LON0, H0 = 30.0, 100.0, 1000.0
M_PER_DEG = 111_000.0


def bench_rpc(size: int, gsd: float, tilt_deg: float):
    """A near-affine pushbroom-like RPC over the benchmark ground (tilt: along-track look angle)."""
    from satpipe.geometry.rpc import RPCModel

    half = size / 2.0
    m_lon = M_PER_DEG * math.cos(math.radians(LAT0))
    lat_scale = half * gsd / M_PER_DEG * 1.2
    lon_scale = half * gsd / m_lon * 1.2
    col_num, row_num = np.zeros(20), np.zeros(20)
    den = np.zeros(20)
    den[0] = 1.0
    col_num[1] = lon_scale * m_lon / gsd / half
    row_num[2] = -lat_scale * M_PER_DEG / gsd / half
    row_num[3] = math.tan(math.radians(tilt_deg)) * 500.0 / gsd / half
    col_num[7] = row_num[8] = 1e-4
    return RPCModel(row_num=row_num, row_den=den, col_num=col_num, col_den=den.copy(),
                    row_offset=half - 0.5, col_offset=half - 0.5, lat_offset=LAT0, lon_offset=LON0,
                    alt_offset=H0, row_scale=half, col_scale=half, lat_scale=lat_scale, lon_scale=lon_scale,
                    alt_scale=500.0)


def ground(lon, lat, gsd):
    """Height (metres) and texture of the benchmark ground at lon/lat."""
    x = (lon - LON0) * M_PER_DEG * math.cos(math.radians(LAT0)) / gsd
    y = (lat - LAT0) * M_PER_DEG / gsd
    h = H0 + 80 * np.sin(x / 97.0) * np.cos(y / 131.0) + 25 * np.sin((x + y) / 23.0)
    t = (np.sin(x * 0.31) * np.cos(y * 0.27) + 0.6 * np.sin(x * 0.11 + y * 0.19) + 0.4 * np.cos(0.7 * x - 0.5 * y)
         + 0.3 * np.sin(1.3 * x + 0.9 * y))
    return h, t


def make_scene(folder: Path, size: int, gsd: float = 2.5) -> None:
    """Three views of the benchmark ground, rendered block by block (line of sight to the surface)."""
    import rasterio

    from satpipe.io.rpc_formats import rpc_to_rasterio
    from satpipe.io.scene import Scene, View, save_scene

    views = []
    for i, tilt in enumerate((0.0, -22.0, 22.0)):
        rpc = bench_rpc(size, gsd, tilt)
        path = folder / "images" / f"v{i}.tif"
        path.parent.mkdir(parents=True, exist_ok=True)
        with rasterio.open(path, "w", driver="GTiff", width=size, height=size, count=1, dtype="uint16",
                           tiled=True, blockxsize=256, blockysize=256) as ds:
            ds.rpcs = rpc_to_rasterio(rpc)
            for y0 in range(0, size, 256):
                rows = min(256, size - y0)
                col, row = np.meshgrid(np.arange(size, dtype=float), np.arange(y0, y0 + rows, dtype=float))
                h = np.full(col.shape, H0)
                for _ in range(6):
                    lon, lat = rpc.localization(col, row, h)
                    h = ground(lon, lat, gsd)[0]
                lon, lat = rpc.localization(col, row, h)
                tex = ground(lon, lat, gsd)[1]
                ds.write(np.clip(2000 + 500 * tex, 0, 4095).astype(np.uint16)[None], window=((y0, y0 + rows), (0, size)))
        views.append(View(id=f"v{i}", image=path, rpc=rpc.to_dict(), width=size, height=size, gsd=gsd))
    d = size * gsd / M_PER_DEG
    aoi = {"type": "Polygon", "coordinates": [[[LON0 - d, LAT0 - d], [LON0 + d, LAT0 - d], [LON0 + d, LAT0 + d],
                                              [LON0 - d, LAT0 + d], [LON0 - d, LAT0 - d]]]}
    save_scene(Scene(views=views, aoi=aoi, height_range=(850.0, 1150.0), gsd=gsd), folder)


def weights_file(workdir: Path) -> str:
    from satpipe.mvs.weights_file import default_weights_path, save_weights

    if default_weights_path().exists():
        return str(default_weights_path())
    import torch

    from satpipe.mvs.model import TSSatMVSNet

    torch.manual_seed(0)
    return str(save_weights(TSSatMVSNet().eval(), workdir / "untrained.pt"))


def child(scene: str, tile: int, weights: str, threads: int, workers: int, overlap: int, out: str) -> dict:
    """One run_infer of view v0 with sources v1, v2 (`workers` tiles at once, 0: the default); time and peak RSS."""
    import torch

    from satpipe.io.pairs import Pair, Source, save_pairs
    from satpipe.pipelines.infer import InferConfig, run_infer

    if threads:
        torch.set_num_threads(threads)
    pairs = save_pairs([Pair("v0", [Source("v1"), Source("v2")])], Path(out).parent / f"pairs_{tile}.json")
    t0 = time.time()
    result = run_infer([scene], out, InferConfig(weights=weights, pairs=str(pairs), tile=tile, overlap=overlap,
                                                 device="cpu", threads=threads, tile_workers=workers),
                       overwrite=True)
    wall = time.time() - t0
    info = result.info["infer"]["views"]["v0"]
    return {"wall_s": wall, "rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "tiles": info["tiles"], "valid": info["valid_fraction"]}


def component_shares(scene: str, tile: int, weights: str, threads: int) -> dict[str, float]:
    """Time per network component on one tile (torch profiler labels), plus reading/normalising."""
    import torch
    from torch.profiler import ProfilerActivity, profile

    from satpipe.io.scene import load_scene
    from satpipe.mvs.inference import fuse_batchnorm
    from satpipe.mvs.weights_file import load_weights

    if threads:
        torch.set_num_threads(threads)
    sc = load_scene(scene)
    model = fuse_batchnorm(load_weights(weights)[0])

    def one_tile():
        t0 = time.time()
        (images, rpcs, height_range, gsd, _), _, _ = tile_inputs(scene, tile, len(sc.views), middle=True)
        io_s = time.time() - t0
        with torch.no_grad():
            model(images, rpcs, height_range, gsd)
        return io_s

    one_tile()  # warm-up: kernels are built for the shapes
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        t0 = time.time()
        io_s = one_tile()
        total = time.time() - t0
    names = ["features", "rpc_lattice", "hypotheses", "cost_volume", "regularization", "regression"]
    shares = {e.key: e.cpu_time_total / 1e6 for e in prof.key_averages() if e.key in names}
    shares["read + normalise"] = io_s
    shares["other"] = max(total - sum(shares.values()), 0.0)
    return {k: v / total for k, v in shares.items()}


def tile_inputs(scene: str, tile: int, views: int, middle: bool = False):
    """The model's inputs for the first (or the middle) tile of `tile` pixels with `views` views, and the windows' pixels."""
    import torch

    from satpipe.geometry.rpc_torch import TorchRPC
    from satpipe.io.raster import open_raster
    from satpipe.io.scene import load_scene
    from satpipe.mvs.inference import plan_tiles, read_window, source_windows
    from satpipe.mvs.radiometry import normalize_radiometry

    sc = load_scene(scene)
    ref, srcs = sc.views[0], sc.views[1:views]
    tiles = plan_tiles(ref.width, ref.height, tile, 64)
    t = tiles[len(tiles) // 2] if middle else tiles[0]
    lo, hi = sc.height_range
    with open_raster(ref.image) as ds:
        img, ok = read_window(ds, t.x0, t.y0, t.w, t.h)
    images, rpcs, masks, window_px = [normalize_radiometry(img, ok)], [ref.rpc_model().cropped(t.x0, t.y0)], [ok], []
    for s in srcs:
        (x0, y0, w, h), = source_windows(ref.rpc_model(), s.rpc_model(), [t], [(lo, hi)], 16)
        with open_raster(s.image) as ds:
            simg, sok = read_window(ds, x0, y0, w, h)
        images.append(normalize_radiometry(simg, sok))
        rpcs.append(s.rpc_model().cropped(x0, y0))
        masks.append(sok)
        window_px.append(w * h)
    args = ([torch.from_numpy(i)[None, None] for i in images], [TorchRPC.from_models(r) for r in rpcs],
            torch.tensor([[lo, hi]], dtype=torch.float64), torch.tensor([sc.gsd], dtype=torch.float64),
            [torch.from_numpy(m.astype(np.float32))[None, None] for m in masks])
    return args, (t.w, t.h), window_px


def memory_child(scene: str, tile: int, views: int, planes: list[int], weights: str) -> dict:
    """Peak RSS of one tile's forward pass above the RSS before it (inference mode, one thread)."""
    import psutil
    import torch

    from satpipe.mvs.inference import fuse_batchnorm
    from satpipe.mvs.weights_file import load_weights

    torch.set_num_threads(1)
    model = fuse_batchnorm(load_weights(weights, {"planes": planes})[0])
    args, (tw, th), window_px = tile_inputs(scene, tile, views)
    before = psutil.Process().memory_info().rss
    with torch.inference_mode():
        model(*args)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    return {"tile": [tw, th], "planes": planes, "window_px": window_px, "bytes": peak - before}


def memory_model(scene: str, weights: str) -> None:
    """Fit FIXED_BYTES, BYTES_PER_VOXEL and BYTES_PER_PIXEL of satpipe.mvs.memory; print the table."""
    from satpipe.mvs.memory import MIB, SAFETY, stage_voxels, tile_peak_bytes

    runs = []
    for tile, views, planes in [(256, 3, [64, 32, 8]), (384, 3, [64, 32, 8]), (512, 3, [64, 32, 8]),
                                (1024, 3, [64, 32, 8]), (512, 2, [64, 32, 8]), (384, 2, [64, 32, 8]),
                                (512, 3, [32, 16, 4]), (384, 3, [96, 48, 16])]:
        cmd = [sys.executable, __file__, "--memory-child", scene, str(tile), str(views), json.dumps(planes), weights]
        res = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
        if res.returncode:
            print(res.stderr, file=sys.stderr)
            raise SystemExit(1)
        runs.append(json.loads(res.stdout.strip().splitlines()[-1]))
    rows = [[1.0, stage_voxels(*r["tile"], r["planes"]), r["tile"][0] * r["tile"][1] + sum(r["window_px"])]
            for r in runs]
    fixed, per_voxel, per_pixel = np.linalg.lstsq(np.array(rows), np.array([r["bytes"] for r in runs]), rcond=None)[0]
    print(f"fit: FIXED_BYTES = {fixed / MIB:.0f} MiB, BYTES_PER_VOXEL = {per_voxel:.0f}, "
          f"BYTES_PER_PIXEL = {per_pixel:.0f}\n")
    print("| tile | views | planes | largest stage voxels | pixels (tile + windows) | measured (MiB) "
          "| fit (MiB) | estimate in use x SAFETY (MiB) |")
    print("|---|---|---|---|---|---|---|---|")
    for r, (_, vox, px) in zip(runs, rows):
        fit = fixed + per_voxel * vox + per_pixel * px
        used = SAFETY * tile_peak_bytes(*r["tile"], r["planes"], r["window_px"])
        print(f"| {r['tile'][0]}x{r['tile'][1]} | {len(r['window_px']) + 1} | {r['planes']} | {vox / 1e6:.2f} M "
              f"| {px / 1e6:.2f} M | {r['bytes'] / MIB:.0f} | {fit / MIB:.0f} | {used / MIB:.0f} |")


def tile_cpu(scene: str, weights: str, tile: int = 512) -> None:
    """Print the CPU seconds of one tile's forward pass (one thread, best of two after a warm-up)."""
    import torch

    from satpipe.mvs.inference import fuse_batchnorm
    from satpipe.mvs.weights_file import load_weights

    torch.set_num_threads(1)
    model = fuse_batchnorm(load_weights(weights)[0])
    args, (tw, th), _ = tile_inputs(scene, tile, 3)
    times = []
    for _ in range(3):
        t0 = time.process_time()
        with torch.no_grad():
            model(*args)
        times.append(time.process_time() - t0)
    print(f"one {tw}x{th} tile, 3 views, 1 thread: {min(times[1:]):.2f} s CPU (best of 2 after a warm-up)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="1024,4096")
    ap.add_argument("--tiles", default="256,512,1024")
    ap.add_argument("--big-tile", type=int, default=512, help="tile size for the larger images")
    ap.add_argument("--threads", type=int, default=0, help="torch threads per tile worker (0: the default)")
    ap.add_argument("--tile-workers", type=int, default=0, help="tiles at once (0: the default, one per core)")
    ap.add_argument("--overlap", type=int, default=None, help="tile overlap in pixels (default: satpipe infer's)")
    ap.add_argument("--workdir", default=None)
    ap.add_argument("--memory-model", action="store_true", help="fit the tile memory model instead")
    ap.add_argument("--tile-cpu", action="store_true", help="time one tile in CPU seconds instead")
    ap.add_argument("--child", nargs=4, metavar=("SCENE", "TILE", "WEIGHTS", "OUT"), help=argparse.SUPPRESS)
    ap.add_argument("--memory-child", nargs=5, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        scene, tile, weights, out = args.child
        print(json.dumps(child(scene, int(tile), weights, args.threads, args.tile_workers, args.overlap, out)))
        return
    if args.memory_child:
        scene, tile, views, planes, weights = args.memory_child
        print(json.dumps(memory_child(scene, int(tile), int(views), json.loads(planes), weights)))
        return
    work = Path(args.workdir or tempfile.mkdtemp(prefix="bench_infer_"))
    weights = weights_file(work)
    sizes = [int(s) for s in args.sizes.split(",")]
    if args.memory_model or args.tile_cpu:
        scene = work / f"scene_{sizes[0]}"
        if not (scene / "scene.json").exists():
            make_scene(scene, sizes[0])
        if args.memory_model:
            memory_model(str(scene), weights)
        else:
            tile_cpu(str(scene), weights)
        return
    tiles = [int(t) for t in args.tiles.split(",")]
    if args.overlap is None:
        from satpipe.pipelines.infer import InferConfig

        args.overlap = InferConfig().overlap
    rows = []
    for size in sizes:
        scene = work / f"scene_{size}"
        if not (scene / "scene.json").exists():
            t0 = time.time()
            make_scene(scene, size)
            print(f"made a {size}x{size} three-view scene in {time.time() - t0:.0f} s", file=sys.stderr)
        for tile in (tiles if size == sizes[0] else [args.big_tile]):
            cmd = [sys.executable, __file__, "--threads", str(args.threads), "--tile-workers", str(args.tile_workers),
                   "--overlap", str(args.overlap),
                   "--child", str(scene), str(tile), weights, str(work / f"out_{size}_{tile}")]
            res = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
            if res.returncode:
                print(res.stderr, file=sys.stderr)
                raise SystemExit(1)
            r = json.loads(res.stdout.strip().splitlines()[-1])
            rows.append((size, tile, r))
            print(f"size {size} tile {tile}: {r}", file=sys.stderr)
    base_rss = next((r["rss_mib"] for s, t, r in rows if s == sizes[0] and t == args.big_tile), None)
    print(f"weights: {'shipped' if 'untrained' not in weights else 'untrained (same cost)'}; "
          f"tile workers: {args.tile_workers or 'default'}; torch threads per worker: {args.threads or 'default'}; "
          f"overlap: {args.overlap} px\n")
    print("| image | tile | tiles | time (s) | MPix/s | peak RSS (MiB) | RSS vs 1st size, same tile |")
    print("|---|---|---|---|---|---|---|")
    for size, tile, r in rows:
        ratio = f"{r['rss_mib'] / base_rss:.2f}" if base_rss and tile == args.big_tile else "-"
        print(f"| {size}x{size} | {tile} | {r['tiles']} | {r['wall_s']:.1f} | {size * size / r['wall_s'] / 1e6:.3f} "
              f"| {r['rss_mib']:.0f} | {ratio} |")
    shares = component_shares(str(work / f"scene_{sizes[0]}"), args.big_tile, weights, args.threads)
    print(f"\ntime share per component (one {args.big_tile}-pixel tile of the {sizes[0]}x{sizes[0]} scene):\n")
    print("| component | share |")
    print("|---|---|")
    for k, v in sorted(shares.items(), key=lambda kv: -kv[1]):
        print(f"| {k} | {100 * v:.1f} % |")


if __name__ == "__main__":
    main()
