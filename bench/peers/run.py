"""Side-by-side benchmark: S2P, CARS and satpipe on the same data, on this machine.

    .venv/bin/python bench/peers/run.py [--datasets pair triplet synth] [--tools s2p cars satpipe]

Installs come first: `bash bench/peers/setup.sh` (S2P and CARS in bench/peers/envs/).
For each dataset every tool runs as its own measured process (wall time, CPU time, peak
memory of its process tree: bench/peers/measure.py); then every DSM is compared with every
other one (bench/peers/compare.py). Results: bench/out/peers/<dataset>/<tool>/ (each tool's
own output and log, and run.json with its figures), bench/out/peers/report.md (the tables)
and bench/out/peers/results.json. A tool whose run.json shows success is not run again
unless --rerun names it.

Datasets:
- pair, triplet: the Pléiades crops of ../shared/data/pleiades_s2p with the ROI of their
  config.json; S2P's shipped DSM (expected_output/) is one more DSM in the comparison. None
  of the DSMs is ground truth.
- synth: a ZY-3-like tri-linear three-view scene made by satpipe synth (GeoTIFF images with
  RPC tags, and a true DSM), where every DSM also gets true errors.
- synth-hills, synth-mountains, synth-plateau (cliffs), synth-valley (a gorge), synth-plains,
  synth-urban (a village): one smaller scene of each terrain preset, made the same way with
  seeds (8100 + preset index) that no training run of the shipped weights used.
- synth-urban-fine, synth-urban-agile: the urban preset at 0.5 m GSD (seed 8400, unused by
  training), as a tri-linear triplet and as three agile views of different dates (sun and
  azimuth differ, convergence 24-44 degrees): buildings tens of pixels wide, as in
  Pléiades or WorldView imagery of a town.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import re
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import psutil

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
sys.path.insert(0, str(HERE))

from compare import THRESHOLD_M, agreement, registered_agreement, roi_completeness  # noqa: E402
from measure import run_measured  # noqa: E402
from peer_configs import cars_config, constant_dem, s2p_config  # noqa: E402

from satpipe.evaluation.metrics import threshold_key  # noqa: E402
from satpipe.geometry.rpc import read_rpc  # noqa: E402
from satpipe.synth.terrain import PRESETS  # noqa: E402

log = logging.getLogger("peers")

ENVS = HERE / "envs"
S2P_PYTHON = ENVS / "s2p" / "bin" / "python"
CARS_EXE = ENVS / "cars" / "bin" / "cars"
SATPIPE_EXE = REPO / ".venv" / "bin" / "satpipe"
TOOLS = ("s2p", "cars", "satpipe")
TOOL_NAMES = {"s2p": "S2P 1.0b25", "cars": "CARS 1.3.0", "satpipe": "satpipe"}
SHIPPED = "S2P shipped DSM"

#: terrain height ranges of the Pléiades crops, as ../shared/data/DATA.md states them; they
#: only place CARS's initial elevation and the ROI footprint, never a result
PLEIADES_HEIGHTS = {"pair": (2270.0, 2376.0), "triplet": (80.0, 280.0)}

#: the synthetic scenes, with a true DSM: ZY-3-like tri-linear views (±22° fore/aft) unless
#: "camera" says agile; "synth" is the first one compared, the synth-<preset> scenes one per
#: terrain preset, the synth-urban-* ones a town at 0.5 m
SYNTH_SETS = {"synth": {"preset": "hills", "seed": 7, "size": 768, "views": 3, "gsd": 2.1},
              **{f"synth-{p}": {"preset": p, "seed": 8100 + i, "size": 512, "views": 3, "gsd": 2.3}
                 for i, p in enumerate(PRESETS)},
              "synth-urban-fine": {"preset": "urban", "seed": 8400, "size": 512, "views": 3, "gsd": 0.5},
              "synth-urban-agile": {"preset": "urban", "seed": 8400, "size": 512, "views": 3, "gsd": 0.5,
                                    "camera": "agile"}}


@dataclass
class Dataset:
    """What every tool gets: images (reference first), area, height range, output grid."""

    name: str
    images: list[Path]
    roi: dict[str, int] | None  # S2P ROI in the reference image; None: the whole image
    footprint: list[tuple[float, float]]  # lon/lat ring of the area on the ground
    height_range: tuple[float, float]
    epsg: int
    resolution: float
    s2p_settings: dict[str, Any]
    references: dict[str, Path] = field(default_factory=dict)  # DSMs not made here (shipped, truth)
    truth: Path | None = None
    scene: Path | None = None  # a satpipe scene folder holding the images, when there is one
    visible_views: Path | None = None  # on the truth's grid: how many views truly see each cell

    @property
    def pairing(self) -> list[tuple[str, str]]:
        ids = [p.stem for p in self.images]
        return [(ids[0], other) for other in ids[1:]]


# ----------------------------------------------------------------------------- datasets
def _roi_footprint(image: Path, roi: dict[str, int], height: float, n: int = 8) -> list[tuple[float, float]]:
    """Lon/lat ring of the ROI's outline (pixel edges) in `image`, localized at `height`."""
    rpc = read_rpc(image)
    x0, y0 = roi["x"] - 0.5, roi["y"] - 0.5  # pixel-centre convention: the ROI's outer edges
    x1, y1 = x0 + roi["w"], y0 + roi["h"]
    t = np.linspace(0.0, 1.0, n, endpoint=False)
    cols = np.concatenate([x0 + (x1 - x0) * t, np.full(n, x1), x1 - (x1 - x0) * t, np.full(n, x0)])
    rows = np.concatenate([np.full(n, y0), y0 + (y1 - y0) * t, np.full(n, y1), y1 - (y1 - y0) * t])
    lon, lat = rpc.localization(cols, rows, np.full(cols.shape, height))
    return list(zip(np.asarray(lon).tolist(), np.asarray(lat).tolist()))


