"""Interruption: SIGINT and SIGKILL at random moments of `satpipe run`, then a rerun.

The run goes through select-views, infer (tiny random weights) and fuse-dsm on a 64 px
three-view scene, in a subprocess. After the signal, every stage that claims to be complete
(.stage.json) holds whole files, and a summary.json appears only once every stage and the
DSM are done; the rerun then completes and its DSM is byte-identical to an uninterrupted run's.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from .conftest import assert_files_whole

pytestmark = pytest.mark.slow

STAGES = ("select-views", "infer", "fuse-dsm")
#: one torch / BLAS thread: the same arithmetic in every run, and light on a shared machine;
#: a crash (SIGABRT, SIGSEGV) prints the Python stack into the failure's stderr
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "PYTHONFAULTHANDLER": "1"}


def _command(config: Path, out: Path) -> list[str]:
    return [sys.executable, "-m", "satpipe.cli", "-q", "run", str(config), "--out", str(out)]


@pytest.fixture(scope="module")
def run_config(tmp_path_factory, good_scene, tiny_weights) -> Path:
    config = tmp_path_factory.mktemp("interrupt") / "run.toml"
    config.write_text(f'scene = "{good_scene}"\nskip = ["adjust"]\n'
                      f'[infer]\nweights = "{tiny_weights}"\ntile = 64\noverlap = 16\ndevice = "cpu"\nthreads = 1\n')
    return config


@pytest.fixture(scope="module")
def baseline(run_config) -> tuple[bytes, float]:
    """The DSM bytes of an uninterrupted run, and how long that run took."""
    out = run_config.parent / "baseline"
    start = time.perf_counter()
    done = subprocess.run(_command(run_config, out), env=ENV, capture_output=True, text=True, timeout=300)
    wall = time.perf_counter() - start
    assert done.returncode == 0, done.stderr
    return (out / "dsm.tif").read_bytes(), wall


def _interrupt(config: Path, out: Path, sig: int, delay: float) -> subprocess.CompletedProcess:
    # SIGINT at its default in the child, as from a terminal: a background job of a script
    # inherits it ignored, and the signal would then test nothing
    proc = subprocess.Popen(_command(config, out), env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    time.sleep(delay)
    proc.send_signal(sig)
    stdout, stderr = proc.communicate(timeout=120)
    return subprocess.CompletedProcess(proc.args, proc.returncode, stdout, stderr)


def _check_after_interruption(out: Path, dsm: bytes) -> None:
    """Stages that say they are complete hold whole files; a summary only with every stage and the DSM done."""
    for stage in STAGES:
        folder = out / stage
        if (folder / ".stage.json").exists():
            assert_files_whole(folder)
    if (out / "summary.json").exists():  # the signal came after the run's last write
        assert all((out / stage / ".stage.json").is_file() for stage in STAGES)
        assert (out / "dsm.tif").read_bytes() == dsm


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGKILL], ids=["SIGINT", "SIGKILL"])
def test_interrupted_run_resumes_to_the_same_dsm(run_config, baseline, tmp_path, sig, seed):
    dsm, wall = baseline
    delay = float(np.random.default_rng([seed, int(sig)]).uniform(0.5, max(0.6, 0.95 * wall)))
    out = tmp_path / "run"
    cut = _interrupt(run_config, out, sig, delay)
    finished = cut.returncode == 0  # the signal came after the run had ended
    if sig == signal.SIGINT and not finished:
        assert cut.returncode == 130, cut.stderr
        assert "Traceback" not in cut.stderr and cut.stderr.strip().splitlines()[-1] == "satpipe: interrupted"
    elif not finished:
        assert cut.returncode == -signal.SIGKILL
    _check_after_interruption(out, dsm)
    rerun = subprocess.run(_command(run_config, out), env=ENV, capture_output=True, text=True, timeout=300)
    assert rerun.returncode == 0, rerun.stderr
    assert (out / "dsm.tif").read_bytes() == dsm
    assert (out / "fuse-dsm" / "dsm.tif").read_bytes() == dsm
    for stage in STAGES:
        assert (out / stage / ".stage.json").is_file()
