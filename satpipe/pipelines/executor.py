"""Where independent tasks (inference views, fusion tiles) run: serially, or on a Dask cluster.

`make_executor("serial" | "local" | "local:N" | "tcp://host:port")` gives an object whose
`map(fn, items, on_done=None)` returns results in the order of `items`, so assembling them
gives the same bytes whatever the scheduler; `on_done(index, result)` is called as each task
finishes (in completion order), for progress. `satpipe run` opens one cluster for the whole
run with `shared_executor(spec)`: while it is open, `make_executor(spec)` lends that cluster
to every stage instead of starting another.
"""

from __future__ import annotations

import contextlib
import logging
import os
from typing import Any, Callable, Iterable, Iterator

from satpipe.errors import ConfigError, ResourceError

log = logging.getLogger(__name__)

#: the dask config of the environment a nanny sets before it starts its worker process
WORKER_ENVIRON = "distributed.nanny.pre-spawn-environ"
#: executors opened by `shared_executor`, by scheduler spec
_SHARED: dict[str, "SerialExecutor"] = {}


class SerialExecutor:
    """Run tasks one after the other in this process."""

    name = "serial"
    distributed = False

    def map(self, fn: Callable, items: Iterable[Any],
            on_done: Callable[[int, Any], None] | None = None) -> list[Any]:
        results = []
        for i, item in enumerate(items):
            results.append(fn(item))
            if on_done is not None:
                on_done(i, results[-1])
        return results

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class DaskExecutor(SerialExecutor):
    """Run tasks on a dask.distributed cluster (a LocalCluster we start, or an address).

    Workers of a LocalCluster are processes with one thread each (torch and BLAS also get
    one thread per worker), so N workers use N cores. They start without the
    MALLOC_TRIM_THRESHOLD_ that Dask's nanny sets by default: setting it turns off glibc's
    adaptive mmap threshold, so every large tensor is a fresh mmap whose pages the kernel
    zeroes again, which made inference about 1.5-2 times slower on a worker than in this
    process (docs/scaling.md).
    """

    distributed = True

    def __init__(self, address: str | None = None, n_workers: int | None = None):
        try:
            from dask.distributed import Client, LocalCluster
        except ImportError as exc:  # pragma: no cover - distributed is a dependency
            raise ConfigError(f"dask.distributed is not available ({exc})") from None
        self._cluster = None
        try:
            if address is None:
                n = n_workers or max(1, len(os.sched_getaffinity(0)))
                single = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
                import dask

                with dask.config.set({f"{WORKER_ENVIRON}.MALLOC_TRIM_THRESHOLD_": None}):
                    self._cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                                 dashboard_address=None, env=single)
                self._client = Client(self._cluster)
                self.name = f"local:{n}"
            else:
                self._client = Client(address, timeout="10s")
                self.name = address
        except OSError as exc:
            if self._cluster is not None:
                self._cluster.close()
            raise ResourceError(f"cannot reach the Dask scheduler {address or 'local'} ({exc})") from None
        log.info("Dask executor %s: %d worker(s)", self.name, len(self._client.scheduler_info()["workers"]))

    def map(self, fn: Callable, items: Iterable[Any],
            on_done: Callable[[int, Any], None] | None = None) -> list[Any]:
        from dask.distributed import as_completed

        items = list(items)
        futures = self._client.map(fn, items, pure=False)
        if on_done is not None:
            index = {f.key: i for i, f in enumerate(futures)}
            for future in as_completed(futures):
                if future.status == "finished":
                    on_done(index[future.key], future.result())
        return self._client.gather(futures)

    def close(self) -> None:
        self._client.close()
        if self._cluster is not None:
            self._cluster.close()


class _Borrowed(SerialExecutor):
    """A shared executor lent to one stage: closing it leaves the cluster running."""

    def __init__(self, inner: SerialExecutor):
        self._inner = inner
        self.name = inner.name
        self.distributed = inner.distributed

    def map(self, fn, items, on_done=None):
        return self._inner.map(fn, items, on_done)


def scheduler_kind(spec: str | None) -> tuple[str, Any]:
    """What a scheduler spec names: ("serial", None), ("local", N or None for one per core) or
    ("address", URL); a malformed spec is a ConfigError."""
    spec = (spec or "serial").strip()
    if spec == "serial":
        return "serial", None
    if spec == "local" or spec.startswith("local:"):
        n = None
        if ":" in spec:
            try:
                n = int(spec.split(":", 1)[1])
            except ValueError:
                raise ConfigError(f"--scheduler {spec!r}: expected local:N with N a whole number") from None
            if n < 1:
                raise ConfigError(f"--scheduler {spec!r}: N must be at least 1")
        return "local", n
    if spec.startswith("tcp://") or spec.startswith("tls://"):
        return "address", spec
    raise ConfigError(f"--scheduler {spec!r}: expected serial, local[:N] or tcp://HOST:PORT")


def check_scheduler(spec: str | None) -> None:
    """Refuse a malformed scheduler spec (ConfigError) without starting anything."""
    scheduler_kind(spec)


def make_executor(spec: str | None = "serial") -> SerialExecutor:
    """Build an executor from a scheduler spec string (or borrow the one `shared_executor` opened)."""
    key = (spec or "serial").strip()
    if key in _SHARED:
        return _Borrowed(_SHARED[key])
    kind, arg = scheduler_kind(spec)
    if kind == "serial":
        return SerialExecutor()
    if kind == "local":
        return DaskExecutor(n_workers=arg)
    return DaskExecutor(address=arg)


@contextlib.contextmanager
def shared_executor(spec: str | None) -> Iterator[SerialExecutor]:
    """Open one executor for a block; `make_executor(spec)` inside it lends this one."""
    key = (spec or "serial").strip()
    if key in _SHARED:
        yield _Borrowed(_SHARED[key])
        return
    executor = make_executor(spec)
    _SHARED[key] = executor
    try:
        yield executor
    finally:
        del _SHARED[key]
        executor.close()
