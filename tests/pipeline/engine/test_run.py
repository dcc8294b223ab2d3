"""The graph end to end: caching, resuming, failures, schedulers (incl. a real distributed cluster)."""

import json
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
from totalcapture.pipeline.io.panoptic import openpose_path
from totalcapture.pipeline.sim.stick_sample import write_sample
from totalcapture.schemas.config import PipelineConfig, TriangulateConfig

VENV_BIN = Path(sys.executable).parent


def _arrays(work, stage="triangulate"):
    store = ArtifactStore(str(work) + "/store.zarr", create=False)
    (inst,) = store.instances(stage)
    return {n: inst.read_all(n) for n in inst.array_names()}, inst.status()


def _assert_same(a, b):
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_second_run_recomputes_nothing_and_threshold_change_reruns_triangulation_only(sample_seq, tmp_path):
    work = str(tmp_path / "work")
    first = run_pipeline(sample_seq, work, scheduler="synchronous", until="triangulate", progress=False)
    assert first.ok and first.summary.count("ingest", DONE) == 8 and first.summary.count("triangulate", DONE) == 8
    second = run_pipeline(sample_seq, work, scheduler="synchronous", until="triangulate", progress=False)
    assert second.summary.records == [] and second.summary.cached == {"ingest": 8, "triangulate": 8}
    cfg = PipelineConfig(triangulate=TriangulateConfig(inlier_threshold_px=30.0))
    third = run_pipeline(sample_seq, work, cfg, scheduler="synchronous", until="triangulate", progress=False)
    assert third.summary.keys["ingest"] == first.summary.keys["ingest"]
    assert third.summary.keys["triangulate"] != first.summary.keys["triangulate"]
    assert third.summary.count("ingest", DONE) == 0 and third.summary.count("triangulate", DONE) == 8
    store = ArtifactStore(work + "/store.zarr", create=False)
    assert len(store.instances("triangulate")) == 2 and len(store.instances("ingest")) == 1


def test_frame_range_and_until(sample_seq, tmp_path):
    work = str(tmp_path / "work")
    r = run_pipeline(sample_seq, work, scheduler="synchronous", frames="2:5", until="ingest", progress=False)
    assert [rec.frame for rec in r.summary.records] == [2, 3, 4] and list(r.summary.keys) == ["ingest"]
    r = run_pipeline(sample_seq, work, scheduler="synchronous", until="triangulate", progress=False)
    assert r.summary.count("ingest", DONE) == 5 and r.summary.cached["ingest"] == 3


def test_one_bad_frame_does_not_sink_the_run(sample_seq, tmp_path):
    openpose_path(sample_seq, "00_02", 5).write_text('{"people": [{"pose_keypoints_2d": [1, 2')
    work = str(tmp_path / "work")
    r = run_pipeline(sample_seq, work, scheduler="threads", workers=2, until="triangulate", progress=False)
    assert not r.ok
    failed = [rec for rec in r.summary.records if rec.status == FAILED]
    assert [(f.stage, f.frame) for f in failed] == [("ingest", 5)]
    assert (
        "00_02_00000005_keypoints.json: truncated JSON" in failed[0].error
        and "camera 00_02, frame 5" in failed[0].error
    )
    assert r.summary.count("triangulate", DONE) == 7
    _, status = _arrays(work)
    assert status.tolist() == [DONE] * 5 + [0] + [DONE] * 2
    # fixing the file and rerunning computes exactly the missing frame, keeping the finished ones
    openpose_path(sample_seq, "00_02", 5).write_text(openpose_path(sample_seq, "00_02", 4).read_text())
    r2 = run_pipeline(sample_seq, work, scheduler="synchronous", until="triangulate", progress=False)
    assert r2.ok and [(x.stage, x.frame) for x in r2.summary.records] == [("ingest", 5), ("triangulate", 5)]


