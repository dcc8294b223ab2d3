"""Running a dask graph on the chosen scheduler, with a progress bar."""

from __future__ import annotations

import contextlib
import gc
import logging
import os
import sys
import warnings
from collections.abc import Iterator
from dataclasses import dataclass

from tqdm import tqdm

log = logging.getLogger(__name__)
LOCAL_SCHEDULERS = ("synchronous", "threads", "local")
GC_THRESHOLD = (10_000, 20, 20)
"""Collector thresholds while tasks run (Python's defaults: 700, 10, 10). Parsing OpenPose JSON allocates many
small objects, so the default collects the young generation every few hundred of them and the whole heap (the
plan, distributed's state) every few thousand collections: measured, 3-6 % of the stage functions' time in a dask
worker (`benchmarks/bench_scale.py`). Reference cycles are still collected, less often."""


@contextlib.contextmanager
def task_process() -> Iterator[None]:
    """One BLAS / OpenMP thread and `GC_THRESHOLD` for the duration, the objects alive at entry (imports, the
    graph, the plan) frozen out of the collector's scans; everything restored at exit. Not re-entrant across
    threads: enter it once around a computation, never from several threads at once."""
    from threadpoolctl import threadpool_limits

    old = gc.get_threshold()
    gc.set_threshold(*GC_THRESHOLD)
    gc.freeze()
    try:
        with threadpool_limits(limits=1):
            yield
    finally:
        gc.unfreeze()
        gc.set_threshold(*old)


def validate_scheduler(scheduler: str) -> None:
    if scheduler in LOCAL_SCHEDULERS or "://" in scheduler:
        return
    raise ValueError(
        f"--scheduler {scheduler!r}: expected one of {', '.join(LOCAL_SCHEDULERS)} or a cluster address tcp://HOST:PORT"
    )


WORKER_PROFILE_ENV = "DASK_DISTRIBUTED__WORKER__PROFILE__ENABLED"


def _local_worker_config() -> dict:
    """Settings of the workers of a LocalCluster this module starts: their environment (`WORKER_ENVIRON`), and
    distributed's statistical profiler off (a stack sample of every worker thread each 10 ms, for the dashboard's
    Profile page, costs about 3 % of the stage functions' time (`benchmarks/bench_scale.py`), so it is off unless `DASK_DISTRIBUTED__WORKER__PROFILE__ENABLED`
    is set in the environment)."""
    settings = {"distributed.nanny.pre-spawn-environ": dict(WORKER_ENVIRON)}
    if not os.environ.get(WORKER_PROFILE_ENV):
        settings["distributed.worker.profile.enabled"] = False
    return settings


WORKER_ENVIRON = {
    "MALLOC_TRIM_THRESHOLD_": 33554432,
    "MALLOC_MMAP_THRESHOLD_": 33554432,
    "OMP_NUM_THREADS": 1,
    "MKL_NUM_THREADS": 1,
    "OPENBLAS_NUM_THREADS": 1,
}
"""Environment of a LocalCluster's worker processes. distributed's default trims the heap at 64 KiB
(`MALLOC_TRIM_THRESHOLD_=65536`): the fits, which allocate and free large temporaries every iteration, then run
about 2x slower in a worker than in the synchronous scheduler (fit_keypoints 0.128 against 0.061 s/frame on the
demo); a 32 MiB threshold (and mmap threshold) gives the synchronous speed back."""


@contextlib.contextmanager
def distributed_client(scheduler: str, workers: int | None) -> Iterator[object]:
    """A `distributed.Client` for 'local' (a new LocalCluster) or an existing cluster's address."""
    import dask
    from distributed import Client, LocalCluster

    for name in ("distributed", "distributed.nanny", "distributed.scheduler", "distributed.core", "distributed.http"):
        logging.getLogger(name).setLevel(max(logging.WARNING, logging.getLogger().level))
    if scheduler == "local":
        n = workers or os.cpu_count() or 1
        with (
            dask.config.set(_local_worker_config()),
            LocalCluster(
                n_workers=n, threads_per_worker=1, processes=True, dashboard_address=":0", silence_logs=logging.WARNING
            ) as cluster,
        ):
            with Client(cluster) as client:
                yield client
    else:
        try:
            client = Client(scheduler, timeout="15s")
        except OSError as exc:
            raise ConnectionError(f"--scheduler {scheduler}: cannot connect to the dask scheduler ({exc})") from exc
        with client:
            yield client


