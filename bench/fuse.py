"""Benchmark `satpipe fuse-dsm`: rasterization throughput, whole-fusion throughput, peak memory.

1. Rasterization: N random points into a G x G grid with satpipe.fusion.rasterize (median,
   mean, max, gaussian), against scipy.stats.binned_statistic_2d (mean, median) on the same
   points as the reference.
2. Whole fusion: synthetic 3-view scenes (the analytic surface and near-affine RPC cameras
   of tests/test_fuse_synthetic.py, exact height maps) of S x S and 2S x 2S pixels, so the
   second DSM has 4x the cells; each fusion runs in its own process, whose peak RSS is its
   VmHWM (/proc/self/status) after the fusion. Throughput counts the valid height-map pixels that land in the
   DSM, per second of run_fuse_dsm.

    .venv/bin/python bench/fuse.py [--points 4000000] [--grid 2000] [--size 768] [--tile 256]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def bench_rasterize(n_points: int, grid_side: int) -> list[tuple[str, float, float | None]]:
    """[(method, points/s, speed vs the scipy reference of the same statistic)]."""
    from rasterio.crs import CRS
    from scipy.stats import binned_statistic_2d

    from satpipe.fusion.rasterize import rasterize
    from satpipe.fusion.tiles import DSMGrid

    rng = np.random.default_rng(0)
    grid = DSMGrid(CRS.from_epsg(32631).to_wkt(), 500_000.0, 4_800_000.0, 0.5, grid_side, grid_side)
    x = grid.x_min + rng.uniform(0, grid_side * 0.5, n_points)
    y = grid.y_max - rng.uniform(0, grid_side * 0.5, n_points)
    z = 100.0 + rng.normal(0, 5, n_points)

    def timed(fn):
        t = time.perf_counter()
        fn()
        return time.perf_counter() - t

    ref = {}
    edges_x = grid.x_min + 0.5 * np.arange(grid_side + 1)
    edges_y = grid.y_max - 0.5 * np.arange(grid_side + 1)[::-1]
    for stat in ("mean", "median"):
        ref[stat] = timed(lambda: binned_statistic_2d(y, x, z, statistic=stat, bins=[edges_y, edges_x]))
    rows = []
    for agg in ("median", "mean", "max", "gaussian"):
        seconds = timed(lambda: rasterize(grid, grid.window, x, y, z, aggregate=agg))
        ratio = ref[agg] / seconds if agg in ref else None
        rows.append((f"satpipe rasterize ({agg})", n_points / seconds, ratio))
    for stat in ("mean", "median"):
        rows.append((f"scipy binned_statistic_2d ({stat})", n_points / ref[stat], 1.0))
    return rows


def make_scene(folder: Path, size: int) -> None:
    sys.path.insert(0, str(ROOT / "tests"))
    from test_fuse_synthetic import make_scene as make

    make(folder, size=size, aoi_half_m=0.3 * size * 0.5)


def run_one(scene: Path, out: Path, tile: int, outliers: str) -> None:
    """Child process: fuse and print a JSON line with timing and stats (scene "-": imports only)."""
    from satpipe.pipelines.fuse_dsm import FuseDsmConfig, run_fuse_dsm

    if str(scene) == "-":
        print(json.dumps({"peak_rss_mib": _vm_hwm_mib()}))
        return

    t = time.perf_counter()
    m = run_fuse_dsm(scene, out, FuseDsmConfig(tile_size=tile, outliers=outliers, overwrite=True))
    seconds = time.perf_counter() - t
    print(json.dumps({"seconds": seconds, "stats": m["stats"], "grid": m["grid"], "tiles": m["tiles"],
                      "peak_rss_mib": _vm_hwm_mib()}))


def _vm_hwm_mib() -> float:
    """This process's peak resident set (VmHWM), which starts afresh at exec, unlike wait4's figure."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024.0
    raise RuntimeError("no VmHWM in /proc/self/status")


def fuse_in_child(scene: Path, out: Path, tile: int, outliers: str = "none") -> dict:
    proc = subprocess.run([sys.executable, __file__, "--child", str(scene), str(out), str(tile), outliers],
                          stdout=subprocess.PIPE, cwd=ROOT, check=False)
    if proc.returncode != 0:
        raise SystemExit(f"fusion child failed ({proc.returncode})")
    return json.loads(proc.stdout.decode().strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--points", type=int, default=4_000_000)
    ap.add_argument("--grid", type=int, default=2000)
    ap.add_argument("--size", type=int, default=768, help="image side of the small scene (px)")
    ap.add_argument("--tile", type=int, default=256, help="DSM tile side (cells)")
    ap.add_argument("--outliers", default="radius",
                    help="comma-separated outlier filters to time, each against the first (default: radius)")
    ap.add_argument("--workdir", default=None)
    ap.add_argument("--child", nargs=4, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        run_one(Path(args.child[0]), Path(args.child[1]), int(args.child[2]), args.child[3])
        return
    filters = args.outliers.split(",")
    sys.path.insert(0, str(ROOT))
    work = Path(args.workdir or tempfile.mkdtemp(prefix="satpipe-bench-fuse-"))
    print(f"## whole fusion: 3 views, tiles of {args.tile} cells, serial\n")
    print("| scene | outliers | DSM cells | tiles | points | time (s) | points/s | time vs first filter | peak RSS (MiB) |\n"
          "|---|---|---|---|---|---|---|---|---|")
    base = fuse_in_child(Path("-"), Path("-"), 0)
    print(f"| python + imports only | - | - | - | - | - | - | - | {base['peak_rss_mib']:.0f} |")
    for size in (args.size, 2 * args.size):
        scene = work / f"scene_{size}"
        if not (scene / "scene.json").exists():
            make_scene(scene, size)
        first = None
        for outliers in filters:
            r = fuse_in_child(scene, work / f"out_{size}_{outliers}", args.tile, outliers)
            first = first or r["seconds"]
            g = r["grid"]
            n = r["stats"]["valid_pixels"]
            print(f"| 3 x {size}x{size} px | {outliers} | {g['width']}x{g['height']} | {r['tiles']} | {n:,} | "
                  f"{r['seconds']:.2f} | {n / r['seconds']:,.0f} | {r['seconds'] / first:.2f} | {r['peak_rss_mib']:.0f} |")

    print(f"\n## rasterization: {args.points} points into a {args.grid}x{args.grid} grid\n")
    print("| method | points/s | speed vs scipy (same statistic) |\n|---|---|---|")
    for name, rate, ratio in bench_rasterize(args.points, args.grid):
        print(f"| {name} | {rate:,.0f} | {'-' if ratio is None else f'{ratio:.1f}x'} |")


if __name__ == "__main__":
    main()
