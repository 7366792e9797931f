"""Executors return results in order, whatever the scheduler, and report each task as it ends."""

import os

import pytest

from satpipe.errors import ConfigError
from satpipe.pipelines.executor import check_scheduler, make_executor, scheduler_kind, shared_executor


def _square(x):
    return x * x


def test_serial_map_in_order_with_completion_callbacks():
    done = []
    with make_executor("serial") as ex:
        assert ex.map(_square, range(5), on_done=lambda i, r: done.append((i, r))) == [0, 1, 4, 9, 16]
    assert done == [(0, 0), (1, 1), (2, 4), (3, 9), (4, 16)]


@pytest.mark.parametrize("spec", ["nonsense", "local:x", "local:0", "http://host:8786"])
def test_bad_specs(spec):
    with pytest.raises(ConfigError):
        make_executor(spec)
    with pytest.raises(ConfigError):
        check_scheduler(spec)


def test_shared_executor_is_lent_not_closed():
    with shared_executor("serial") as shared:
        with make_executor("serial") as lent:
            assert lent.map(_square, [3]) == [9]
        assert lent._inner is shared  # the stage borrowed the run's executor
    assert not hasattr(make_executor("serial"), "_inner")  # outside the block: a new one


@pytest.mark.slow
def test_local_cluster_matches_serial():
    done = []
    with shared_executor("local:2") as ex:
        assert ex.distributed and ex.name == "local:2"
        assert make_executor("local:2").map(_square, range(7), on_done=lambda i, r: done.append((i, r))) == \
            [x * x for x in range(7)]
    assert sorted(done) == [(x, x * x) for x in range(7)]


def _malloc_trim_threshold(_):
    return os.environ.get("MALLOC_TRIM_THRESHOLD_")


@pytest.mark.slow
def test_local_workers_keep_the_adaptive_malloc_threshold():
    """Dask's nanny sets MALLOC_TRIM_THRESHOLD_ by default; our workers must not have it (slow torch)."""
    with make_executor("local:1") as ex:
        assert ex.map(_malloc_trim_threshold, [0]) == [None]


def _tile_memory(_):
    from satpipe.mvs.memory import available_bytes, dask_worker_headroom

    return dask_worker_headroom(), available_bytes()


@pytest.mark.slow
def test_tile_memory_on_a_worker_is_capped_by_its_limit():
    """Workers share the machine: a tile plans within its worker's memory limit, not the machine's."""
    from dask.distributed import Client, LocalCluster

    from satpipe.mvs.memory import dask_worker_headroom

    assert dask_worker_headroom() is None  # not on a worker
    limit = 600 * 2**20
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, memory_limit=limit,
                      dashboard_address=None) as cluster, Client(cluster) as client:
        headroom, available = client.submit(_tile_memory, 0, pure=False).result()
    assert 0 < headroom < 0.95 * limit
    assert available == pytest.approx(headroom, rel=0.2) and available < limit


def test_scheduler_kind_names_what_a_spec_means():
    assert scheduler_kind(None) == ("serial", None)
    assert scheduler_kind("serial") == ("serial", None)
    assert scheduler_kind("local") == ("local", None)
    assert scheduler_kind("local:3") == ("local", 3)
    assert scheduler_kind("tcp://10.0.0.1:8786") == ("address", "tcp://10.0.0.1:8786")
