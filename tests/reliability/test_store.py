"""Two runs on one store, stale locks, corrupted chunks, a read-only store and a full disk."""

import json
import logging
import multiprocessing
import os
import shutil
import socket
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from totalcapture.pipeline.cli import main
from totalcapture.pipeline.engine.errors import LockError, StoreError, StoreFullError
from totalcapture.pipeline.engine.runner import run_pipeline, verify_store
from totalcapture.pipeline.engine.store import DONE, ArtifactStore, InstanceLocks
from totalcapture.schemas.config import PipelineConfig, TriangulateConfig


def _arrays(work, stage="triangulate", key=None):
    store = ArtifactStore(str(work) + "/store.zarr", create=False)
    insts = [i for i in store.instances(stage) if key is None or i.key == key]
    (inst,) = insts
    return {n: inst.read_all(n) for n in inst.array_names()}, inst.status()


def _same(a, b):
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


@pytest.fixture(scope="module")
def ref(sample_master, tmp_path_factory):
    work = tmp_path_factory.mktemp("storeref") / "work"
    first = run_pipeline(sample_master, str(work), scheduler="synchronous", until="triangulate", progress=False)
    wide = PipelineConfig(triangulate=TriangulateConfig(inlier_threshold_px=30.0))
    r = run_pipeline(sample_master, str(work), wide, scheduler="synchronous", until="triangulate", progress=False)
    return work, first.summary.keys["triangulate"], r.summary.keys["triangulate"]


# ------------------------------------------------------------------------------------------------ locks
def _run_child(argv, out):
    import contextlib
    import io

    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        code = main(argv)
    Path(out).write_text(json.dumps({"code": code, "stderr": err.getvalue()}))
    os._exit(0)


def _slow_write(monkeypatch_target=None):
    """Slow every frame write down (in a forked child) so that a second run meets the first one's locks."""
    from totalcapture.pipeline.engine import store as S

    original = S.Instance.write_frames

    def write_frames(self, indices, outputs, stamps):
        time.sleep(0.15)
        return original(self, indices, outputs, stamps)

    S.Instance.write_frames = write_frames


def _slow_child(argv, out):
    _slow_write()
    _run_child(argv, out)


def test_a_second_run_on_the_same_instances_refuses_naming_the_holder(sample_master, tmp_path, ref):
    work = tmp_path / "work"
    argv = [
        "run",
        str(sample_master),
        "--work",
        str(work),
        "--scheduler",
        "synchronous",
        "--no-progress",
        "--until",
        "triangulate",
    ]
    ctx = multiprocessing.get_context("fork")
    first = ctx.Process(target=_slow_child, args=(argv, str(tmp_path / "first.json")))
    first.start()
    locks = work / "store.zarr.locks"
    deadline = time.time() + 60
    while time.time() < deadline and not list(locks.glob("ingest/*.json")):
        time.sleep(0.02)
    second = ctx.Process(target=_run_child, args=(argv, str(tmp_path / "second.json")))
    second.start()
    second.join(60)
    first.join(120)
    a, b = (json.loads((tmp_path / f"{n}.json").read_text()) for n in ("first", "second"))
    assert a["code"] == 0
    assert b["code"] == 2, b
    line = b["stderr"].strip()
    assert "stage instance is being written by another run pid" in line and f"{first.pid}" in line
    assert socket.gethostname() in line and len(line.splitlines()) == 1
    _same(_arrays(work)[0], _arrays(ref[0], key=ref[1])[0])
    assert not list(locks.rglob("*.json"))