def pleiades_dataset(data: Path, name: str) -> Dataset:
    import rasterio

    folder = data / f"input_{name}"
    cfg = json.loads((folder / "config.json").read_text())
    images = [folder / im["img"] for im in cfg["images"]]
    shipped = data / "expected_output" / name / "dsm.tif"
    with rasterio.open(shipped) as ds:
        epsg = ds.crs.to_epsg()
    lo, hi = PLEIADES_HEIGHTS[name]
    return Dataset(name=name, images=images, roi=cfg["roi"], footprint=_roi_footprint(images[0], cfg["roi"], (lo + hi) / 2),
                   height_range=(lo, hi), epsg=epsg, resolution=float(cfg["dsm_resolution"]),
                   s2p_settings=cfg, references={SHIPPED: shipped})


def _make_synth_scene(folder: Path, spec: dict[str, Any]) -> None:
    """The scene of one SYNTH_SETS entry through `satpipe synth`."""
    cmd = [str(SATPIPE_EXE), "synth", "--preset", spec["preset"], "--seed", str(spec["seed"]),
           "--size", str(spec["size"]), "--views", str(spec["views"]), "--gsd", str(spec["gsd"]),
           "--camera", spec.get("camera", "trilinear"), "--out", str(folder)]
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"satpipe synth failed: {done.stderr.strip()}")


def _check_rpc_readable_by_peers(image: Path) -> None:
    """Refuse a scene whose RPC, as GDAL gives it, is not plain numbers (a sidecar with units).

    Scenes made before `satpipe synth` wrote its `<id>.rpc` sidecars without units break
    rpcm (S2P's RPC reader), which parses GDAL's RPC texts with float().
    """
    import rasterio

    with rasterio.open(image) as ds:
        tags = ds.tags(ns="RPC")
    try:
        float(tags["LINE_OFF"])
    except (KeyError, ValueError):
        raise RuntimeError(f"{image}: GDAL's RPC LINE_OFF is {tags.get('LINE_OFF')!r}, not a number; "
                           f"delete {image.parents[1]} so that satpipe synth makes the scene again") from None


def synth_dataset(out: Path, name: str) -> Dataset:
    import rasterio

    from satpipe.io.scene import load_scene

    folder = out / name / "scene"
    if not (folder / "scene.json").exists():
        _make_synth_scene(folder, SYNTH_SETS[name])
    scene = load_scene(folder)
    views = sorted(scene.views, key=lambda v: v.satellite_zenith if v.satellite_zenith is not None else 0.0)
    truth = scene.product_path("gt_dsm")
    with rasterio.open(truth) as ds:
        epsg, resolution = ds.crs.to_epsg(), abs(ds.transform.a)
    ring = [tuple(p) for p in scene.aoi["coordinates"][0]]
    settings = {"tile_size": 300, "horizontal_margin": 20, "vertical_margin": 5, "msk_erosion": 0}
    # the peers read the scene's images directly: GDAL takes the RPC from each image's
    # <id>.rpc sidecar, which holds the same values as the GeoTIFF tags
    images = [Path(v.image).resolve() for v in views]
    for image in images:
        _check_rpc_readable_by_peers(image)
    return Dataset(name=name, images=images, roi=None, footprint=ring,
                   height_range=tuple(scene.height_range), epsg=epsg, resolution=resolution,
                   s2p_settings=settings, references={"truth": truth}, truth=truth, scene=folder,
                   visible_views=(scene.product_path("gt_visible_views") if "gt_visible_views" in scene.products
                                  else None))


