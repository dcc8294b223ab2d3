"""Worker failures under a real distributed cluster (a `dask scheduler` and two `dask worker` processes): a worker
killed mid-task has its task retried elsewhere (identical results); a worker that runs out of memory on one frame
fails that frame with a clear record, and the run goes on."""

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from totalcapture.pipeline.engine.runner import run_pipeline
from totalcapture.pipeline.engine.store import DONE, FAILED, ArtifactStore

HERE = Path(__file__).parent
sys.path.insert(0, str(HERE))
import reliability_toys as toys  # noqa: E402

VENV_BIN = Path(sys.executable).parent


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Cluster:
    """A scheduler and two single-threaded workers as separate processes."""

    def __init__(self, worker_args: list[str], env: dict[str, str]):
        self.port = _free_port()
        self.address = f"tcp://127.0.0.1:{self.port}"
        env = {**os.environ, **env, "PYTHONPATH": os.pathsep.join([str(HERE), str(HERE.parent)])}
        dask = str(VENV_BIN / "dask")
        quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL, "env": env}
        self.scheduler = subprocess.Popen(
            [dask, "scheduler", "--host", "127.0.0.1", "--port", str(self.port), "--no-dashboard"], **quiet
        )
        self.workers = [
            subprocess.Popen([dask, "worker", self.address, "--nthreads", "1", "--no-dashboard", *worker_args], **quiet)
            for _ in range(2)
        ]
        from distributed import Client

        deadline = time.time() + 90
        while True:
            try:
                with Client(self.address, timeout="5s") as c:
                    c.wait_for_workers(2, timeout=90)
                    c.run(lambda: __import__("reliability_toys"))  # import the stages once, before timing starts
                return
            except OSError:
                if time.time() > deadline:
                    raise
                time.sleep(0.5)

    def close(self):
        for p in [*self.workers, self.scheduler]:
            if p.poll() is None:
                p.terminate()
        for p in [*self.workers, self.scheduler]:
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()


def _centroid(work) -> tuple[np.ndarray, np.ndarray, dict]:
    (inst,) = ArtifactStore(str(work) + "/store.zarr", create=False).instances("centroid")
    return inst.read_all("centroid"), inst.status(), inst.errors()


@pytest.fixture(scope="module")
def toy_reference(sample_master, tmp_path_factory):
    work = tmp_path_factory.mktemp("toyref") / "work"
    run_pipeline(sample_master, str(work), scheduler="synchronous", progress=False, stages=toys.pipeline())
    return _centroid(work)[0]


def test_a_worker_killed_mid_task_is_survived(sample_master, tmp_path, toy_reference):
    cluster = Cluster(["--no-nanny"], {})
    try:
        work = tmp_path / "work"
        import threading

        killed = []

        def killer():
            deadline = time.time() + 60
            while time.time() < deadline:
                if len(list((work / "store.zarr").glob("centroid/*/_status/c/*"))) >= 2:
                    time.sleep(0.2)  # the next centroid tasks are sleeping inside the stage
                    cluster.workers[0].send_signal(signal.SIGKILL)
                    killed.append(time.time())
                    return
                time.sleep(0.02)

        t = threading.Thread(target=killer)
        t.start()
        r = run_pipeline(sample_master, str(work), scheduler=cluster.address, progress=False, stages=toys.pipeline())
        t.join()
        assert killed and cluster.workers[0].poll() is not None, "the worker was not killed during the run"
        assert r.ok and r.summary.count("centroid", DONE) == 8
        values, status, _ = _centroid(work)
        assert (status == DONE).all()
        np.testing.assert_array_equal(values, toy_reference)
    finally:
        cluster.close()


def test_a_worker_out_of_memory_fails_that_frame_only(sample_master, tmp_path, toy_reference):
    env = {
        "DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES": "1",
        "DASK_DISTRIBUTED__SCHEDULER__WORKER_SATURATION": "1.0",
    }
    cluster = Cluster(["--memory-limit", "600MB"], env)
    try:
        work = tmp_path / "work"
        r = run_pipeline(
            sample_master, str(work), scheduler=cluster.address, progress=False, stages=toys.pipeline(hungry=True)
        )
        failed = [(x.stage, x.frame) for x in r.summary.failed]
        assert failed == [("centroid", toys.HUNGRY_FRAME)], r.summary.failed
        error = r.summary.failed[0].error
        assert f"centroid, frame {toys.HUNGRY_FRAME}: the workers running this task died (KilledWorker" in error
        assert "out of memory" in error
        values, status, errors = _centroid(work)
        assert status[toys.HUNGRY_FRAME] == FAILED and "out of memory" in errors[toys.HUNGRY_FRAME]
        others = np.arange(8) != toys.HUNGRY_FRAME
        assert (status[others] == DONE).all()
        np.testing.assert_array_equal(values[others], toy_reference[others])
    finally:
        cluster.close()