def test_runs_writing_different_instances_coordinate(sample_master, tmp_path, ref):
    """Two sweeps values at once: ingest is shared (written once), each triangulate instance has its own writer."""
    work = tmp_path / "work"
    run_pipeline(sample_master, str(work), scheduler="synchronous", until="ingest", progress=False)
    base = [
        "run",
        str(sample_master),
        "--work",
        str(work),
        "--scheduler",
        "synchronous",
        "--no-progress",
        "--until",
        "triangulate",
    ]
    cfg = tmp_path / "wide.yaml"
    cfg.write_text("triangulate:\n  inlier_threshold_px: 30.0\n")
    ctx = multiprocessing.get_context("fork")
    procs = [
        ctx.Process(target=_slow_child, args=(base + extra, str(tmp_path / f"r{i}.json")))
        for i, extra in enumerate([[], ["--config", str(cfg)]])
    ]
    for p in procs:
        p.start()
    for p in procs:
        p.join(120)
    assert [json.loads((tmp_path / f"r{i}.json").read_text())["code"] for i in range(2)] == [0, 0]
    store = ArtifactStore(str(work) + "/store.zarr", create=False)
    assert len(store.instances("triangulate")) == 2
    for inst in store.instances("triangulate"):
        _same({n: inst.read_all(n) for n in inst.array_names()}, _arrays(ref[0], key=inst.key)[0])
    logs = [json.loads(p.read_text()) for p in sorted((work / "runs").glob("run_*.json"))]
    assert sum(log["computed"].get("ingest", 0) for log in logs[1:]) == 0  # ingest was never written twice


def test_stale_locks_are_detected_and_cleared(sample_master, tmp_path, caplog):
    work = tmp_path / "work"
    location = str(work) + "/store.zarr"
    dead = subprocess.Popen(["true"])
    dead.wait()
    holder = InstanceLocks(location)
    holder.acquire(["ingest/x"])
    info = dict(holder.held["ingest/x"], pid=dead.pid, id="dead")
    holder.release()
    Path(location + ".locks/ingest").mkdir(parents=True, exist_ok=True)
    Path(location + ".locks/ingest/x.json").write_text(json.dumps(info))
    far = dict(info, host="elsewhere", heartbeat=time.time() - 3600, id="far")
    Path(location + ".locks/ingest/y.json").write_text(json.dumps(far))
    with caplog.at_level(logging.WARNING):
        locks = InstanceLocks(location)
        locks.acquire(["ingest/x", "ingest/y"])
    assert caplog.text.count("cleared the stale lock of a run that died") == 2
    assert f"run pid {dead.pid} on host {socket.gethostname()}" in caplog.text
    live = dict(far, heartbeat=time.time(), id="live")
    locks.release()
    Path(location + ".locks/ingest/y.json").write_text(json.dumps(live))
    with pytest.raises(
        LockError,
        match=r"ingest/y: stage instance is being written by another run pid \d+ on host "
        r"elsewhere.*last heartbeat 0 s ago",
    ):
        InstanceLocks(location).acquire(["ingest/x", "ingest/y"])
    assert not Path(location + ".locks/ingest/x.json").exists()  # all or none


# ------------------------------------------------------------------------------------------------ corruption
def _chunk(work, stage, name, frame):
    (d,) = [p for p in (Path(work) / "store.zarr" / stage).iterdir() if p.is_dir()]
    return next(p for p in (d / name / "c" / str(frame)).rglob("*") if p.is_file())


