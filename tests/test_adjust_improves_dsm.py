"""The adjusted scene gives a better DSM than the unadjusted one (issue 7, acceptance).

A synthetic terrain scene is rendered with pointing errors of a few pixels injected into the
RPCs it writes (`satpipe synth --pointing-error`). `satpipe run` then makes a DSM twice with
the shipped weights: once with `skip = ["adjust"]`, once through the adjustment, and
evaluates both against the scene's truth DSM.

Both DSMs are compared after registration (`evaluate.align`: a horizontal shift and a
height offset). Tie points fix the views only relative to each other: the adjusted scene
keeps the reference view's own pointing error, and a constant along-track offset between
the fore and aft views cannot be told from a constant height offset. What an adjustment
can improve, and what the test measures, is therefore the DSM's shape once that rigid
offset is removed. The unaligned figures are given in the messages for information.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from satpipe.io.scene import load_scene
from satpipe.mvs.weights_file import default_weights_path
from satpipe.pipelines.run import load_run_config, run_pipeline

SIZE = 192  # pixels, each of 3 views: one inference tile per view
POINTING_ERROR_PX = 3.0  # std of each view's injected translation


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    from satpipe.pipelines.synth import run_synth
    from satpipe.synth.scene import SceneConfig

    folder = tmp_path_factory.mktemp("adjust_dsm") / "scene"
    run_synth(None, folder, SceneConfig(preset="hills", seed=1, size=SIZE, views=3,
                                        pointing_error_px=POINTING_ERROR_PX))
    return folder


def _metrics(scene_folder, out, skip: list[str]) -> dict:
    """The evaluate row of one `satpipe run` of the scene (aligned figures, raw under 'unaligned')."""
    run = load_run_config(None, {"scene": str(scene_folder), "truth": str(scene_folder / "gt" / "dsm.tif"),
                                 "out": str(out), "skip": skip})
    run.infer = {"tile": SIZE, "device": "cpu", "threads": 1}
    run.evaluate = {"align": True}
    result = run_pipeline(run)
    assert [s.stage for s in result.stages][0] == ("select-views" if "adjust" in skip else "adjust")
    return result.metrics["rows"][0]


def _describe(row: dict) -> str:
    raw = row["unaligned"]
    return (f"MAE {row['mae']:.2f} m, RMSE {row['rmse']:.2f} m, <=1 m {row['le_1.0']:.1f} %, "
            f"completeness {row['completeness']:.1f} % (unaligned: MAE {raw['mae']:.2f} m, "
            f"bias {raw['bias']:.2f} m)")


@pytest.mark.slow
def test_the_adjusted_scene_gives_a_dsm_closer_to_the_truth(scene, tmp_path):
    if not default_weights_path().exists():
        pytest.skip("the shipped weights (satpipe/weights/ts_satmvsnet.pt) are not there")
    errors = [np.asarray(v.extra["pointing_error"]["translation_px"]) for v in load_scene(scene).views]
    relative = max(float(np.hypot(*(a - b))) for a, b in itertools.combinations(errors, 2))
    assert relative > 2.0, f"the injected errors must really damage stereo: largest relative move {relative:.2f} px"

    plain = _metrics(scene, tmp_path / "unadjusted", ["adjust"])
    adjusted = _metrics(scene, tmp_path / "adjusted", [])
    message = (f"injected relative translations up to {relative:.1f} px; "
               f"unadjusted: {_describe(plain)}; adjusted: {_describe(adjusted)}")
    assert adjusted["mae"] < 0.6 * plain["mae"], message
    assert adjusted["rmse"] < plain["rmse"], message
    assert adjusted["le_1.0"] > plain["le_1.0"] + 20.0, message
    assert adjusted["completeness"] > plain["completeness"] - 2.0, message
