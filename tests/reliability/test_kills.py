"""Kills at random points: `totalcapture run` is SIGKILLed at random moments (at random moments after n more frames finished, and at the n-th store write,
leaving a half-written chunk file) and rerun until it finishes. After every kill `status` must not report a frame
as done unless all of its chunks decode to the uninterrupted run's values; after the last run no frame finished
before a kill was computed again, and every array equals the uninterrupted run's. The same resume property is
checked against fsspec stores (`file://` URL in the subprocess chain, `memory://` in-process)."""

import multiprocessing
import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import pytest
import zarr.storage
from hypothesis import HealthCheck, Phase, example, given, settings
from hypothesis import strategies as st
from totalcapture.pipeline.engine import store as S
from totalcapture.pipeline.engine.runner import run_pipeline, status_table
from totalcapture.pipeline.engine.store import DONE, ArtifactStore
from totalcapture.pipeline.sim.stick_sample import write_sample

STAGES = ("ingest", "triangulate")
KILLS = {"count": 0, "during_write": 0, "by_time": 0, "stages": set()}
VENV_BIN = Path(sys.executable).parent


@pytest.fixture(scope="module")
def kill_seq(tmp_path_factory) -> Path:
    return write_sample(tmp_path_factory.mktemp("kill") / "seq", n_frames=24, n_views=4, width=320, height=240, seed=5)


@pytest.fixture(scope="module")
def reference(kill_seq, tmp_path_factory):
    work = tmp_path_factory.mktemp("killref") / "work"
    run_pipeline(kill_seq, str(work), scheduler="synchronous", until="triangulate", progress=False)
    return _arrays(str(work) + "/store.zarr")


def _arrays(location: str) -> dict[str, dict[str, np.ndarray]]:
    store = ArtifactStore(location, create=False)
    out = {}
    for s in STAGES:
        for inst in store.instances(s):
            out[s] = {n: inst.read_all(n) for n in inst.array_names()} | {"_status": inst.status()}
    return out


