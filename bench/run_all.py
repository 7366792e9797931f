"""Run satpipe's benchmarks one after the other and regenerate docs/benchmarks.md.

    .venv/bin/python bench/run_all.py [--only rpc,fuse] [--skip synth] [--dry-run]
                                      [--args NAME='ARGS'] [--lock /tmp/satpipe-heavy.lock]

Each benchmark has a `## <name>` section in docs/benchmarks.md. The commands run are the
ones that section records (its indented `.venv/bin/python bench/...` lines), or the defaults
below for a benchmark without a section; `--args NAME='ARGS'` replaces a benchmark's
commands by one with these arguments. Benchmarks run serially; while a lock file exists
(default /tmp/satpipe-heavy.lock) each benchmark holds an exclusive flock on it while its
commands run, as `flock FILE COMMAND` would, so that heavy jobs on a shared machine never
overlap (a lock already held by a parent process, e.g. `flock FILE bench/run_all.py`, is
used as it is).

A section that is re-run gets: its description (the text before its first command, kept),
the machine (CPU, cores, memory, OS, Python, torch, commit), and for each command the
command line and what it printed (its tables, figures and ratios). Text after the
`<!-- run_all: end -->` marker of a regenerated section is kept too; every other section of
the file is left as it is. A benchmark that fails keeps its old section. Each command's
stdout and stderr are also saved in bench/out/run_all/.
"""

from __future__ import annotations

import argparse
import datetime as dt
import fcntl
import glob
import importlib.metadata
import os
import platform
import re
import shlex
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "benchmarks.md"
LOCK = Path("/tmp/satpipe-heavy.lock")
BEGIN = "<!-- run_all: begin -->"
END = "<!-- run_all: end -->"
PYTHON = ".venv/bin/python"

#: an indented command line in a section: 4 spaces, then an interpreter and a script
COMMAND_LINE = re.compile(r"^    ((?:\.venv/bin/)?python3? \S+\.py\b.*)$")
HEADING = re.compile(r"^## (\S+)\s*$")


def _has_weights(root: Path, commands: list[str]) -> str | None:
    if (root / "satpipe" / "weights" / "ts_satmvsnet.pt").exists() or any("--weights" in c for c in commands):
        return None
    return "no shipped weights (satpipe/weights/ts_satmvsnet.pt); give --args pipeline='--weights FILE'"


def _needs_weights_args(root: Path, commands: list[str]) -> str | None:
    if any("--weights" in c for c in commands):
        return None
    return "needs trained variants: --args ablation='--weights baseline=PATH sipm=PATH hcm=PATH full=PATH'"


def _peers_installed(root: Path, commands: list[str]) -> str | None:
    envs = root / "bench" / "peers" / "envs"
    missing = [tool for tool in ("s2p", "cars") if not glob.glob(str(envs / tool / f".installed-{tool}-*"))]
    return None if not missing else f"{' and '.join(missing)} not installed (bash bench/peers/setup.sh)"


@dataclass(frozen=True)
class Benchmark:
    """A benchmark script, its default commands, and what it needs to run."""

    name: str
    script: str
    default_args: tuple[str, ...] = ("",)  #: one command per entry
    requires: Callable[[Path, list[str]], str | None] | None = None  #: returns why it cannot run, or None

    def default_commands(self) -> list[str]:
        return [f"{PYTHON} {self.script} {args}".rstrip() for args in self.default_args]


BENCHMARKS = [
    Benchmark("rpc", "bench/rpc.py", ("--points 1000000 --repeat 5",)),
    Benchmark("crop", "bench/crop.py", ("--size 20000 --crop 12000",)),
    Benchmark("synth", "bench/synth.py", ("--sizes 1024 --presets hills,mountains,urban --dataset 0",)),
    Benchmark("synth_preview", "bench/synth_preview.py", ("--size 128 --out /tmp/synth_small.png --timing-size 2048",)),
    Benchmark("infer", "bench/infer.py"),
    Benchmark("fuse", "bench/fuse.py", ("--points 4000000 --grid 2000 --size 768 --tile 256",)),
    Benchmark("adjust", "bench/adjust.py"),
    Benchmark("evaluate", "bench/evaluate.py", ("--sizes 1000,3000",)),
    Benchmark("pipeline", "bench/pipeline.py", requires=_has_weights),
    Benchmark("scaling", "bench/scaling.py", requires=_has_weights),
    Benchmark("ablation", "bench/ablation.py", ("",), requires=_needs_weights_args),
    Benchmark("peers", "bench/peers/run.py", requires=_peers_installed),
]


