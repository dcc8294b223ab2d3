"""A LocalCluster's workers get the product's environment: a heap trim threshold that does not halve the fits'
speed (distributed's default is 64 KiB), and one BLAS thread per worker."""

from __future__ import annotations

import os
import sys

import cloudpickle
from totalcapture.pipeline.engine.scheduling import WORKER_ENVIRON, distributed_client


def _environ() -> dict:
    return {k: os.environ.get(k) for k in WORKER_ENVIRON}


def test_local_workers_run_with_the_worker_environment():
    # by value: the workers need not import this test module (they may start outside the repository)
    cloudpickle.register_pickle_by_value(sys.modules[__name__])
    with distributed_client("local", 1) as client:
        (seen,) = client.run(_environ).values()
    assert seen == {k: str(v) for k, v in WORKER_ENVIRON.items()}