def _child(argv: list[str], log: str, kill_at_write: int) -> None:
    """A forked `totalcapture run` that logs every frame it computes and SIGKILLs itself at its n-th store write,
    leaving that chunk half-written (a `.partial` file, as zarr's atomic write leaves it)."""
    original = S.Instance.write_frames

    def write_frames(self, indices, outputs, stamps):
        with open(log, "a") as fh:
            fh.writelines(f"{self.stage} {index}\n" for index in indices)
        return original(self, indices, outputs, stamps)

    S.Instance.write_frames = write_frames
    if kill_at_write:
        count = [0]
        original_set = zarr.storage.LocalStore.set

        async def set_(self, key, value):
            count[0] += 1
            if count[0] == kill_at_write:
                path = Path(self.root) / key
                path.parent.mkdir(parents=True, exist_ok=True)
                data = value.to_bytes()
                path.with_name(f"{path.name}.{uuid.uuid4().hex}.partial").write_bytes(data[: len(data) // 2])
                with open(log + ".kill", "w") as fh:
                    fh.write(key)
                os.kill(os.getpid(), signal.SIGKILL)
            return await original_set(self, key, value)

        zarr.storage.LocalStore.set = set_
    from totalcapture.pipeline.cli import main

    os._exit(main(argv))


def _check_done_frames_are_whole(location: str, reference) -> dict[str, set[int]]:
    """Every frame `status` calls done decodes to the reference values; returns the done frames per stage."""
    status_table(location.removesuffix("/store.zarr"))  # never raises on a killed run's store
    done = {s: set() for s in STAGES}
    if not (Path(location.removeprefix("file://")) / "zarr.json").exists():
        return done
    store = ArtifactStore(location, create=False)
    for s in STAGES:
        for inst in store.instances(s):
            idx = np.flatnonzero(inst.status() == DONE)
            assert not inst.verify(idx), f"{s}: a frame reported done has a corrupt chunk"
            for name in inst.array_names():
                for i in idx:
                    np.testing.assert_array_equal(inst.read_frame(name, int(i)), reference[s][name][i], err_msg=name)
            done[s] = set(idx.tolist())
    return done


def _chain(seq: Path, work: str, points: list[tuple[str, float]], reference, tmp: Path) -> None:
    argv = ["run", str(seq), "--work", work, "--scheduler", "synchronous", "--no-progress", "--until", "triangulate"]
    location = work + "/store.zarr"
    ctx = multiprocessing.get_context("fork")
    snapshots, logs = [], []
    for n, (kind, value) in enumerate([*points, ("none", 0)]):
        log = str(tmp / f"run{n}.log")
        logs.append(log)
        base = _finished_tasks(location)
        proc = ctx.Process(target=_child, args=(argv, log, int(value) if kind == "write" else 0))
        proc.start()
        if kind == "progress":  # SIGKILL from outside, at a random moment after n more frames finished
            frames, delay = value
            deadline = time.time() + 60
            while proc.is_alive() and time.time() < deadline and _finished_tasks(location) < base + frames:
                time.sleep(0.005)
            time.sleep(delay)
            if proc.is_alive():
                os.kill(proc.pid, signal.SIGKILL)
        proc.join(timeout=120)
        assert proc.exitcode is not None, "run hung"
        if kind == "none":
            assert proc.exitcode == 0, f"the final run failed (exit {proc.exitcode})"
            break
        if proc.exitcode == -signal.SIGKILL:
            KILLS["count"] += 1
            KILLS["during_write" if kind == "write" else "by_time"] += 1
            computed = Path(log).read_text().split() if Path(log).exists() else []
            KILLS["stages"].update(computed[0::2])
        snapshots.append(_check_done_frames_are_whole(location, reference))
    for k, done in enumerate(snapshots):
        for later in logs[k + 1 :]:
            lines = Path(later).read_text().splitlines() if Path(later).exists() else []
            again = [x for x in lines if int(x.split()[1]) in done[x.split()[0]]]
            assert not again, f"frames finished before kill {k} were computed again: {again[:5]}"
    final = _arrays(location)
    for s in STAGES:
        assert (final[s]["_status"] == DONE).all()
        for name, ref in reference[s].items():
            np.testing.assert_array_equal(final[s][name], ref, err_msg=f"{s}.{name}")


KILL_POINT = st.one_of(
    st.tuples(st.just("write"), st.integers(1, 40)),
    st.tuples(st.just("progress"), st.tuples(st.integers(1, 3), st.floats(0.0, 0.05))),
)
"""The n-th store write of the run (inside it), or a random moment after n more blocks of frames (3 frames each
here) wrote their status."""


def _finished_tasks(location: str) -> int:
    """Chunk files of the status arrays (one per block): how many blocks have written frames (read without
    opening zarr)."""
    root = Path(location.removeprefix("file://"))
    return sum(len(list(root.glob(f"{s}/*/_status/c/*"))) for s in STAGES)


@settings(
    max_examples=int(os.environ.get("TC_KILL_EXAMPLES", "2")),
    deadline=None,
    database=None,
    derandomize=True,
    phases=[Phase.explicit, Phase.generate],
    print_blob=False,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(points=st.lists(KILL_POINT, min_size=6, max_size=6), url=st.booleans())
# a chain that kills by time early, while most blocks are still to do (the drawn chains may kill late, when the run
# can finish before its point): the kinds the next test counts do not depend on the machine's speed
@example(points=[("progress", (1, 0.0))] * 3 + [("write", 3)] * 3, url=False)
def test_random_kills_lose_nothing_and_recompute_nothing(kill_seq, reference, tmp_path_factory, points, url):
    tmp = tmp_path_factory.mktemp("chain")
    work = f"file://{tmp}/work" if url else str(tmp / "work")
    _chain(kill_seq, work, points, reference, tmp)


def test_kill_points_survived():
    """After the property test: at least 10 real kills, during store writes and at random times, in both stages."""
    print(f"kill points survived: {KILLS}")
    assert KILLS["count"] >= 10 and KILLS["during_write"] >= 3 and KILLS["by_time"] >= 3, KILLS
    assert set(STAGES) <= KILLS["stages"], KILLS


def test_sigkill_of_the_real_command_then_resume(kill_seq, reference, tmp_path):
    """The installed `totalcapture` console script, killed at a moment and rerun (no fork tricks)."""
    work = tmp_path / "work"
    cmd = [
        str(VENV_BIN / "totalcapture"),
        "run",
        str(kill_seq),
        "--work",
        str(work),
        "--scheduler",
        "synchronous",
        "--no-progress",
        "--until",
        "triangulate",
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        if len(list((work / "store.zarr").glob("triangulate/*/_status/c/*"))) >= 4:
            break
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    assert list((work / "store.zarr.locks").rglob("*.json")), "the killed run should have left its locks"
    before = _check_done_frames_are_whole(str(work / "store.zarr"), reference)
    r = run_pipeline(kill_seq, str(work), scheduler="synchronous", until="triangulate", progress=False)
    assert r.ok
    for s in STAGES:
        recomputed = {rec.frame for rec in r.summary.records if rec.stage == s}
        assert not recomputed & {kill_seq_frame for kill_seq_frame in before[s]}
        assert r.summary.count(s, DONE) == 24 - len(before[s])
    assert not list((work / "store.zarr.locks").rglob("*.json")), "stale locks are cleared, ours released"


class _Crash(BaseException):
    """A simulated crash inside a store write (in-process: memory:// lives in this process only)."""


@pytest.mark.parametrize("crash_at", [3, 75, 150])
def test_memory_store_resume_after_a_crash_mid_write(kill_seq, reference, crash_at, monkeypatch):
    work = f"memory://tc-crash-{crash_at}-{uuid.uuid4().hex[:6]}"
    original_set = zarr.storage.FsspecStore.set
    count = [0]

    async def set_(self, key, value):
        count[0] += 1
        if count[0] == crash_at:
            raise _Crash(key)
        return await original_set(self, key, value)

    computed: list[tuple[str, int]] = []
    original_write = S.Instance.write_frames

    def write_frames(self, indices, outputs, stamps):
        computed.extend((self.stage, index) for index in indices)
        return original_write(self, indices, outputs, stamps)

    monkeypatch.setattr(zarr.storage.FsspecStore, "set", set_)
    monkeypatch.setattr(S.Instance, "write_frames", write_frames)
    with pytest.raises(_Crash):
        run_pipeline(kill_seq, work, scheduler="synchronous", until="triangulate", progress=False)
    done = _check_done_frames_are_whole(work + "/store.zarr", reference)
    computed.clear()
    monkeypatch.setattr(zarr.storage.FsspecStore, "set", original_set)
    r = run_pipeline(kill_seq, work, scheduler="synchronous", until="triangulate", progress=False)
    assert r.ok and not [c for c in computed if c[1] in done[c[0]]]
    final = _arrays(work + "/store.zarr")
    for s in STAGES:
        for name, ref in reference[s].items():
            np.testing.assert_array_equal(final[s][name], ref, err_msg=f"{s}.{name}")