@dataclass
class Section:
    """One `## name` section of the benchmarks document (body without its heading line)."""

    name: str
    body: str


@dataclass
class Document:
    preamble: str
    sections: list[Section] = field(default_factory=list)

    def get(self, name: str) -> Section | None:
        return next((s for s in self.sections if s.name == name), None)

    def render(self) -> str:
        parts = [self.preamble.rstrip("\n") + "\n"] if self.preamble.strip() else []
        parts += [f"## {s.name}\n\n{s.body.strip(chr(10))}\n" for s in self.sections]
        return "\n".join(parts)


def parse_document(text: str) -> Document:
    """Split a benchmarks document at its `## name` headings."""
    doc = Document(preamble="")
    lines: list[str] = []
    current: str | None = None
    for line in text.splitlines():
        match = HEADING.match(line)
        if match:
            _close(doc, current, lines)
            current, lines = match.group(1), []
        else:
            lines.append(line)
    _close(doc, current, lines)
    return doc


def _close(doc: Document, name: str | None, lines: list[str]) -> None:
    body = "\n".join(lines)
    if name is None:
        doc.preamble = body
    else:
        doc.sections.append(Section(name, body))


def section_commands(body: str) -> list[str]:
    """The benchmark commands a section records, in order (generated part only, when there is one)."""
    if BEGIN in body:
        body = body.split(BEGIN, 1)[1].split(END, 1)[0]
    return [m.group(1).strip() for m in map(COMMAND_LINE.match, body.splitlines()) if m]


def section_frame(body: str) -> tuple[str, str]:
    """(description, notes): the text a regeneration keeps before and after the generated part."""
    if BEGIN in body:
        before, rest = body.split(BEGIN, 1)
        return before.strip("\n"), rest.split(END, 1)[1].strip("\n") if END in rest else ""
    lines = body.splitlines()
    first = next((i for i, line in enumerate(lines) if COMMAND_LINE.match(line)), len(lines))
    return "\n".join(lines[:first]).strip("\n"), ""


def machine_info() -> dict[str, str]:
    """The machine a run measured: CPU, cores, memory, OS, Python, torch and the code's commit."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    memory = "unknown"
    try:
        kib = next(int(line.split()[1]) for line in Path("/proc/meminfo").read_text().splitlines()
                   if line.startswith("MemTotal:"))
        memory = f"{kib / 2**20:.1f} GiB"
    except (OSError, StopIteration, ValueError):
        pass
    system = platform.platform(terse=True)
    try:
        pretty = [line for line in Path("/etc/os-release").read_text().splitlines() if line.startswith("PRETTY_NAME=")]
        if pretty:
            system = f"{pretty[0].split('=', 1)[1].strip(chr(34))} (Linux {platform.release()})"
    except OSError:
        pass
    versions = []
    for package in ("torch", "numpy", "rasterio"):
        try:
            versions.append(f"{package} {importlib.metadata.version(package)}")
        except importlib.metadata.PackageNotFoundError:
            versions.append(f"{package} not installed")
    usable = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return {"cpu": cpu, "cores": f"{os.cpu_count()} logical ({usable} usable)", "memory": memory, "os": system,
            "python": platform.python_version(), "packages": ", ".join(versions), "commit": _commit()}


def _commit() -> str:
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                              check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT,
                               capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head + (" (with uncommitted changes)" if dirty else "")


def _lock_held_by_ancestor(path: Path) -> bool:
    """True when an ancestor of this process holds a flock on `path` (e.g. `flock FILE run_all.py`)."""
    try:
        st = path.stat()
        locks = Path("/proc/locks").read_text().splitlines()
    except OSError:
        return False
    holders = set()
    for line in locks:
        fields = line.replace("->", "").split()
        if len(fields) >= 6 and fields[1] == "FLOCK":
            dev, inode = fields[5].rsplit(":", 1)
            major, minor = (int(x, 16) for x in dev.split(":"))
            if (int(inode), major, minor) == (st.st_ino, os.major(st.st_dev), os.minor(st.st_dev)):
                holders.add(int(fields[4]))
    pid = os.getppid()
    while pid > 1:
        if pid in holders:
            return True
        try:
            pid = int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, ValueError, IndexError):
            return False
    return False


class HeavyLock:
    """An exclusive flock on the heavy-jobs lock file while one benchmark's commands run."""

    def __init__(self, path: Path | None):
        self.path = path if path is not None and path.exists() and not _lock_held_by_ancestor(path) else None
        self._fd: int | None = None

    def __enter__(self) -> HeavyLock:
        if self.path is not None:
            self._fd = os.open(self.path, os.O_RDONLY)
            fcntl.flock(self._fd, fcntl.LOCK_EX)
        return self

    def __exit__(self, *exc) -> None:
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None


