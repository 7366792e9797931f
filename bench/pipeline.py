"""Benchmark of `satpipe run` end to end: the Pléiades triplet, cost per km² and per megapixel,
and the speed-up of a local Dask cluster.

    .venv/bin/python bench/pipeline.py                      # Pléiades + synthetic 256 and 512 px
    .venv/bin/python bench/pipeline.py --scaling --size 512 # serial, local:1, local:2 on one scene
    .venv/bin/python bench/pipeline.py --upsample 2         # Pléiades with and without [infer] upsample
    .venv/bin/python bench/pipeline.py --refine             # Pléiades with and without [infer] refine

Every run is a fresh `python -m satpipe.cli run` process into an empty folder (nothing
cached); wall time is measured around it (interpreter start included), peak RSS is the
largest resident memory of that process and all its children (Dask workers), sampled every
50 ms. The Pléiades run uses pipelines/pleiades.toml (S2P's ROI, img_02 first) and
compares the DSM with S2P's expected DSM: agreement with another program, not accuracy.
Prints markdown tables; run it through `flock /tmp/satpipe-heavy.lock` on a shared machine.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import psutil

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

#: targets from the issue: S2P's wall time on this machine, memory, and CARS's agreement with S2P
TARGET_SECONDS = 50.0
TARGET_RSS_MB = 1024.0
TARGET_MEDIAN_M = 0.41
TARGET_WITHIN_1M = 87.0
TARGET_COMPLETENESS = 94.0


def _rel(path: Path) -> str:
    try:
        return str(Path(path).resolve().relative_to(REPO))
    except ValueError:
        return str(path)


def measured_run(args: list[str]) -> dict:
    """Run `satpipe ARGS` in a child process; wall time and peak RSS of its process tree."""
    cmd = [sys.executable, "-m", "satpipe.cli", "-q", *args]
    start = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    peak = [0]
    stop = threading.Event()

    def sample() -> None:
        try:
            root = psutil.Process(proc.pid)
            while not stop.wait(0.05):
                total = 0
                for p in [root, *root.children(recursive=True)]:
                    try:
                        total += p.memory_info().rss
                    except psutil.Error:
                        pass
                peak[0] = max(peak[0], total)
        except psutil.Error:
            pass

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    out, err = proc.communicate()
    wall = time.perf_counter() - start
    stop.set()
    sampler.join()
    if proc.returncode != 0:
        raise SystemExit(f"satpipe {' '.join(args)} failed ({proc.returncode}):\n{err[-3000:]}")
    return {"wall_s": wall, "tree_peak_mb": peak[0] / 2**20, "stdout": out}


def stage_times(run_dir: Path) -> dict[str, float]:
    summary = json.loads((run_dir / "summary.json").read_text())
    return {s["stage"]: s["seconds"] for s in summary["stages"]}


def stage_peaks(run_dir: Path) -> dict[str, float]:
    """Peak RSS (MB) of the run's process while each stage ran (summary.json)."""
    summary = json.loads((run_dir / "summary.json").read_text())
    return {s["stage"]: s["peak_rss_mb"] for s in summary["stages"] if s.get("peak_rss_mb") is not None}


def bench_pleiades(out: Path, weights: str | None, scheduler: str) -> None:
    from satpipe.pipelines.demo import find_real_data

    find_real_data(REPO.parent / "shared" / "data" / "pleiades_s2p")  # refuses clearly when absent
    run_dir = out / "pleiades"
    shutil.rmtree(run_dir, ignore_errors=True)
    args = ["run", "pipelines/pleiades.toml", "--out", str(run_dir), "--scheduler", scheduler]
    if weights:
        args += ["--weights", weights]
    m = measured_run(args)
    metrics = json.loads((run_dir / "evaluate" / "metrics.json").read_text())["rows"][0]
    times = stage_times(run_dir)
    print(f"## Pléiades triplet, S2P's ROI (x 150, y 150, w 700, h 700 of img_02), scheduler {scheduler}\n")
    print("| figure | satpipe | target |")
    print("| --- | ---: | ---: |")
    print(f"| wall time (s) | {m['wall_s']:.1f} | ≤ {TARGET_SECONDS:.0f} (S2P here) |")
    print(f"| wall time / S2P's | {m['wall_s'] / TARGET_SECONDS:.2f} | ≤ 1 |")
    print(f"| peak RSS, all processes (MB) | {m['tree_peak_mb']:.0f} | ≤ {TARGET_RSS_MB:.0f} |")
    print(f"| median abs(Δ) to S2P (m) | {metrics['median']:.3f} | ≤ {TARGET_MEDIAN_M} (CARS) |")
    print(f"| share within 1 m of S2P (%) | {metrics['le_1.0']:.1f} | ≥ {TARGET_WITHIN_1M:.0f} (CARS) |")
    print(f"| completeness (%) | {metrics['completeness']:.1f} | ≥ {TARGET_COMPLETENESS:.0f} |")
    print(f"| MAE / NMAD to S2P (m) | {metrics['mae']:.3f} / {metrics['nmad']:.3f} | |")
    print()
    print("Stage seconds: " + ", ".join(f"{k} {v:.1f}" for k, v in times.items()) + "\n")
    print("Stage peak RSS (MiB): " + ", ".join(f"{k} {v:.0f}" for k, v in stage_peaks(run_dir).items()) + "\n")


