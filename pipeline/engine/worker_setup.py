"""Per-process set-up of dask workers (imported only when a distributed scheduler is used)."""

from __future__ import annotations

from distributed.diagnostics.plugin import WorkerPlugin


class SingleThreadedBLAS(WorkerPlugin):
    """One BLAS / OpenMP thread in each worker process, set once per process when the worker starts.

    Tasks run one per core; a multithreaded BLAS inside a task only oversubscribes the machine."""

    name = "totalcapture-single-threaded-blas"

    def setup(self, worker=None):
        from threadpoolctl import threadpool_limits

        self._limits = threadpool_limits(limits=1)  # kept for the life of the worker process