def test_cli_exit_codes_and_messages(sample_seq, tmp_path):
    openpose_path(sample_seq, "00_01", 2).write_text("{not json")
    work = tmp_path / "work"
    cmd = [
        str(VENV_BIN / "totalcapture"),
        "run",
        str(sample_seq),
        "--work",
        str(work),
        "--scheduler",
        "synchronous",
        "--until",
        "triangulate",
    ]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert p.returncode == 1, p.stderr
    assert "1 task(s) failed" in p.stdout and "00_01_00000002_keypoints.json: malformed JSON" in p.stdout
    st = subprocess.run([str(VENV_BIN / "totalcapture"), "status", str(work)], capture_output=True, text=True)
    assert st.returncode == 0 and "failed frame 2" in st.stdout
    bad = subprocess.run(cmd[:2] + [str(tmp_path / "nope")] + cmd[3:], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "sequence directory not found" in bad.stderr


def test_unwritable_work(sample_seq, tmp_path):
    from totalcapture.pipeline.engine.errors import StoreError

    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(StoreError, match="work store is not writable"):
        run_pipeline(sample_seq, str(blocker / "work"), scheduler="synchronous", progress=False)
    if os.geteuid() != 0:  # root ignores permission bits
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
        with pytest.raises(StoreError, match="not writable"):
            run_pipeline(sample_seq, str(ro / "work"), scheduler="synchronous", progress=False)


@pytest.fixture(scope="module")
def reference(sample_master, tmp_path_factory):
    work = tmp_path_factory.mktemp("ref") / "work"
    run_pipeline(sample_master, str(work), scheduler="synchronous", until="triangulate", progress=False)
    return _arrays(work)[0]


@pytest.mark.parametrize("scheduler", ["synchronous", "threads", "local"])
def test_schedulers_give_identical_results(sample_master, tmp_path, reference, scheduler):
    work = tmp_path / "work"
    r = run_pipeline(sample_master, str(work), scheduler=scheduler, workers=2, until="triangulate", progress=False)
    assert r.ok
    _assert_same(_arrays(work)[0], reference)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_real_distributed_cluster(sample_master, tmp_path, reference):
    from distributed import Client

    port = _free_port()
    addr = f"tcp://127.0.0.1:{port}"
    dask = str(VENV_BIN / "dask")
    procs = [
        subprocess.Popen(
            [dask, "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
    ]
    try:
        for _ in range(2):
            procs.append(
                subprocess.Popen(
                    [dask, "worker", addr, "--nthreads", "1", "--no-dashboard"],
                    stdout=subprocess.DEVNULL,
                    stderr=subprocess.DEVNULL,
                )
            )
        deadline = time.time() + 60
        while True:
            try:
                with Client(addr, timeout="5s") as c:
                    c.wait_for_workers(2, timeout=60)
                break
            except OSError:
                if time.time() > deadline:
                    raise
                time.sleep(0.5)
        work = tmp_path / "work"
        r = run_pipeline(sample_master, str(work), scheduler=addr, until="triangulate", progress=False)
        assert r.ok and r.summary.count("triangulate", DONE) == 8
        _assert_same(_arrays(work)[0], reference)
    finally:
        for p in procs[::-1]:
            p.terminate()
        for p in procs:
            p.wait(timeout=30)


def test_resume_after_sigkill_recomputes_only_unfinished_frames(tmp_path):
    seq = write_sample(tmp_path / "seq", n_frames=300, n_views=8, width=640, height=360, seed=3)
    work = tmp_path / "work"
    cmd = [
        str(VENV_BIN / "totalcapture"),
        "run",
        str(seq),
        "--work",
        str(work),
        "--scheduler",
        "synchronous",
        "--no-progress",
        "--until",
        "triangulate",
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    store_path = work / "store.zarr"
    deadline = time.time() + 120
    killed_at = None
    while time.time() < deadline and proc.poll() is None:
        time.sleep(0.05)
        # chunk files of the status arrays show progress without opening zarr from a second process mid-write
        done = len(list(store_path.glob("ingest/*/_status/c/*"))) + len(
            list(store_path.glob("triangulate/*/_status/c/*"))
        )
        if done >= 8:  # of 2 x 19 blocks (16 frames each; one status chunk file per block)
            proc.send_signal(signal.SIGKILL)
            killed_at = done
            break
    proc.wait(timeout=30)
    assert killed_at is not None, f"run finished before it could be killed: {proc.stderr.read().decode()[-2000:]}"
    store = ArtifactStore(str(store_path), create=False)
    unfinished = {
        s: int((store.instances(s)[0].status() != DONE).sum()) if store.instances(s) else 300
        for s in ("ingest", "triangulate")
    }
    assert 0 < unfinished["ingest"] + unfinished["triangulate"] < 600
    subprocess.run(cmd, check=True, capture_output=True, timeout=300)
    logs = sorted((work / "runs").glob("run_*.json"))
    assert len(logs) == 1  # the killed run never wrote its log
    computed = json.loads(logs[-1].read_text())["computed"]
    assert computed == unfinished  # exactly the unfinished frames were executed again
    resumed, status = _arrays(work)
    assert (status == DONE).all()
    ref_work = tmp_path / "ref"
    run_pipeline(seq, str(ref_work), scheduler="threads", until="triangulate", progress=False)
    _assert_same(resumed, _arrays(ref_work)[0])


def test_fsspec_url_store(sample_master, reference):
    """WORK may be any fsspec URL; here an in-memory filesystem."""
    work = "memory://tc-test-work"
    r = run_pipeline(sample_master, work, scheduler="threads", workers=2, until="triangulate", progress=False)
    assert r.ok and r.summary.count("triangulate", DONE) == 8
    _assert_same(_arrays(work)[0], reference)
    again = run_pipeline(sample_master, work, scheduler="synchronous", until="triangulate", progress=False)
    assert again.summary.records == []
