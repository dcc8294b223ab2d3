"""Per-process set-up of distributed workers (imported only when a distributed scheduler is used)."""

from __future__ import annotations

from distributed.diagnostics.plugin import WorkerPlugin
from totalcapture.pipeline.engine.scheduling import task_process


class WorkerSetup(WorkerPlugin):
    """`task_process` for the life of a distributed worker process, entered once when the worker starts.

    Tasks run one per core; a multithreaded BLAS inside a task only oversubscribes the machine."""

    name = "totalcapture-worker-setup"

    def setup(self, worker=None):
        import os

        from totalcapture.pipeline import logs

        logs.configure(os.environ.get(logs.VERBOSE_ENV) == "1")  # the command line's console, in the worker too
        self._context = task_process()
        self._context.__enter__()  # kept for the life of the worker process

    def teardown(self, worker=None):
        self._context.__exit__(None, None, None)
