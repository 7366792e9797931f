"""The command line lists every command of the mission and exits cleanly."""

import signal
import subprocess
import sys

import pytest

COMMANDS = ["crop", "adjust", "select-views", "infer", "fuse-dsm", "evaluate", "run", "train",
            "synth", "demo", "rpc"]


def _satpipe(*args):
    return subprocess.run([sys.executable, "-m", "satpipe.cli", *args], capture_output=True, text=True)


def test_help_lists_every_command():
    out = _satpipe("--help")
    assert out.returncode == 0
    for name in COMMANDS:
        assert f"  {name} " in out.stdout, name


def test_version():
    out = _satpipe("--version")
    assert out.returncode == 0 and "satpipe" in out.stdout


def test_unknown_option_is_a_usage_error():
    out = _satpipe("--no-such-option")
    assert out.returncode == 2
    assert "Traceback" not in out.stderr


#: a process that runs the `satpipe` entry point with a Ctrl-C at a chosen late moment
_LATE_CTRL_C = """
import atexit, os, signal, sys, time
from satpipe import cli

# as started from a terminal (a background job of a script inherits SIGINT ignored)
signal.signal(signal.SIGINT, signal.default_int_handler)

def ctrl_c():
    os.kill(os.getpid(), signal.SIGINT)
    time.sleep(0.2)  # Python runs its handler at the next instruction

if sys.argv[1] == "wrapped":  # Python wraps an interrupt in some hooks (__set_name__ in an import)
    def wrapped_interrupt(**kwargs):
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt as exc:
            raise RuntimeError("Error calling __set_name__") from exc
    cli.cli.main = wrapped_interrupt
elif sys.argv[1] == "as-main-returns":
    real = cli.main
    def main_then_ctrl_c(argv=None):
        try:
            real(argv)
        finally:
            ctrl_c()
    cli.main = main_then_ctrl_c
elif sys.argv[1] == "as-the-handler-goes":  # after main, while SIGINT is being set to ignored
    real_signal = signal.signal
    def ctrl_c_then_signal(signum, handler):
        if handler is signal.SIG_IGN:
            ctrl_c()
        return real_signal(signum, handler)
    signal.signal = ctrl_c_then_signal
else:  # during the interpreter's shutdown
    atexit.register(ctrl_c)
sys.argv = ["satpipe", "--version"]
cli.console_main()
"""


def test_a_late_ctrl_c_never_kills_the_command_by_its_signal():
    shutdown = subprocess.run([sys.executable, "-c", _LATE_CTRL_C, "at-shutdown"], capture_output=True, text=True)
    assert shutdown.returncode == 0, shutdown.stderr  # the command had finished: its status stands
    assert "KeyboardInterrupt" not in shutdown.stderr and "satpipe" in shutdown.stdout
    late = subprocess.run([sys.executable, "-c", _LATE_CTRL_C, "as-main-returns"], capture_output=True, text=True)
    assert late.returncode == 130, late.stderr  # not -2, the signal's own death
    assert "Traceback" not in late.stderr and late.stderr.strip().splitlines()[-1] == "satpipe: interrupted"
    going = subprocess.run([sys.executable, "-c", _LATE_CTRL_C, "as-the-handler-goes"], capture_output=True,
                           text=True)
    assert going.returncode == 0, going.stderr  # finished: nothing left to interrupt
    assert "Traceback" not in going.stderr and "satpipe" in going.stdout
    wrapped = subprocess.run([sys.executable, "-c", _LATE_CTRL_C, "wrapped"], capture_output=True, text=True)
    assert wrapped.returncode == 130, wrapped.stderr
    assert "Traceback" not in wrapped.stderr and wrapped.stderr.strip() == "satpipe: interrupted"


_CTRL_C_IN_AN_IMPORT = r"""
import signal, sys, time
from satpipe import cli
signal.signal(signal.SIGINT, cli._interrupt_outside_imports)
sys.path.insert(0, sys.argv[1])
try:
    import sends_ctrl_c
except KeyboardInterrupt:
    print("inside the import")
    sys.exit(1)
try:
    time.sleep(5)
except KeyboardInterrupt:
    print("after the import", sends_ctrl_c.DONE)
    sys.exit(0)
sys.exit(2)
"""


def test_a_ctrl_c_during_an_import_is_raised_once_the_import_is_done(tmp_path):
    # an interrupt inside a C++ extension's module initialisation can abort the process
    (tmp_path / "sends_ctrl_c.py").write_text("import os, signal, time\nos.kill(os.getpid(), signal.SIGINT)\n"
                                              "time.sleep(0.3)\nDONE = True\n")
    done = subprocess.run([sys.executable, "-c", _CTRL_C_IN_AN_IMPORT, str(tmp_path)], capture_output=True, text=True,
                          timeout=60, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    assert done.returncode == 0, done.stdout + done.stderr
    assert done.stdout.strip() == "after the import True"


def test_gpu_out_of_memory_is_one_error_line(monkeypatch, capsys):
    import torch

    import satpipe.cli as cli_module

    def out_of_memory(**_):
        raise torch.OutOfMemoryError("CUDA out of memory. Tried to allocate 2.00 GiB")

    monkeypatch.setattr(cli_module.cli, "main", out_of_memory)
    with pytest.raises(SystemExit) as stop:
        cli_module.main(["infer"])
    assert stop.value.code == 1
    err = capsys.readouterr().err
    assert err.strip().splitlines() == ["satpipe: error: out of GPU memory (try a smaller --tile, or --device cpu)"]