# ----------------------------------------------------------------------------- tools
def _workers() -> int:
    return os.cpu_count() or 1


def run_s2p(ds: Dataset, folder: Path, timeout: float) -> tuple[dict, Path]:
    cfg = s2p_config(ds.images, ds.roi, folder / "output", ds.s2p_settings, ds.resolution, _workers())
    cfg_path = folder / "config.json"
    cfg_path.write_text(json.dumps(cfg, indent=2))
    env = dict(os.environ, SRTM4_CACHE=str(folder / "srtm_cache_must_stay_empty"))
    m = run_measured([str(S2P_PYTHON), str(HERE / "s2p_offline.py"), str(cfg_path)], folder / "log.txt",
                     env=env, timeout_s=timeout)
    return m.to_dict(), folder / "output" / "dsm.tif"


def run_cars(ds: Dataset, folder: Path, timeout: float) -> tuple[dict, Path]:
    dem = constant_dem(folder / "initial_elevation.tif", ds.footprint, sum(ds.height_range) / 2)
    sensors = {p.stem: p for p in ds.images}
    cfg = cars_config(sensors, ds.pairing, ds.footprint, dem, folder / "output", ds.epsg, _workers())
    cfg_path = folder / "config.json"
    cfg_path.write_text(json.dumps(cfg, indent=2))
    m = run_measured([str(CARS_EXE), str(cfg_path)], folder / "log.txt", timeout_s=timeout)
    return m.to_dict(), folder / "output" / "dsm" / "dsm.tif"


def run_satpipe(ds: Dataset, folder: Path, timeout: float) -> tuple[dict, Path]:
    """`satpipe run` on the same images and area, with the options its --help offers."""
    probe = subprocess.run([str(SATPIPE_EXE), "run"], capture_output=True, text=True)
    if "not implemented" in probe.stderr:
        return {"returncode": None, "status": "not available yet (satpipe run is not implemented)"}, folder / "none"
    done = subprocess.run([str(SATPIPE_EXE), "run", "--help"], capture_output=True, text=True)
    if done.returncode != 0:
        last = (done.stderr.strip().splitlines() or ["no output"])[-1]
        return {"returncode": done.returncode, "status": f"not available (satpipe run --help failed: {last})"}, \
            folder / "none"
    helptext = done.stdout
    cmd = [str(SATPIPE_EXE), "run", "--out", str(folder / "output")]
    if ds.scene is not None and "--scene" in helptext:
        cmd += ["--scene", str(ds.scene)]
    else:
        cmd += [str(p) for p in ds.images]
        if ds.roi is not None and "--window" in helptext:
            cmd += ["--window", *(str(ds.roi[k]) for k in ("x", "y", "w", "h"))]
        elif "--bbox" in helptext:
            lon, lat = np.array(ds.footprint).T
            cmd += ["--bbox", *(f"{v:.7f}" for v in (lon.min(), lat.min(), lon.max(), lat.max()))]
        if "--height-range" in helptext:
            cmd += ["--height-range", *(f"{h:g}" for h in ds.height_range)]
    for flag, value in (("--resolution", f"{ds.resolution:g}"), ("--crs", str(ds.epsg))):
        if flag in helptext:
            cmd += [flag, value]
    m = run_measured(cmd, folder / "log.txt", timeout_s=timeout)
    return m.to_dict(), folder / "output" / "dsm.tif"


RUNNERS = {"s2p": run_s2p, "cars": run_cars, "satpipe": run_satpipe}
INSTALLED = {"s2p": S2P_PYTHON, "cars": CARS_EXE, "satpipe": SATPIPE_EXE}


