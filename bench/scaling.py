"""Speed-up curve of `satpipe run` on a synthetic scene: serial against local Dask clusters.

    .venv/bin/python bench/scaling.py [--preset hills --seed 7 --size 768 --gsd 2.1 --views 3]
                                      [--workers 1 2] [--weights FILE] [--out DIR]

The scene is made once with `satpipe synth`; then every scheduler gets a fresh
`python -m satpipe.cli run --scene ... --truth ...` process into an empty folder (nothing
cached). Wall time is measured around that process (interpreter start and cluster start
included); the infer and fuse-dsm seconds are the run's own (summary.json). Peak RSS is the
largest resident memory of the process tree (the run, the Dask scheduler and nanny
processes, the workers), sampled every 50 ms, so a cluster's figure counts every worker.
Each DSM is compared with the serial one: same bytes, and the largest height difference.
The speed-up is bounded by the tasks there are: infer has one task per reference view.
Prints markdown tables; run it alone on the machine (timings are published).
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline import REPO, measured_scene_run, stage_times


@dataclass(frozen=True)
class SceneSpec:
    """The synthetic scene of the curve (`satpipe synth` options)."""

    preset: str = "hills"
    seed: int = 7
    size: int = 768
    gsd: float = 2.1
    views: int = 3

    def synth_args(self) -> list[str]:
        return ["--preset", self.preset, "--seed", str(self.seed), "--size", str(self.size),
                "--gsd", str(self.gsd), "--views", str(self.views)]


@dataclass
class SchedulerRun:
    """One measured `satpipe run` with a scheduler."""

    scheduler: str
    wall_s: float
    peak_mib: float
    stages: dict[str, float]
    dsm: Path


def make_scene(spec: SceneSpec, folder: Path) -> Path:
    """Write the scene with `satpipe synth` (once: an existing complete scene is reused)."""
    if not (folder / "scene.json").exists():
        cmd = [sys.executable, "-m", "satpipe.cli", "-q", "synth", *spec.synth_args(), "--out", str(folder),
               "--overwrite"]
        subprocess.run(cmd, cwd=REPO, check=True, stdout=subprocess.DEVNULL)
    return folder


def run_with(scheduler: str, scene: Path, out: Path, weights: str | None) -> SchedulerRun:
    """A fresh, uncached `satpipe run` of the scene on one scheduler."""
    run_dir = out / f"run_{scheduler.replace(':', '')}"
    m = measured_scene_run(scene, run_dir, scheduler, weights)
    return SchedulerRun(scheduler, m["wall_s"], m["tree_peak_mb"], stage_times(run_dir), run_dir / "dsm.tif")


def max_height_difference(a: Path, b: Path) -> float:
    """Largest |a - b| over cells valid in both DSMs (inf when their validity masks differ)."""
    import rasterio

    with rasterio.open(a) as ra, rasterio.open(b) as rb:
        za, zb = ra.read(1, masked=True), rb.read(1, masked=True)
    if za.shape != zb.shape or not np.array_equal(np.ma.getmaskarray(za), np.ma.getmaskarray(zb)):
        return float("inf")
    valid = ~np.ma.getmaskarray(za)
    return float(np.max(np.abs(za.data[valid].astype(np.float64) - zb.data[valid]))) if valid.any() else 0.0


def print_table(runs: list[SchedulerRun]) -> None:
    serial = runs[0]
    reference = serial.dsm.read_bytes()
    print("| scheduler | wall (s) | speed-up | infer (s) | infer speed-up | fuse-dsm (s) | peak RSS, all processes "
          "(MiB) | DSM = serial |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | --- |")
    for r in runs:
        if r.dsm.read_bytes() == reference:
            same = "same bytes"
        else:
            diff = max_height_difference(serial.dsm, r.dsm)
            same = f"max abs(Δ) {diff:.2g} m" + (" (≤ 1e-6 m)" if diff <= 1e-6 else "")
        print(f"| {r.scheduler} | {r.wall_s:.1f} | {serial.wall_s / r.wall_s:.2f} | {r.stages['infer']:.1f} | "
              f"{serial.stages['infer'] / r.stages['infer']:.2f} | {r.stages['fuse-dsm']:.1f} | {r.peak_mib:.0f} | "
              f"{same} |")
    print()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    defaults = SceneSpec()
    parser.add_argument("--preset", default=defaults.preset)
    parser.add_argument("--seed", type=int, default=defaults.seed)
    parser.add_argument("--size", type=int, default=defaults.size, help="image width and height (px)")
    parser.add_argument("--gsd", type=float, default=defaults.gsd)
    parser.add_argument("--views", type=int, default=defaults.views)
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="local cluster sizes")
    parser.add_argument("--weights", default=None,
                        help="weights file (default: the shipped weights); copied once, so every run uses the same")
    parser.add_argument("--out", default=str(REPO / "bench" / "out" / "scaling"))
    args = parser.parse_args()
    from satpipe.mvs.weights_file import default_weights_path

    spec = SceneSpec(args.preset, args.seed, args.size, args.gsd, args.views)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    source = Path(args.weights) if args.weights else default_weights_path()
    if not source.exists():
        raise SystemExit(f"no weights at {source}: give --weights")
    weights = str(out / "weights.pt")  # one snapshot for every run
    shutil.copyfile(source, weights)
    scene = make_scene(spec, out / f"scene_{spec.preset}_{spec.size}_seed{spec.seed}")
    load = os.getloadavg()[0]
    runs = [run_with(s, scene, out, weights) for s in ["serial", *(f"local:{n}" for n in args.workers)]]
    usable = len(os.sched_getaffinity(0))
    print(f"## `satpipe run`, synthetic {spec.preset} {spec.size}² px × {spec.views} views, {spec.gsd} m GSD "
          f"(seed {spec.seed}); {usable} usable cores, load average {load:.1f} before\n")
    print_table(runs)
    print("Stages of the serial run (s): " + ", ".join(f"{k} {v:.1f}" for k, v in runs[0].stages.items()) + "\n")


if __name__ == "__main__":
    main()
