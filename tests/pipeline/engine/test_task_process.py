"""The per-process settings tasks run under: BLAS threads, collector thresholds, frozen objects, restored after."""

import gc

from threadpoolctl import threadpool_info
from totalcapture.pipeline.engine.scheduling import GC_THRESHOLD, _local_worker_config, task_process


def test_task_process_sets_and_restores_the_collector_and_blas():
    before = gc.get_threshold()
    frozen_before = gc.get_freeze_count()
    keep = [[i] for i in range(1000)]  # alive at entry: frozen out of the collector's scans
    with task_process():
        assert gc.get_threshold() == GC_THRESHOLD
        assert gc.get_freeze_count() >= frozen_before + len(keep)
        assert all(p["num_threads"] == 1 for p in threadpool_info() if p["user_api"] == "blas")
        cycle = []
        cycle.append(cycle)  # a reference cycle made inside is still collected
        del cycle
        assert gc.collect() >= 1
    assert gc.get_threshold() == before
    assert gc.get_freeze_count() == 0


def test_local_cluster_workers_run_without_the_profiler_unless_asked(monkeypatch):
    monkeypatch.delenv("DASK_DISTRIBUTED__WORKER__PROFILE__ENABLED", raising=False)
    assert _local_worker_config()["distributed.worker.profile.enabled"] is False
    monkeypatch.setenv("DASK_DISTRIBUTED__WORKER__PROFILE__ENABLED", "True")
    assert "distributed.worker.profile.enabled" not in _local_worker_config()