def run_tool(tool: str, ds: Dataset, out: Path, rerun: bool, timeout: float) -> dict[str, Any]:
    folder = out / ds.name / tool
    record = folder / "run.json"
    if record.exists() and not rerun:
        previous = json.loads(record.read_text())
        if previous.get("dsm") and Path(previous["dsm"]).exists():
            log.info("%s on %s: reusing %s", tool, ds.name, record)
            return previous
    if not INSTALLED[tool].exists():
        return {"tool": tool, "status": f"not installed ({INSTALLED[tool]} missing; run bench/peers/setup.sh)"}
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    log.info("running %s on %s", tool, ds.name)
    load_start = os.getloadavg()[0]
    figures, dsm = RUNNERS[tool](ds, folder, timeout)
    figures.update(tool=tool, load_1min_start=load_start, load_1min_end=os.getloadavg()[0])
    if "status" not in figures:
        ok = figures["returncode"] == 0 and dsm.exists()
        figures["status"] = "ok" if ok else ("timed out" if figures["timed_out"] else
                                             f"failed (exit {figures['returncode']}; see {figures['log']})")
        figures["dsm"] = str(dsm) if ok else None
    if tool == "s2p":
        cache = folder / "srtm_cache_must_stay_empty"
        figures["srtm_tiles_fetched"] = len(list(cache.iterdir())) if cache.exists() else 0
    record.write_text(json.dumps(figures, indent=2))
    log.info("%s on %s: %s (%.1f s)", tool, ds.name, figures["status"], figures.get("wall_s") or 0.0)
    return figures


# ----------------------------------------------------------------------------- comparison
def compare_dataset(ds: Dataset, runs: dict[str, dict], out: Path) -> dict[str, Any]:
    dsms = dict(ds.references)
    for tool, r in runs.items():
        if r.get("dsm"):
            dsms[TOOL_NAMES[tool]] = Path(r["dsm"])
    completeness = {name: roi_completeness(path, ds.footprint) for name, path in dsms.items()}
    cars_invalidity = Path(runs.get("cars", {}).get("dsm") or "none").parent / "invalidity_mask.tif"
    unfilled = {}
    if cars_invalidity.exists():
        unfilled[TOOL_NAMES["cars"]] = roi_completeness(Path(runs["cars"]["dsm"]), ds.footprint, cars_invalidity)
    names = list(dsms)
    pairs = []
    for j, b in enumerate(names):
        later = names[j + 1:]
        if not later:
            continue
        eval_dir = out / ds.name / "evaluate" / f"against_{b.replace(' ', '_')}"
        rows = registered_agreement([dsms[a] for a in later], later, dsms[b], eval_dir)
        for a, row in zip(later, rows):
            pairs.append({"a": a, "b": b, **agreement(dsms[a], dsms[b]), "registered": row,
                          "evaluate_report": str(eval_dir / "report.md")})
    seen_by_two = {}  # true errors where two views or more truly see the ground
    if ds.truth is not None and ds.visible_views is not None:
        import rasterio

        with rasterio.open(ds.visible_views) as src:
            within = src.read(1) >= 2
        seen_by_two = {name: agreement(path, ds.truth, within)["raw"] for name, path in dsms.items()
                       if path != ds.truth}
    return {"dsms": {k: str(v) for k, v in dsms.items()}, "completeness": completeness,
            "completeness_unfilled": unfilled, "pairs": pairs, "seen_by_two": seen_by_two}


# ----------------------------------------------------------------------------- report
def _f(value, digits=2) -> str:
    return "–" if value is None else f"{value:.{digits}f}"


def machine() -> str:
    cpu = platform.processor() or "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem = psutil.virtual_memory().total / 1024 ** 3
    return f"{cpu}, {os.cpu_count()} cores, {mem:.0f} GiB memory, {platform.system()} {platform.release()}"


