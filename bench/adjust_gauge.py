"""How the bundle adjustment's gauge moves heights: tie points against a reference DSM.

    .venv/bin/python bench/adjust_gauge.py --scene SCENE --reference-dsm DSM.tif [--model translation]

SCENE is a cropped scene folder (`satpipe crop`); DSM.tif a DSM of the same ground made
by another program (e.g. S2P's). The tie points are found once (as `satpipe adjust` does,
the most nadir view anchoring the refinement), then triangulated

- with the RPCs as given (no correction), by all views together and by each pair alone;
- after the bundle adjustment with each gauge: each view held fixed in turn, and the
  mean gauge (no view fixed).

For each case it prints the median of (tie-point height - DSM height) at the tie points,
and every view's correction split into its component along the direction a ground point's
image moves in that view when the point slides down the fixed view's line of sight (the
height-coupled, "epipolar" direction, px per metre given) and across it. No network is
involved: the figures separate what the cameras and the gauge do to heights from what
matching does. Prints markdown tables.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


@dataclass
class DsmSampler:
    """Heights of a DSM GeoTIFF at lon/lat points (bilinear, NaN outside or on nodata)."""

    path: Path

    def __call__(self, lon: np.ndarray, lat: np.ndarray) -> np.ndarray:
        import rasterio
        from rasterio.warp import transform
        from scipy.ndimage import map_coordinates

        with rasterio.open(self.path) as ds:
            z = ds.read(1, masked=True).astype(np.float64).filled(np.nan)
            x, y = transform("EPSG:4326", ds.crs, list(lon), list(lat))
            col, row = ~ds.transform * (np.asarray(x), np.asarray(y))
        # pixel-corner transform -> pixel-centre indices
        return map_coordinates(z, [np.asarray(row) - 0.5, np.asarray(col) - 0.5], order=1, mode="constant",
                               cval=np.nan)


def epipolar_direction(rpcs, fixed: int, view: int, lon: float, lat: float, alt: float) -> np.ndarray:
    """(dcol, drow) per metre in `view` of a point sliding down the fixed view's line of sight."""
    c0, r0 = rpcs[fixed].projection(np.array([lon]), np.array([lat]), np.array([alt]))
    moved = []
    for h in (alt - 1.0, alt + 1.0):
        lo, la = rpcs[fixed].localization(c0, r0, np.array([h]))
        c, r = rpcs[view].projection(lo, la, np.array([h]))
        moved.append(np.array([c[0], r[0]]))
    return (moved[1] - moved[0]) / 2.0


def offsets(points: np.ndarray, sample: DsmSampler) -> tuple[float, float, int]:
    """(median, NMAD) of tie-point height minus DSM height, and the points compared."""
    d = points[:, 2] - sample(points[:, 0], points[:, 1])
    d = d[np.isfinite(d)]
    med = float(np.median(d))
    return med, float(1.4826 * np.median(np.abs(d - med))), int(d.size)


def print_run_offsets(runs: list[Path], obs, points: np.ndarray, fixed_id: str, ids: list[str],
                      sample: DsmSampler) -> None:
    """Heights of runs against the tie points adjusted as the runs were: the matching's own offset.

    The tie points' heights come from the adjusted cameras alone, so (run height - tie height)
    at the tie points is what inference and fusion add, per view height map and for the DSM.
    """
    tie_vs_reference = offsets(points, sample)[0]
    print(f"Runs against the tie points adjusted with {fixed_id} fixed (tie - reference DSM "
          f"{tie_vs_reference:+.3f} m):\n")
    print("| run | heights of | median (run - tie) (m) | NMAD (m) | points |")
    print("| --- | --- | ---: | ---: | ---: |")
    for run in runs:
        rows = [("DSM", DsmSampler(run / "fuse-dsm" / "dsm.tif")(points[:, 0], points[:, 1]) - points[:, 2])]
        for v, vid in enumerate(ids):
            path = run / "infer" / "heights" / f"{vid}.tif"
            if not path.exists():
                continue
            rows.append((f"height map {vid}", view_heights(path, obs, v) - points[obs.track[obs.view == v], 2]))
        for name, d in rows:
            d = d[np.isfinite(d)]
            med = float(np.median(d))
            print(f"| {run.name} | {name} | {med:+.3f} | {1.4826 * float(np.median(np.abs(d - med))):.3f} | {d.size} |")
    print()