def bench_infer_option(out: Path, weights: str | None, option: str, value) -> None:
    """The Pléiades run as configured and with `[infer] option = value`, side by side."""
    import tomllib

    import tomli_w

    from satpipe.pipelines.demo import find_real_data

    find_real_data(REPO.parent / "shared" / "data" / "pleiades_s2p")
    base = REPO / "pipelines" / "pleiades.toml"
    config = tomllib.loads(base.read_text())
    config["images"] = [str((base.parent / p).resolve()) for p in config["images"]]
    config["truth"] = str((base.parent / config["truth"]).resolve())
    config.setdefault("infer", {})[option] = value
    setting = f"{option} = {tomli_w.dumps({'v': value})[4:].strip()}"
    out.mkdir(parents=True, exist_ok=True)
    (out / f"pleiades_{option}.toml").write_text(tomli_w.dumps(config))
    print(f"## Pléiades triplet, S2P's ROI: `[infer] {setting}` against the default\n")
    print("| run | wall (s) | infer (s) | peak RSS, all processes (MB) | within 1 m of S2P (%) | median abs(Δ) (m) "
          "| completeness (%) |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    rows = []
    for name, cfg in (("default", base), (setting, out / f"pleiades_{option}.toml")):
        run_dir = out / f"pleiades_{name.replace(' = ', '')}"
        shutil.rmtree(run_dir, ignore_errors=True)
        args = ["run", str(cfg), "--out", str(run_dir)] + (["--weights", weights] if weights else [])
        m = measured_run(args)
        metrics = json.loads((run_dir / "evaluate" / "metrics.json").read_text())["rows"][0]
        rows.append(m["wall_s"])
        print(f"| {name} | {m['wall_s']:.1f} | {stage_times(run_dir)['infer']:.1f} | {m['tree_peak_mb']:.0f} | "
              f"{metrics['le_1.0']:.2f} | {metrics['median']:.3f} | {metrics['completeness']:.2f} |")
    print(f"\nwall time ratio: {rows[1] / rows[0]:.2f}\n")


def _synth_scene(out: Path, size: int) -> Path:
    from satpipe.pipelines.synth import run_synth
    from satpipe.synth.scene import SceneConfig

    folder = out / f"scene_{size}"
    if not (folder / "scene.json").exists():
        run_synth(None, folder, SceneConfig(preset="mountains", seed=7, size=size), overwrite=True)
    return folder


def measured_scene_run(scene: Path, run_dir: Path, scheduler: str, weights: str | None) -> dict:
    """A fresh, uncached, measured `satpipe run` of a synthetic scene against its own truth."""
    shutil.rmtree(run_dir, ignore_errors=True)
    args = ["run", "--scene", str(scene), "--truth", str(scene / "gt" / "dsm.tif"), "--out", str(run_dir),
            "--scheduler", scheduler]
    if weights:
        args += ["--weights", weights]
    return measured_run(args)


def _synthetic_run(out: Path, size: int, weights: str | None, scheduler: str, tag: str) -> tuple[dict, Path]:
    run_dir = out / f"run_{size}_{tag}"
    return measured_scene_run(_synth_scene(out, size), run_dir, scheduler, weights), run_dir


def bench_cost(out: Path, sizes: list[int], weights: str | None) -> None:
    from satpipe.io.scene import load_scene

    print("## Cost per km² and per megapixel (synthetic mountains, 3 views, 2.1 m GSD, serial)\n")
    print("| scene (px) | area (km²) | input (MP) | wall (s) | s / km² | s / MP | peak RSS (MB) | infer (s) "
          "| median abs(Δ) to truth (m) |")
    print("| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for size in sizes:
        m, run_dir = _synthetic_run(out, size, weights, "serial", "serial")
        scene = load_scene(_synth_scene(out, size))
        area = (size * scene.gsd) ** 2 / 1e6
        megapixels = sum(v.width * v.height for v in scene.views) / 1e6
        metrics = json.loads((run_dir / "evaluate" / "metrics.json").read_text())["rows"][0]
        print(f"| {size} | {area:.3f} | {megapixels:.2f} | {m['wall_s']:.1f} | {m['wall_s'] / area:.0f} | "
              f"{m['wall_s'] / megapixels:.1f} | {m['tree_peak_mb']:.0f} | {stage_times(run_dir)['infer']:.1f} | "
              f"{metrics['median']:.2f} |")
    print()


def bench_scaling(out: Path, size: int, weights: str | None, workers: list[int]) -> None:
    print(f"## Speed-up of a local Dask cluster (synthetic {size} px, 3 views; {os.cpu_count()} cores)\n")
    print("| scheduler | wall (s) | infer (s) | fuse-dsm (s) | speed-up vs serial | peak RSS, all processes (MB) "
          "| DSM bytes = serial |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | --- |")
    serial, serial_dir = _synthetic_run(out, size, weights, "serial", "serial")
    reference = (serial_dir / "dsm.tif").read_bytes()
    rows = [("serial", serial, serial_dir)]
    for n in workers:
        m, run_dir = _synthetic_run(out, size, weights, f"local:{n}", f"local{n}")
        rows.append((f"local:{n}", m, run_dir))
    for name, m, run_dir in rows:
        t = stage_times(run_dir)
        same = (run_dir / "dsm.tif").read_bytes() == reference
        print(f"| {name} | {m['wall_s']:.1f} | {t['infer']:.1f} | {t['fuse-dsm']:.1f} | "
              f"{serial['wall_s'] / m['wall_s']:.2f} | {m['tree_peak_mb']:.0f} | {'yes' if same else 'NO'} |")
    print()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--weights", default=None,
                        help="weights file (default: the shipped weights); copied once, so every run uses the same")
    parser.add_argument("--sizes", type=int, nargs="*", default=[256, 512],
                        help="synthetic scene sizes (px); none: the Pléiades run only")
    parser.add_argument("--skip-real", action="store_true", help="leave out the Pléiades run")
    parser.add_argument("--scheduler", default="serial", help="scheduler of the Pléiades run")
    parser.add_argument("--scaling", action="store_true", help="only the Dask speed-up curve")
    parser.add_argument("--size", type=int, default=512, help="scene size of the speed-up curve")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="local cluster sizes")
    parser.add_argument("--upsample", type=int, default=0, metavar="N",
                        help="only the Pléiades run with and without [infer] upsample = N")
    parser.add_argument("--refine", action="store_true",
                        help="only the Pléiades run with and without [infer] refine = true")
    parser.add_argument("--out", default=str(REPO / "bench" / "out" / "pipeline"))
    args = parser.parse_args()
    from satpipe.mvs.weights_file import default_weights_path

    if args.weights is None and not default_weights_path().exists():
        raise SystemExit(f"no shipped weights at {_rel(default_weights_path())}: give --weights")
    from satpipe.mvs.weights_file import read_weights

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    source = Path(args.weights) if args.weights else default_weights_path()
    weights = str(out / "weights.pt")  # one snapshot for every run of this benchmark
    shutil.copyfile(source, weights)
    info = read_weights(weights).get("info", {})
    print(f"weights: {_rel(source)} ({', '.join(f'{k} {v}' for k, v in info.items()) or 'no info'}); "
          f"torch threads per inference task: 1; load average {os.getloadavg()[0]:.1f}\n")
    if args.scaling:
        bench_scaling(out, args.size, weights, args.workers)
        return
    if args.upsample or args.refine:
        for option, value in (("upsample", args.upsample), ("refine", args.refine)):
            if value:
                bench_infer_option(out, weights, option, value)
        return
    if not args.skip_real:
        bench_pleiades(out, weights, args.scheduler)
    if args.sizes:
        bench_cost(out, args.sizes, weights)


if __name__ == "__main__":
    main()