def dataset_tables(ds: Dataset, runs: dict[str, dict], comp: dict[str, Any]) -> str:
    le = threshold_key(THRESHOLD_M)
    lines = [f"### {ds.name}", ""]
    if ds.truth is None:
        lines += ["None of these DSMs is ground truth: S2P's shipped DSM is another program's output, "
                  "and agreement between two DSMs is not accuracy.", ""]
    lines += ["| DSM | status | wall (s) | CPU (s) | peak RSS, tree (MiB) | peak PSS, tree (MiB) | "
              "load (1 min) before, after | ROI completeness (%) |", "|---|---|---:|---:|---:|---:|---:|---:|"]
    for name in ds.references:
        lines.append(f"| {name} | not run here | – | – | – | – | – | {_f(comp['completeness'].get(name), 1)} |")
    for tool, r in runs.items():
        name = TOOL_NAMES[tool]
        load = (f"{r['load_1min_start']:.1f}, {r['load_1min_end']:.1f}" if "load_1min_start" in r else "–")
        done = _f(comp["completeness"].get(name), 1)
        if name in comp.get("completeness_unfilled", {}):
            done += f" ({_f(comp['completeness_unfilled'][name], 1)} unfilled)"
        status = re.sub(r"; see [^)]*", "", str(r.get("status")))
        lines.append(f"| {name} | {status} | {_f(r.get('wall_s'), 1)} | {_f(r.get('cpu_s'), 1)} | "
                     f"{_f(r.get('peak_rss_tree_mib'), 0)} | {_f(r.get('peak_pss_tree_mib'), 0)} | {load} | {done} |")
    lines += ["", f"Agreement of DSM A with DSM B on B's grid (Δ = A − B). Centred: after subtracting the "
              f"median offset. Registered: `satpipe evaluate --align` (horizontal shift and Z offset).", "",
              "| A | B | cells | median offset (m) | median \\|Δ\\| (m) | centred median \\|Δ\\| (m) | "
              f"centred NMAD (m) | centred ≤{THRESHOLD_M:g} m (%) | registered median \\|Δ\\| (m) | "
              f"registered ≤{THRESHOLD_M:g} m (%) | shift col, row (cells) |",
              "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for p in comp["pairs"]:
        c, raw, reg = p.get("centred", {}), p["raw"], p["registered"]
        shift = (f"{reg['shift_col']:+.2f}, {reg['shift_row']:+.2f}" if reg.get("shift_col") is not None else "–")
        lines.append(f"| {p['a']} | {p['b']} | {p['n_cells']} | {_f(p.get('median_offset'), 3)} | "
                     f"{_f(raw.get('median'), 3)} | {_f(c.get('median'), 3)} | {_f(c.get('nmad'), 3)} | "
                     f"{_f(c.get(le), 1)} | {_f(reg.get('median'), 3)} | {_f(reg.get(le), 1)} | {shift} |")
    if ds.truth is not None:
        lines += ["", "True errors against the synthetic scene's DSM (Δ = DSM − truth, no offset removed; "
                  "completeness: share of the truth's cells with a valid height; the last two columns over "
                  "the cells two views or more truly see, the scene's gt/visible_views.tif).", "",
                  "| DSM | MAE (m) | RMSE (m) | median \\|Δ\\| (m) | NMAD (m) | bias (m) | "
                  f"≤{THRESHOLD_M:g} m (%) | completeness (%) | MAE where two views see (m) | "
                  "completeness there (%) |", "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
        for p in comp["pairs"]:
            if p["b"] != "truth":
                continue
            raw, seen = p["raw"], comp.get("seen_by_two", {}).get(p["a"], {})
            lines.append(f"| {p['a']} | {_f(raw['mae'], 3)} | {_f(raw['rmse'], 3)} | {_f(raw['median'], 3)} | "
                         f"{_f(raw['nmad'], 3)} | {_f(raw['bias'], 3)} | {_f(raw[le], 1)} | "
                         f"{_f(raw['completeness'], 1)} | {_f(seen.get('mae'), 3)} | "
                         f"{_f(seen.get('completeness'), 1)} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data" / "pleiades_s2p")
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "out" / "peers")
    parser.add_argument("--datasets", nargs="+", default=["pair", "triplet", "synth"],
                        choices=["pair", "triplet", *SYNTH_SETS])
    parser.add_argument("--tools", nargs="+", default=list(TOOLS), choices=TOOLS)
    parser.add_argument("--rerun", nargs="*", default=[], choices=TOOLS, help="run these again even if done")
    parser.add_argument("--timeout", type=float, default=1800.0, help="seconds per tool run")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    results: dict[str, Any] = {"machine": machine(), "command": " ".join(sys.argv), "datasets": {}}
    sections = []
    for name in args.datasets:
        t0 = time.perf_counter()
        ds = synth_dataset(out, name) if name in SYNTH_SETS else pleiades_dataset(args.data, name)
        runs = {tool: run_tool(tool, ds, out, tool in args.rerun, args.timeout) for tool in args.tools}
        comp = compare_dataset(ds, runs, out)
        results["datasets"][name] = {"runs": runs, "comparison": comp, "images": [str(p) for p in ds.images],
                                     "roi": ds.roi, "epsg": ds.epsg, "resolution": ds.resolution,
                                     "height_range": ds.height_range}
        sections.append(dataset_tables(ds, runs, comp))
        log.info("%s done in %.0f s", name, time.perf_counter() - t0)
    report = [f"Machine: {results['machine']}", "", *sections]
    (out / "report.md").write_text("\n".join(report))
    (out / "results.json").write_text(json.dumps(results, indent=2, default=str))
    print("\n".join(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