def test_corrupt_chunks_are_reported_by_verify_and_recomputed(sample_seq, tmp_path, caplog):
    work = tmp_path / "work"
    run_pipeline(sample_seq, str(work), scheduler="synchronous", until="triangulate", progress=False)
    good = _arrays(work, "ingest")[0]
    garbled = _chunk(work, "ingest", "detections2d", 3)
    data = bytearray(garbled.read_bytes())
    data[len(data) // 2] ^= 0x10
    garbled.write_bytes(bytes(data))
    truncated = _chunk(work, "triangulate", "keypoints3d", 5)
    truncated.write_bytes(truncated.read_bytes()[:7])
    report, bad = verify_store(str(work))
    assert bad == 2, report
    assert "CORRUPT ingest/" in report and "frame 3: detections2d: cannot decode" in report
    assert "frame 5: keypoints3d: cannot decode" in report
    assert main(["verify", str(work)]) == 1
    # a run whose tasks read the corrupt ingest frame recomputes it first, with a warning
    wide = PipelineConfig(triangulate=TriangulateConfig(inlier_threshold_px=30.0))
    with caplog.at_level(logging.WARNING):
        r = run_pipeline(sample_seq, str(work), wide, scheduler="synchronous", until="triangulate", progress=False)
    assert "frame 3: corrupt chunk (detections2d: cannot decode" in caplog.text and "will be recomputed" in caplog.text
    assert r.ok and r.summary.count("ingest", DONE) == 1
    _same(_arrays(work, "ingest")[0], good)
    # `verify --repair` marks the rest for recomputation; the next run rewrites exactly that frame
    assert main(["verify", str(work), "--repair"]) == 0
    default_key = next(
        i.key
        for i in ArtifactStore(str(work) + "/store.zarr", create=False).instances("triangulate")
        if i.attrs["config"]["inlier_threshold_px"] != 30.0
    )
    r = run_pipeline(sample_seq, str(work), scheduler="synchronous", until="triangulate", progress=False)
    assert [(x.stage, x.frame) for x in r.summary.records] == [("triangulate", 5)]
    assert verify_store(str(work))[1] == 0 and default_key == r.summary.keys["triangulate"]


# ------------------------------------------------------------------------------------------------ full / read-only
@pytest.fixture
def tmpfs(tmp_path):
    """A small tmpfs mounted for the test (needs root and mount rights; skipped otherwise)."""
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    p = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=200k", "tmpfs", str(mnt)], capture_output=True)
    if p.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {p.stderr.decode().strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


def test_full_disk_stops_with_a_clear_error_and_keeps_finished_frames(sample_master, tmp_path, tmpfs, ref):
    work = tmpfs / "work"
    with pytest.raises(StoreFullError, match=r"no space left on the store's file system .*finished frames are kept"):
        run_pipeline(sample_master, str(work), scheduler="synchronous", until="triangulate", progress=False)
    arrays, status = _arrays(work, "ingest")
    ref_arrays = _arrays(ref[0], "ingest")[0]
    done = np.flatnonzero(status == DONE)
    assert 0 < len(done) < 8, done  # the disk filled up part-way through ingest
    for name in arrays:
        np.testing.assert_array_equal(arrays[name][done], ref_arrays[name][done], err_msg=name)
    assert verify_store(str(work))[1] == 0
    subprocess.run(["mount", "-o", "remount,size=8m", str(tmpfs)], check=True)
    r = run_pipeline(sample_master, str(work), scheduler="synchronous", until="triangulate", progress=False)
    assert r.ok and r.summary.count("ingest", DONE) == 8 - len(done)
    _same(_arrays(work)[0], _arrays(ref[0], key=ref[1])[0])


def test_read_only_store_gives_a_clear_error_and_loses_nothing(sample_master, tmpfs, ref):
    work = tmpfs / "work"
    subprocess.run(["mount", "-o", "remount,size=8m", str(tmpfs)], check=True)
    run_pipeline(sample_master, str(work), scheduler="synchronous", frames="0:4", until="triangulate", progress=False)
    before = _arrays(work)
    subprocess.run(["mount", "-o", "remount,ro", str(tmpfs)], check=True)
    with pytest.raises(StoreError, match=r"store.zarr: work store is not writable \(Read-only file system\)"):
        run_pipeline(sample_master, str(work), scheduler="synchronous", until="triangulate", progress=False)
    assert main(["status", str(work)]) == 0 and verify_store(str(work))[1] == 0
    after = _arrays(work)
    _same(after[0], before[0])
    assert (after[1][:4] == DONE).all() and (after[1][4:] != DONE).all()
    shutil.rmtree(tmpfs / "nothing", ignore_errors=True)