def view_heights(path: Path, obs, view: int) -> np.ndarray:
    """A per-view height map (the view's pixels, RPC convention) at that view's tie observations."""
    import rasterio
    from scipy.ndimage import map_coordinates

    with rasterio.open(path) as ds:
        z = ds.read(1).astype(np.float64)
    sel = obs.view == view
    return map_coordinates(z, [obs.row[sel], obs.col[sel]], order=1, mode="constant", cval=np.nan)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scene", required=True, help="cropped scene folder")
    parser.add_argument("--reference-dsm", required=True, help="a DSM of the same ground (GeoTIFF)")
    parser.add_argument("--model", default="translation", choices=["translation", "affine"])
    parser.add_argument("--run", action="append", default=[], metavar="RUN",
                        help="a `satpipe run` folder of this scene (adjusted with the most nadir view fixed): its "
                             "DSM and per-view height maps are compared with the adjusted tie points")
    args = parser.parse_args()

    from satpipe.adjustment.bundle import Observations, adjust_bundle, initial_points, triangulate
    from satpipe.adjustment.corrections import ImageCorrection
    from satpipe.io.scene import load_scene
    from satpipe.pipelines.adjust import AdjustConfig, _check_coverage, choose_reference, find_tie_points

    scene = load_scene(args.scene)
    sample = DsmSampler(Path(args.reference_dsm))
    config = AdjustConfig(model=args.model)
    ids = scene.view_ids
    rpcs = [v.rpc_model() for v in scene.views]
    sizes = [(v.width, v.height) for v in scene.views]
    alt = 0.5 * sum(scene.height_range)
    anchor = ids.index(choose_reference(scene, config))
    ties = find_tie_points(scene, rpcs, anchor, config)
    obs, _ = _check_coverage(scene, ties.obs, anchor, config)
    n_tracks = int(obs.track.max()) + 1
    zero = [ImageCorrection(centre=((w - 1) / 2.0, (h - 1) / 2.0)) for w, h in sizes]
    raw, _ = triangulate(rpcs, zero, obs, initial_points(rpcs, obs, n_tracks, alt))
    lon0, lat0, alt0 = (float(np.median(raw[:, k])) for k in range(3))

    print(f"## Tie-point heights against {Path(args.reference_dsm).name} ({scene.root.name if scene.root else ''}, "
          f"{n_tracks} tracks, {obs.track.size} observations, {args.model} corrections)\n")
    print("| triangulated with | median (tie - DSM) (m) | NMAD (m) | points | change vs raw RPCs (m) |")
    print("| --- | ---: | ---: | ---: | ---: |")
    med_raw, nmad, n = offsets(raw, sample)
    print(f"| raw RPCs, all views | {med_raw:+.3f} | {nmad:.3f} | {n} | 0 |")
    for a in range(len(ids)):
        for b in range(a + 1, len(ids)):
            keep = np.isin(obs.view, [a, b])
            pair = obs.subset(keep)
            seen = np.bincount(pair.track, minlength=n_tracks) >= 2
            pair = pair.subset(seen[pair.track])
            used, local = np.unique(pair.track, return_inverse=True)
            pair = Observations(local, pair.view, pair.col, pair.row)
            pts, _ = triangulate(rpcs, zero, pair, raw[used])
            m, s, k = offsets(pts, sample)
            print(f"| raw RPCs, pair {ids[a]}-{ids[b]} | {m:+.3f} | {s:.3f} | {k} | "
                  f"{float(np.median(pts[:, 2] - raw[used, 2])):+.3f} |")
    gauges = [(f"adjusted, {ids[f]} fixed", {f}) for f in range(len(ids))] + [("adjusted, mean gauge", set())]
    corrections = {}
    for name, fixed in gauges:
        result = adjust_bundle(rpcs, sizes, obs, fixed=fixed, alt=alt, model=args.model, config=config.bundle)
        m, s, k = offsets(result.points, sample)
        print(f"| {name} | {m:+.3f} | {s:.3f} | {k} | {float(np.median(result.points[:, 2] - raw[:, 2])):+.3f} |")
        corrections[name] = (fixed, result.corrections, result.points)
    print()
    if args.run:
        fixed, _, points = corrections[f"adjusted, {ids[anchor]} fixed"]
        print_run_offsets([Path(r) for r in args.run], obs, points, ids[anchor], ids, sample)
    print("Corrections at the image centre (px): along the height-coupled direction of the fixed view "
          f"(the most nadir, {ids[anchor]}, for the mean gauge), and across it.\n")
    print("| gauge | view | dcol | drow | along (px) | across (px) | px per m along |")
    print("| --- | --- | ---: | ---: | ---: | ---: | ---: |")
    for name, (fixed, corr, _) in corrections.items():
        ref = next(iter(fixed)) if fixed else anchor
        for v in range(len(ids)):
            t = np.asarray(corr[v].translation)
            if v == ref:
                print(f"| {name} | {ids[v]} | {t[0]:+.3f} | {t[1]:+.3f} | - | - | - |")
                continue
            e = epipolar_direction(rpcs, ref, v, lon0, lat0, alt0)
            unit = e / np.linalg.norm(e)
            along = float(t @ unit)
            across = float(t @ np.array([-unit[1], unit[0]]))
            print(f"| {name} | {ids[v]} | {t[0]:+.3f} | {t[1]:+.3f} | {along:+.3f} | {across:+.3f} | "
                  f"{np.linalg.norm(e):.3f} |")
    print()


if __name__ == "__main__":
    main()