def compute(
    graph: dict,
    keys: list[str],
    scheduler: str,
    workers: int | None,
    progress: bool = True,
    affinity: dict[str, float] | None = None,
) -> list:
    """Compute `keys` of a dict graph; returns their results in order.

    `affinity` (task key -> position in [0, 1), e.g. `graph.frame_affinity`): on a distributed cluster of W workers
    a task prefers worker floor(position * W) (a loose restriction: another worker may still take it, or steal it
    when idle), so that each worker computes every stage of its own stretch of frames and finds its own caches.
    BLAS thread limits and the collector's thresholds (`task_process`) are set per process: once around
    the whole computation for the in-process schedulers (never from several threads at once), by a worker plugin
    for distributed workers."""
    if not keys:
        return []
    show = progress and len(keys) > 1
    if scheduler in ("synchronous", "threads"):
        with task_process():
            return _compute_local(graph, keys, scheduler, workers, show)
    return _compute_distributed(graph, keys, scheduler, workers, show, affinity)


def _with_affinity(graph: dict, affinity: dict[str, float], addresses: list[str]):
    """`graph` as a HighLevelGraph: one layer per worker of `addresses` holding the tasks that prefer it (dask's
    per-layer annotations), one for the rest."""
    from dask.highlevelgraph import HighLevelGraph, MaterializedLayer

    n = len(addresses)
    parts: list[dict] = [{} for _ in range(n + 1)]
    for key, value in graph.items():
        pos = affinity.get(key)
        parts[n if pos is None else min(n - 1, int(pos * n))][key] = value
    layers = {
        f"worker-{w}": MaterializedLayer(part, annotations={"workers": [addresses[w]], "allow_other_workers": True})
        for w, part in enumerate(parts[:n])
        if part
    }
    layers["unplaced"] = MaterializedLayer(parts[n])
    return HighLevelGraph(layers, {name: set() for name in layers})


def _compute_local(graph: dict, keys: list[str], scheduler: str, workers: int | None, show: bool) -> list:
    import dask
    from dask.callbacks import Callback

    bar = tqdm(total=len(keys), desc="tasks", unit="task", file=sys.stderr, disable=not show, leave=False)
    wanted = set(keys)

    class _Bar(Callback):
        def _posttask(self, key, result, dsk, state, worker_id):
            if key in wanted:
                bar.update(1)

    get = dask.get if scheduler == "synchronous" else dask.threaded.get
    kwargs = {} if scheduler == "synchronous" else {"num_workers": workers or os.cpu_count() or 1}
    with _Bar():
        results = get(graph, keys, **kwargs)
    bar.close()
    return list(results)


def _compute_distributed(
    graph: dict, keys: list[str], scheduler: str, workers: int | None, show: bool, affinity: dict[str, float] | None
) -> list:
    from distributed import as_completed
    from totalcapture.pipeline.engine.worker_setup import WorkerSetup

    with distributed_client(scheduler, workers) as client, warnings.catch_warnings():
        client.register_plugin(WorkerSetup(), name=WorkerSetup.name)
        # graphs that embed per-frame arrays (the simulator's posed meshes, ~20 MB) are sent once, knowingly
        warnings.filterwarnings("ignore", message="Sending large graph", category=UserWarning)
        addresses = sorted(client.scheduler_info()["workers"])
        if affinity and len(addresses) > 1:
            graph = _with_affinity(graph, affinity, addresses)
        futures = client.get(graph, keys, sync=False)
        bar = tqdm(total=len(keys), desc="tasks", unit="task", file=sys.stderr, disable=not show, leave=False)
        for _ in as_completed(futures):
            bar.update(1)
        bar.close()
        # a task whose workers died (killed, out of memory) is an error of that task, not of the run
        return [TaskFailure(k, f.exception()) if f.status == "error" else f.result() for k, f in zip(keys, futures)]


@dataclass(frozen=True)
class TaskFailure:
    """A task that raised outside the task function (its worker died, or a dependency did): the runner records it."""

    key: str
    error: BaseException