@dataclass
class CommandRun:
    command: str
    returncode: int
    seconds: float
    stdout: str


def run_command(command: str, root: Path, log_dir: Path, tag: str, timeout: float | None) -> CommandRun:
    """Run one benchmark command from the repository root; its stdout is the section's content."""
    argv = shlex.split(command)
    if argv[0] == PYTHON and not (root / PYTHON).exists():
        argv[0] = sys.executable
    log_dir.mkdir(parents=True, exist_ok=True)
    with open(log_dir / f"{tag}.stderr.log", "w") as err:
        t0 = time.perf_counter()
        try:
            done = subprocess.run(argv, cwd=root, stdout=subprocess.PIPE, stderr=err, text=True, timeout=timeout)
            returncode, stdout = done.returncode, done.stdout
        except subprocess.TimeoutExpired as exc:
            returncode = 124
            stdout = exc.stdout.decode() if isinstance(exc.stdout, bytes) else (exc.stdout or "")
        seconds = time.perf_counter() - t0
    (log_dir / f"{tag}.stdout.md").write_text(stdout)
    return CommandRun(command, returncode, seconds, stdout)


def as_markdown(stdout: str) -> str:
    """A command's output as section content: headings one level down, blank lines around tables."""
    out: list[str] = []
    for line in stdout.strip("\n").splitlines():
        if line.startswith("#"):
            line = "###" + line.lstrip("#") if line.lstrip("#").startswith(" ") else line
        is_table = line.startswith("|")
        if out and out[-1].strip() and is_table != out[-1].startswith("|"):
            out.append("")
        out.append(line.rstrip())
    return "\n".join(out)


def render_section(description: str, notes: str, machine: dict[str, str], runs: list[CommandRun],
                   when: str) -> str:
    """The body of a regenerated section."""
    lines = [description, ""] if description else []
    lines += [BEGIN, "", f"Regenerated by `bench/run_all.py` on {when}.", "",
              f"Machine: {machine['cpu']}, {machine['cores']} cores, {machine['memory']} memory; "
              f"{machine['os']}; Python {machine['python']}, {machine['packages']}; satpipe at commit "
              f"{machine['commit']}.", ""]
    for run in runs:
        lines += [f"    {run.command}", "", f"({run.seconds:.0f} s)", "", as_markdown(run.stdout), ""]
    lines.append(END)
    if notes:
        lines += ["", notes]
    return "\n".join(lines)


def update_document(path: Path, bodies: dict[str, str]) -> None:
    """Replace (or append) the named sections, re-reading the file just before writing it."""
    text = path.read_text(encoding="utf-8") if path.exists() else ""
    doc = parse_document(text)
    if not doc.preamble.strip():
        doc.preamble = ("# Benchmarks\n\nMeasured with the scripts in `bench/`; each section names its commands "
                        "and machine.\n`bench/run_all.py` reruns them and rewrites the sections it reruns "
                        "(see bench/README.md).\n")
    for name, body in bodies.items():
        section = doc.get(name)
        if section is None:
            doc.sections.append(Section(name, body))
        else:
            section.body = body
    tmp = path.with_name(f".{path.name}.{os.getpid()}.partial")
    tmp.write_text(doc.render(), encoding="utf-8")
    os.replace(tmp, path)


@dataclass
class Plan:
    benchmark: Benchmark
    commands: list[str]
    skip_reason: str | None


def plan_runs(benchmarks: list[Benchmark], doc: Document, root: Path, overrides: dict[str, str]) -> list[Plan]:
    """What would run: the commands of each benchmark, or why it is skipped."""
    plans = []
    for bench in benchmarks:
        if bench.name in overrides:
            commands = [f"{PYTHON} {bench.script} {overrides[bench.name]}".rstrip()]
        else:
            section = doc.get(bench.name)
            commands = (section_commands(section.body) if section else []) or bench.default_commands()
        reason = None
        if not (root / bench.script).exists():
            reason = f"{bench.script} does not exist"
        elif bench.requires is not None:
            reason = bench.requires(root, commands)
        plans.append(Plan(bench, commands, reason))
    return plans


