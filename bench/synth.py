"""Benchmark `satpipe synth`: time and peak memory of whole scenes, and of a training set.

Each case runs in its own process (peak RSS from the kernel, wait4). A scene case times
make_scene + write_scene and, inside them, the terrain (+ view planning), the RPC fits and
the rendering (ray marching) of all views and the truth's visibility raster (one line of
sight per truth cell and view); rays/s counts one line of sight per image pixel.
The dataset case writes a small WHU-TLC set and reports patches per second. No reference
implementation exists to compare with; the target is 1024^2 x 3 views in under a minute.

    .venv/bin/python bench/synth.py [--sizes 1024,5120] [--presets hills,mountains,urban]
                                    [--dataset 60] [--patch 128] [--workdir DIR]
                                    [--preview docs/img/synth_scene.png]

--preview also renders two 512^2 scenes (a mountain triplet, agile urban views at 0.5 m)
and writes their previews (views and GT DSM hillshade) as PATH and PATH with "_agile".
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _child_scene(args) -> dict:
    import satpipe.synth.scene as S

    spent = {"terrain_s": 0.0, "rpc_fit_s": 0.0, "render_s": 0.0, "visibility_s": 0.0}

    def timed(fn, key):
        def wrapper(*a, **k):
            t = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                spent[key] += time.perf_counter() - t
        return wrapper

    S.build_terrain_and_views = timed(S.build_terrain_and_views, "terrain_s")
    S.fit_rpc_to_camera = timed(S.fit_rpc_to_camera, "rpc_fit_s")
    S.render_view = timed(S.render_view, "render_s")
    S.visible_view_count = timed(S.visible_view_count, "visibility_s")
    cfg = S.SceneConfig(preset=args.preset, size=args.size, views=3, seed=1)
    t0, c0 = time.perf_counter(), time.process_time()
    scene = S.make_scene(cfg)
    t1 = time.perf_counter()
    S.write_scene(scene, args.out)
    t2, c2 = time.perf_counter(), time.process_time()
    return {"total_s": t2 - t0, "cpu_s": c2 - c0, "write_s": t2 - t1 - spent["visibility_s"], **spent,
            "terrain_shape": list(scene.terrain.heights.shape),
            "height_range": [round(v) for v in scene.height_range]}


def _child_dataset(args) -> dict:
    from satpipe.synth.dataset import DatasetConfig, make_dataset

    cfg = DatasetConfig(n=args.n, patch=args.patch, seed=1)
    t0, c0 = time.perf_counter(), time.process_time()
    manifest = make_dataset(cfg, args.out)
    t1, c1 = time.perf_counter(), time.process_time()
    scenes = sum(len(s["scenes"]) for s in manifest["splits"].values())
    return {"total_s": t1 - t0, "cpu_s": c1 - c0, "scenes": scenes}


def _previews(png: Path, work: Path) -> None:
    from satpipe.pipelines.synth import run_synth
    from satpipe.synth.preview import write_preview
    from satpipe.synth.scene import SceneConfig

    cases = [(png, SceneConfig(preset="mountains", seed=2, size=512, views=3)),
             (png.with_name(png.stem + "_agile" + png.suffix),
              SceneConfig(preset="urban", seed=3, size=512, views=3, camera="agile", gsd=0.5))]
    for path, cfg in cases:
        folder = work / f"preview_{cfg.preset}_{cfg.camera}"
        run_synth(None, folder, cfg, overwrite=True)
        write_preview(folder, path)
        print(f"preview: {path}")


def _run(cmd: list[str]) -> tuple[dict, float]:
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
    out = proc.stdout.read()
    _, status, usage = os.wait4(proc.pid, 0)
    if status != 0:
        raise SystemExit(f"benchmark child failed: {' '.join(cmd)}")
    return json.loads(out.strip().splitlines()[-1]), usage.ru_maxrss / 1024.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="1024,5120")
    ap.add_argument("--presets", default="hills,mountains,urban")
    ap.add_argument("--big-presets", default="hills", help="presets run at sizes above 2048")
    ap.add_argument("--dataset", type=int, default=60, help="patches in the dataset case (0: skip)")
    ap.add_argument("--patch", type=int, default=128)
    ap.add_argument("--workdir", default=None)
    ap.add_argument("--preview", default=None, help="write scene previews to this PNG path")
    ap.add_argument("--child", choices=["scene", "dataset"], default=None, help=argparse.SUPPRESS)
    ap.add_argument("--preset", default="hills", help=argparse.SUPPRESS)
    ap.add_argument("--size", type=int, default=1024, help=argparse.SUPPRESS)
    ap.add_argument("--n", type=int, default=60, help=argparse.SUPPRESS)
    ap.add_argument("--out", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child == "scene":
        print(json.dumps(_child_scene(args)))
        return
    if args.child == "dataset":
        print(json.dumps(_child_dataset(args)))
        return

    work = Path(args.workdir or tempfile.mkdtemp(prefix="satpipe-bench-synth-"))
    if args.preview:
        _previews(Path(args.preview), work)
    me = [sys.executable, str(Path(__file__).resolve())]
    sizes = [int(s) for s in args.sizes.split(",") if s]
    if sizes:
        print("| scene | terrain grid | heights (m) | total (s) | CPU (s) | terrain (s) | RPC fits (s) "
              "| render (s) | rays/s (render) | visibility (s) | write (s) | peak RSS (MiB) |")
        print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for size in sizes:
        presets = args.presets.split(",") if size <= 2048 else args.big_presets.split(",")
        for preset in presets:
            out = work / f"{preset}_{size}"
            r, rss = _run(me + ["--child", "scene", "--preset", preset, "--size", str(size), "--out", str(out)])
            rays = 3 * size * size / max(r["render_s"], 1e-9)
            print(f"| {preset} {size}² × 3 views | {r['terrain_shape'][0]}² | {r['height_range'][0]}-"
                  f"{r['height_range'][1]} | {r['total_s']:.1f} | {r['cpu_s']:.1f} | {r['terrain_s']:.1f} | "
                  f"{r['rpc_fit_s']:.1f} | {r['render_s']:.1f} | {rays / 1e6:.2f} M | {r['visibility_s']:.1f} | "
                  f"{r['write_s']:.1f} | {rss:.0f} |",
                  flush=True)
    if args.dataset > 0:
        out = work / "dataset"
        r, rss = _run(me + ["--child", "dataset", "--n", str(args.dataset), "--out", str(out)]
                      + ["--patch", str(args.patch)])
        rate = args.dataset / r["total_s"]
        print()
        print("| training set | scenes | total (s) | CPU (s) | patches/s | est. 1000 patches (min) | peak RSS (MiB) |")
        print("|---|---|---|---|---|---|---|")
        print(f"| {args.dataset} patches of {args.patch}² × 3 views | {r['scenes']} | {r['total_s']:.1f} | "
              f"{r['cpu_s']:.1f} | {rate:.2f} | {1000 / rate / 60:.0f} | {rss:.0f} |")


if __name__ == "__main__":
    main()
