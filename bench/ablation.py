"""Ablation of TS-SatMVSNet (the paper's Table 3) on held-out synthetic scenes, and a real check.

Usage:
  .venv/bin/python bench/ablation.py --weights baseline=RUN/weights.pt sipm=... hcm=... full=... \
      [--scenes N] [--size PX] [--workdir DIR] [--sipm-sides] [--pleiades]

Test scenes are rendered by `satpipe synth` with seeds and conditions no training run
uses (seeds 9000 + i, every terrain preset, a steeper 24-degree fore/aft pitch, a low
sun); they are cached in the work folder. Each variant infers the nadir view of every test
scene with its two sources; heights are compared with the scene's exact ground truth
(gt/heights) over pixels where both exist: MAE, RMSE, the shares within 2.5 m and 7.5 m and the median,
pooled over all scenes (and MAE per preset), then split into the pixels whose true ground
point every source sees and the others (occluded in a source, or outside it), because the
few hidden pixels carry most of the MAE.

--sipm-sides: for the sipm and full variants, where SIPM puts its planes against where the
truth lies (a probe around the model's refined_hypotheses; see sipm_sides).

--pleiades: the first real check, on the shared Pleiades triplet (reference img_02, sources
img_01 and img_03, heights 50-330 m): the reference view's heights are localized, projected
to s2p's expected DSM grid (UTM 31N, 0.5 m) and compared with it: median |delta|, the share
within 1 m, and the share of DSM cells the heights reach. s2p's DSM is another program's
output, so these are agreement figures, not errors.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from satpipe.synth.terrain import PRESETS  # noqa: E402

SWITCHES = {"baseline": (False, False, False), "sipm": (True, False, False), "hcm": (False, True, False),
            "full": (True, True, True)}
LABELS = {"baseline": "baseline (SatMVS UCS-Net, RPC warping)", "sipm": "+SIPM", "hcm": "+HCM",
          "full": "full (SIPM + HCM + slope loss)"}


def test_scenes(work: Path, n: int, size: int) -> list[Path]:
    """Held-out synthetic scenes, rendered once into the work folder."""
    from satpipe.pipelines.synth import run_synth
    from satpipe.synth.scene import SceneConfig

    out = []
    for i in range(n):
        preset = PRESETS[i % len(PRESETS)]
        folder = work / "test_scenes" / f"{preset}_{9000 + i}"
        if not (folder / "scene.json").exists():
            cfg = SceneConfig(preset=preset, seed=9000 + i, size=size, gsd=2.1 + 0.1 * (i % 5), pitch_deg=24.0,
                              sun_elevation_deg=25.0 + 3 * (i % 4))
            run_synth(None, folder, cfg, overwrite=True)
        out.append(folder)
    return out


def metrics(errors: np.ndarray) -> dict[str, float]:
    return {"mae": float(errors.mean()), "rmse": float(np.sqrt((errors ** 2).mean())),
            "median": float(np.median(errors)),
            "lt_2_5m": float((errors < 2.5).mean() * 100), "lt_7_5m": float((errors < 7.5).mean() * 100),
            "pixels": int(errors.size)}


def seen_by_every_source(scene, ref, gsd: float) -> np.ndarray:
    """(H, W) bool: reference pixels whose true ground point every source view sees.

    The point at the reference's true height is projected into each source; the source sees
    it when the source's own true height there (bilinear) is within 2 GSD of it: a nearer
    surface in front of it (a gorge wall, a building) has another height, and a point
    outside the source image is not seen either.
    """
    from scipy.ndimage import map_coordinates

    from satpipe.io.raster import read_nodata_masked

    h_ref = read_nodata_masked(scene.product_path("gt_heights", ref.id)).astype(np.float64)
    rows, cols = np.mgrid[0:h_ref.shape[0], 0:h_ref.shape[1]].astype(np.float64)
    ok = np.isfinite(h_ref)
    seen = ok.copy()
    lon, lat = ref.rpc_model().localization(cols[ok], rows[ok], h_ref[ok])
    for src in scene.views:
        if src.id == ref.id:
            continue
        h_src = read_nodata_masked(scene.product_path("gt_heights", src.id)).astype(np.float64)
        c, r = src.rpc_model().projection(lon, lat, h_ref[ok])
        inside = (c >= 0) & (r >= 0) & (c <= h_src.shape[1] - 1) & (r <= h_src.shape[0] - 1)
        there = map_coordinates(np.nan_to_num(h_src, nan=-1e9), [r, c], order=1, mode="nearest")
        seen[ok] &= inside & (np.abs(there - h_ref[ok]) <= 2 * gsd)
    return seen


def nadir_reference(folder: Path, work: Path):
    """(scene, its most nadir view, pairs file: that view with every other as source)."""
    from satpipe.io.pairs import Pair, Source, save_pairs
    from satpipe.io.scene import load_scene

    scene = load_scene(folder)
    ref = min(scene.views, key=lambda v: v.satellite_zenith or 0.0)
    pairs = save_pairs([Pair(ref.id, [Source(v.id) for v in scene.views if v.id != ref.id])],
                       work / "pairs" / f"{folder.name}.json")
    return scene, ref, pairs


def evaluate_variant(weights: str, scenes: list[Path], work: Path, name: str, tile: int) -> dict:
    from satpipe.io.raster import read_nodata_masked
    from satpipe.pipelines.infer import InferConfig, run_infer

    pooled, per_preset, pooled_seen, pooled_hidden = [], {}, [], []
    t0 = time.time()
    for folder in scenes:
        scene, ref, pairs = nadir_reference(folder, work)
        out = work / "infer" / name / folder.name
        res = run_infer([folder], out, InferConfig(weights=weights, pairs=str(pairs), tile=tile, device="auto"),
                        overwrite=True)
        h = read_nodata_masked(res.product_path("heights", ref.id))
        gt = read_nodata_masked(scene.product_path("gt_heights", ref.id))
        ok = np.isfinite(h) & np.isfinite(gt)
        err = np.abs(h - gt)[ok].astype(np.float64)
        pooled.append(err)
        per_preset.setdefault(folder.name.split("_")[0], []).append(err)
        seen = seen_by_every_source(scene, ref, float(ref.gsd or scene.gsd))[ok]
        pooled_seen.append(err[seen])
        pooled_hidden.append(err[~seen])
    result = metrics(np.concatenate(pooled))
    result["per_preset_mae"] = {k: float(np.concatenate(v).mean()) for k, v in per_preset.items()}
    result["seen"] = metrics(np.concatenate(pooled_seen))
    result["hidden"] = metrics(np.concatenate(pooled_hidden))
    result["seconds"] = time.time() - t0
    return result


def sipm_sides(weights: str, scenes: list[Path], work: Path, name: str, tile: int) -> dict[int, dict[str, float]]:
    """Whether SIPM gives most of a stage's planes to the side of H where the truth lies.

    Runs inference with a probe around the model's `refined_hypotheses` that records each
    refined stage's centre H (the previous stage's heights, upsampled), half-range r and
    upper plane count; the truth (block means of gt/heights on the stage's grid) is then
    compared with them. Per stage (2, 3), pooled over the scenes: the share of pixels with
    a split of more than 3:1, the share of those whose truth lies on the plane-rich side
    (50 % would be a coin toss), and the share of all pixels whose truth lies inside H +- r.
    Only the main pass's calls are kept (the coarse pre-pass comes first).
    """
    import satpipe.mvs.model as model_module
    from satpipe.io.raster import read_nodata_masked
    from satpipe.mvs.hypotheses import stage_radius
    from satpipe.mvs.sipm import plane_split
    from satpipe.mvs.slope import slope_extrema
    from satpipe.pipelines.infer import InferConfig, run_infer

    calls = []
    original = model_module.refined_hypotheses

    def probe(center, sigma, lo, hi, gsd, planes, *, sipm, range_scale, floor_gsd):
        radius = stage_radius(sigma, lo, hi, gsd, range_scale, floor_gsd)
        n_up = plane_split(*slope_extrema(center), planes)
        calls.append((center[0, 0].numpy().copy(), radius[0, 0].numpy().copy(), n_up[0, 0].numpy() / planes))
        return original(center, sigma, lo, hi, gsd, planes, sipm=sipm, range_scale=range_scale, floor_gsd=floor_gsd)

    sums = {2: np.zeros(4), 3: np.zeros(4)}  # valid pixels, asymmetric, asymmetric and right, inside range
    model_module.refined_hypotheses = probe
    try:
        for folder in scenes:
            scene, ref, pairs = nadir_reference(folder, work)
            calls.clear()
            run_infer([folder], work / "sipm_sides" / name, InferConfig(weights=weights, pairs=str(pairs), tile=tile),
                      overwrite=True)
            gt = read_nodata_masked(scene.product_path("gt_heights", ref.id)).astype(np.float64)
            for stage, (center, radius, up_frac) in zip((2, 3), calls[-2:]):
                h, w = center.shape
                f = gt.shape[0] // h
                truth = gt[:h * f, :w * f].reshape(h, f, w, f).mean(axis=(1, 3))  # (h, w)
                ok = np.isfinite(truth)
                rich_up, rich_down = (up_frac > 0.75) & ok, (up_frac < 0.25) & ok
                right = (rich_up & (truth > center)) | (rich_down & (truth < center))
                sums[stage] += [ok.sum(), (rich_up | rich_down).sum(), right.sum(),
                                (ok & (np.abs(truth - center) <= radius)).sum()]
    finally:
        model_module.refined_hypotheses = original
    return {stage: {"asymmetric_pct": 100 * v[1] / v[0], "rich_side_right_pct": 100 * v[2] / max(v[1], 1),
                    "inside_range_pct": 100 * v[3] / v[0]} for stage, v in sums.items()}


def pleiades_check(weights: str, work: Path, tile: int, data_root: Path, reuse: bool = False) -> dict:
    """Heights of img_02 (with img_01, img_03) against s2p's expected triplet DSM.

    reuse: compare the heights of an earlier run in the work folder instead of inferring.
    """
    import rasterio
    from pyproj import Transformer

    from satpipe.geometry.footprint import footprint
    from satpipe.geometry.rpc import read_rpc
    from satpipe.io.pairs import Pair, Source, save_pairs
    from satpipe.io.raster import read_nodata_masked
    from satpipe.io.scene import Scene, View, save_scene
    from satpipe.pipelines.infer import InferConfig, run_infer

    data = data_root / "pleiades_s2p"
    if not data.is_dir():
        raise SystemExit(f"shared data not found at {data}")
    folder = work / "pleiades_triplet"
    views = []
    for i in (1, 2, 3):
        path = data / "input_triplet" / f"img_0{i}.tif"
        with rasterio.open(path) as ds:
            w, h = ds.width, ds.height
        views.append(View(id=f"img_0{i}", image=path, rpc=read_rpc(path).to_dict(), width=w, height=h, gsd=0.5))
    ref = views[1]
    ring = footprint(ref.rpc_model(), ref.width, ref.height, 180.0)
    aoi = {"type": "Polygon", "coordinates": [[list(p) for p in ring]]}
    folder.mkdir(parents=True, exist_ok=True)
    save_scene(Scene(views=views, aoi=aoi, height_range=(50.0, 330.0), gsd=0.5), folder)
    pairs = save_pairs([Pair("img_02", [Source("img_01"), Source("img_03")])], work / "pleiades_pairs.json")
    out = work / "infer" / "pleiades"
    t0 = time.time()
    if reuse and (out / "scene.json").exists():
        from satpipe.io.scene import load_scene

        res = load_scene(out)
        seconds = float(res.info["infer"]["views"]["img_02"]["seconds"])
    else:
        res = run_infer([folder], out, InferConfig(weights=weights, pairs=str(pairs), tile=tile, device="auto"),
                        overwrite=True)
        seconds = time.time() - t0
    heights = read_nodata_masked(res.product_path("heights", "img_02"))
    rows, cols = np.nonzero(np.isfinite(heights))
    hv = heights[rows, cols].astype(np.float64)
    lon, lat = ref.rpc_model().localization(cols.astype(float), rows.astype(float), hv)
    dsm_path = data / "expected_output" / "triplet" / "dsm.tif"
    with rasterio.open(dsm_path) as ds:
        dsm = ds.read(1).astype(np.float64)
        if ds.nodata is not None and np.isfinite(ds.nodata):
            dsm[dsm == ds.nodata] = np.nan
        x, y = Transformer.from_crs("EPSG:4326", ds.crs, always_xy=True).transform(lon, lat)
        r, c = rasterio.transform.rowcol(ds.transform, x, y)
    r, c = np.asarray(r), np.asarray(c)
    inside = (r >= 0) & (r < dsm.shape[0]) & (c >= 0) & (c < dsm.shape[1])
    ref_h = np.full(hv.shape, np.nan)
    ref_h[inside] = dsm[r[inside], c[inside]]
    ok = np.isfinite(ref_h)
    delta = hv[ok] - ref_h[ok]
    reached = np.zeros(dsm.shape, bool)
    reached[r[inside], c[inside]] = True
    cells = np.isfinite(dsm)
    return {"median_abs_delta_m": float(np.median(np.abs(delta))), "mean_delta_m": float(delta.mean()),
            "within_1m_pct": float((np.abs(delta) < 1.0).mean() * 100),
            "within_2_5m_pct": float((np.abs(delta) < 2.5).mean() * 100),
            "valid_heights_pct": float(np.isfinite(heights).mean() * 100),
            "dsm_cells_reached_pct": float((reached & cells).sum() / max(cells.sum(), 1) * 100),
            "seconds": seconds}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", nargs="+", default=[], metavar="NAME=PATH",
                    help="variants to compare: baseline, sipm, hcm, full")
    ap.add_argument("--scenes", type=int, default=12)
    ap.add_argument("--size", type=int, default=384)
    ap.add_argument("--tile", type=int, default=512)
    ap.add_argument("--workdir", default=None)
    ap.add_argument("--pleiades", action="store_true")
    ap.add_argument("--sipm-sides", action="store_true",
                    help="also check where SIPM puts its planes against the truth (sipm and full variants)")
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "data"), help="the shared data folder")
    ap.add_argument("--reuse", action="store_true", help="reuse the Pleiades heights of an earlier run")
    args = ap.parse_args()
    work = Path(args.workdir or tempfile.mkdtemp(prefix="bench_ablation_"))
    variants = dict(w.split("=", 1) for w in args.weights)
    unknown = set(variants) - set(SWITCHES)
    if unknown:
        raise SystemExit(f"unknown variant(s) {sorted(unknown)}: use {', '.join(SWITCHES)}")
    results = {}
    if variants:
        scenes = test_scenes(work, args.scenes, args.size)
        for name in SWITCHES:
            if name in variants:
                results[name] = evaluate_variant(variants[name], scenes, work, name, args.tile)
                print(f"{name}: {json.dumps(results[name])}", file=sys.stderr)
        print(f"{len(scenes)} held-out synthetic scenes of {args.size}x{args.size} px (seeds 9000-{9000 + len(scenes) - 1},"
              f" pitch 24 deg), nadir view as reference, errors against the exact truth\n")
        print("| method | SIPM | HCM | L_s | MAE (m) | RMSE (m) | <2.5 m (%) | <7.5 m (%) | median (m) |")
        print("|---|---|---|---|---|---|---|---|---|")
        for name, r in results.items():
            s = ["yes" if x else "-" for x in SWITCHES[name]]
            print(f"| {LABELS[name]} | {s[0]} | {s[1]} | {s[2]} | {r['mae']:.3f} | {r['rmse']:.3f} | "
                  f"{r['lt_2_5m']:.1f} | {r['lt_7_5m']:.1f} | {r['median']:.3f} |")
        print("\nThe same, split by whether every source sees the pixel's true ground point (2 GSD test "
              "on the sources' true heights); hidden: occluded in or outside a source:\n")
        print("| method | seen: MAE (m) | seen: RMSE (m) | seen: <2.5 m (%) | seen: median (m) | hidden: MAE (m) "
              "| hidden pixels (%) |")
        print("|---|---|---|---|---|---|---|")
        for name, r in results.items():
            a, b = r["seen"], r["hidden"]
            print(f"| {name} | {a['mae']:.3f} | {a['rmse']:.3f} | {a['lt_2_5m']:.1f} | {a['median']:.3f} | "
                  f"{b['mae']:.3f} | {100 * b['pixels'] / (a['pixels'] + b['pixels']):.1f} |")
        print("\nMAE (m) per terrain preset:\n")
        print("| method | " + " | ".join(PRESETS) + " |")
        print("|---|" + "---|" * len(PRESETS))
        for name, r in results.items():
            print(f"| {name} | " + " | ".join(f"{r['per_preset_mae'].get(p, float('nan')):.2f}" for p in PRESETS) + " |")
    if args.sipm_sides:
        scenes = test_scenes(work, args.scenes, args.size)
        print("\nSIPM's split against the truth (stage centre H from the previous stage; rich side: the side "
              "of H with more than 3/4 of the planes):\n")
        print("| method | stage | pixels split > 3:1 (%) | truth on the rich side (%) | truth inside H +- r (%) |")
        print("|---|---|---|---|---|")
        for name in ("sipm", "full"):
            if name in variants:
                for stage, r in sipm_sides(variants[name], scenes, work, name, args.tile).items():
                    print(f"| {name} | {stage} | {r['asymmetric_pct']:.1f} | {r['rich_side_right_pct']:.1f} | "
                          f"{r['inside_range_pct']:.1f} |")
    if args.pleiades:
        weights = variants.get("full")  # None: the shipped weights
        r = pleiades_check(weights, work, args.tile, Path(args.data), args.reuse)
        print("\nPleiades triplet (reference img_02), heights against s2p's expected DSM:\n")
        print("| median abs delta (m) | mean delta (m) | within 1 m (%) | within 2.5 m (%) | valid heights (%) "
              "| DSM cells reached (%) | time (s) |")
        print("|---|---|---|---|---|---|---|")
        print(f"| {r['median_abs_delta_m']:.2f} | {r['mean_delta_m']:.2f} | {r['within_1m_pct']:.1f} | "
              f"{r['within_2_5m_pct']:.1f} | {r['valid_heights_pct']:.1f} | {r['dsm_cells_reached_pct']:.1f} | "
              f"{r['seconds']:.0f} |")


if __name__ == "__main__":
    main()