def select(names: str | None, skip: str | None) -> list[Benchmark]:
    known = {b.name for b in BENCHMARKS}
    wanted = [n.strip() for n in names.split(",") if n.strip()] if names else [b.name for b in BENCHMARKS]
    unwanted = {n.strip() for n in skip.split(",") if n.strip()} if skip else set()
    unknown = sorted((set(wanted) | unwanted) - known)
    if unknown:
        raise SystemExit(f"unknown benchmark(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
    return [b for b in BENCHMARKS if b.name in wanted and b.name not in unwanted]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", help="comma-separated benchmarks to run (default: all)")
    parser.add_argument("--skip", help="comma-separated benchmarks to leave out")
    parser.add_argument("--dry-run", action="store_true", help="list what would run, run nothing")
    parser.add_argument("--args", action="append", default=[], metavar="NAME=ARGS",
                        help="run benchmark NAME once with these arguments instead of its recorded commands")
    parser.add_argument("--lock", type=Path, default=LOCK, help="flock this file around each benchmark when it exists")
    parser.add_argument("--no-lock", action="store_true", help="take no lock")
    parser.add_argument("--doc", type=Path, default=DOC, help="document to regenerate (default docs/benchmarks.md)")
    parser.add_argument("--timeout", type=float, default=None, help="seconds allowed per command")
    parser.add_argument("--logs", type=Path, default=ROOT / "bench" / "out" / "run_all")
    args = parser.parse_args(argv)

    overrides = {}
    for item in args.args:
        name, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"--args takes NAME=ARGS, got {item!r}")
        overrides[name.strip()] = value.strip()
    benchmarks = select(args.only, args.skip)
    unknown = sorted(set(overrides) - {b.name for b in benchmarks})
    if unknown:
        raise SystemExit(f"--args for benchmark(s) not selected: {', '.join(unknown)}")
    doc = parse_document(args.doc.read_text(encoding="utf-8")) if args.doc.exists() else Document("")
    plans = plan_runs(benchmarks, doc, ROOT, overrides)
    lock = None if args.no_lock else args.lock
    held = lock is not None and lock.exists() and _lock_held_by_ancestor(lock)
    if lock is not None and not lock.exists():
        lock_note = f"no lock ({lock} does not exist)"
    else:
        lock_note = "no lock" if lock is None else (f"{lock} (held by a parent process)" if held else f"flock {lock}")
    if args.dry_run:
        print(f"would update {args.doc}; each benchmark under {lock_note}")
        for plan in plans:
            state = f"skip: {plan.skip_reason}" if plan.skip_reason else "run"
            print(f"{plan.benchmark.name:<14} {state}")
            for command in plan.commands:
                print(f"    {command}")
        return 0

    machine = machine_info()
    failed, skipped = [], []
    for plan in plans:
        name = plan.benchmark.name
        if plan.skip_reason:
            print(f"{name}: skipped ({plan.skip_reason})", file=sys.stderr, flush=True)
            skipped.append(name)
            continue
        runs = []
        t_wait = time.perf_counter()
        with HeavyLock(lock):  # one benchmark's commands measured back to back; others may run between benchmarks
            print(f"{name}: lock taken after {time.perf_counter() - t_wait:.0f} s", file=sys.stderr, flush=True)
            for i, command in enumerate(plan.commands):
                print(f"{name}: {command}", file=sys.stderr, flush=True)
                run = run_command(command, ROOT, args.logs, f"{name}-{i + 1}", args.timeout)
                print(f"{name}: exit {run.returncode} after {run.seconds:.0f} s", file=sys.stderr, flush=True)
                runs.append(run)
                if run.returncode != 0:
                    break
        if any(r.returncode != 0 for r in runs):
            failed.append(name)
            print(f"{name}: failed, its section is kept as it was (log: {args.logs}/{name}-*.stderr.log)",
                  file=sys.stderr, flush=True)
            continue
        section = doc.get(name)
        description, notes = section_frame(section.body) if section else ("", "")
        when = dt.datetime.now().astimezone().strftime("%Y-%m-%d %H:%M %Z")
        update_document(args.doc, {name: render_section(description, notes, machine, runs, when)})
        doc = parse_document(args.doc.read_text(encoding="utf-8"))
        print(f"{name}: section updated in {args.doc}", file=sys.stderr, flush=True)
    print(f"done: {len(plans) - len(failed) - len(skipped)} run, {len(skipped)} skipped"
          + (f", failed: {', '.join(failed)}" if failed else ""), file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
