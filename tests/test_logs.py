"""Quiet logs (issue 29): by default stderr carries the product's own lines only — no MediaPipe / TensorFlow Lite /
Abseil native lines, no third-party warnings, no asyncio or zarr internals after a handled damaged chunk — and `-v`
brings everything back. The command line runs in a subprocess, as a user runs it, and its stderr is read whole."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from optional import need
from totalcapture.pipeline import logs
from totalcapture.pipeline.engine.runner import run_pipeline

PRODUCT_LINE = re.compile(r"^(?:(?:DEBUG|INFO|WARNING|ERROR|CRITICAL) totalcapture(?:\.\w+)*: |error: )")
"""A line the product writes: a record of one of its loggers (`logs.FORMAT`), or the command line's error line."""
NATIVE = ("inference_feedback_manager", "TensorFlow Lite", "absl::InitializeLog", "W0000")
INTERNALS = ("Task was destroyed", "asyncio", "zarr/core", "site-packages", "Traceback", "Stored and computed checksum")

PRELUDE = """
import sys, warnings
from totalcapture.pipeline import logs
verbose = sys.argv[1] == "-v"
logs.configure(verbose)  # what the command line does first
warnings.warn_explicit("a third-party deprecation", DeprecationWarning, "/usr/lib/python3/dist-packages/x.py", 7)
warnings.warn_explicit("a warning of ours", UserWarning, str(logs.PACKAGE_DIR / "pipeline" / "cli.py"), 9)
from totalcapture.pipeline.cli import main
sys.exit(main((["-v"] if verbose else []) + sys.argv[2:]))
"""


def _cli(*argv: str, verbose: bool = False, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", PRELUDE, "-v" if verbose else "-q", *map(str, argv)],
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
    )


def _foreign_lines(stderr: str) -> list[str]:
    """Lines of stderr that are not the product's (progress bars are off: --no-progress)."""
    return [line for line in stderr.splitlines() if line.strip() and not PRODUCT_LINE.match(line)]


@pytest.fixture(scope="module")
def undetected(tmp_path_factory) -> Path:
    """3 cameras, 2 frames of images and no OpenPose files: `run` plans the detector."""
    need("mediapipe")
    from totalcapture.pipeline.sim.simulate import simulate
    from totalcapture.schemas.simulation import SimulationConfig

    config = SimulationConfig(views=3, eval_views=0, frames=2, width=320, height=180, clothing=False)
    seq = simulate(tmp_path_factory.mktemp("logs") / "seq", config, scheduler="synchronous", progress=False)
    shutil.rmtree(seq / "openpose")
    shutil.rmtree(seq / "ptclouds", ignore_errors=True)
    return seq


def test_the_detector_stage_prints_only_the_products_lines(undetected, tmp_path):
    run = [
        "run",
        undetected,
        "--work",
        tmp_path / "quiet",
        "--until",
        "ingest",
        "--scheduler",
        "synchronous",
        "--no-progress",
    ]
    p = _cli(*run)
    assert p.returncode == 0, p.stderr[-3000:]
    assert "detect " in p.stdout and "ingest " in p.stdout  # the run summary, on stdout
    assert not _foreign_lines(p.stderr), p.stderr[-3000:]
    assert "a warning of ours" in p.stderr and "third-party" not in p.stderr
    # -v: the native loggers and every warning are back (the same run, in a fresh work directory)
    run[3] = tmp_path / "verbose"
    v = _cli(*run, verbose=True)
    assert v.returncode == 0, v.stderr[-3000:]
    assert "inference_feedback_manager" in v.stderr and "a third-party deprecation" in v.stderr
    assert "a warning of ours" in v.stderr


def test_the_local_cluster_workers_native_lines_are_filtered_too(undetected, tmp_path):
    """Worker processes never run `configure`: they inherit the filtered stderr (and the environment). (One person
    given: the workers' own log records are not formatted as the command's, and an unresolved `max_people: auto`
    logs one there.)"""
    config = tmp_path / "one.yaml"
    config.write_text("ingest:\n  max_people: 1\n")
    p = _cli(
        "run",
        undetected,
        "--work",
        tmp_path / "w",
        "--until",
        "ingest",
        "--scheduler",
        "local",
        "--workers",
        "2",
        "--no-progress",
        "--config",
        config,
    )
    assert p.returncode == 0, p.stderr[-3000:]
    assert not _foreign_lines(p.stderr), p.stderr[-3000:]


@pytest.fixture(scope="module")
def damaged(sample_master, tmp_path_factory):
    """A triangulated store whose triangulate keypoints3d chunk of frame 2 is truncated."""
    root = tmp_path_factory.mktemp("damaged_logs")
    seq = root / "seq"
    shutil.copytree(sample_master, seq)
    work = root / "work"
    assert run_pipeline(seq, str(work), scheduler="synchronous", until="triangulate", progress=False).ok
    (chunk,) = (work / "store.zarr" / "triangulate").glob("*/keypoints3d/c/2/0/0/0")
    chunk.write_bytes(chunk.read_bytes()[:20])
    return seq, work


def test_a_damaged_chunk_run_prints_only_the_products_lines(damaged, tmp_path):
    seq, work = damaged
    copy = tmp_path / "work"
    shutil.copytree(work, copy)
    p = _cli("run", seq, "--work", copy, "--until", "triangulate", "--scheduler", "synchronous", "--no-progress")
    assert p.returncode == 0, p.stderr
    assert not _foreign_lines(p.stderr), p.stderr
    assert "frame 2: damaged chunk (keypoints3d: the chunk file c/2/0/0/0" in p.stderr, p.stderr
    assert not any(s in p.stderr for s in INTERNALS), p.stderr


def test_a_damaged_chunk_that_cannot_be_recomputed_is_one_error_line(damaged, tmp_path):
    seq, work = damaged
    copy = tmp_path / "work"
    shutil.copytree(work, copy)
    moved = tmp_path / "elsewhere"
    shutil.move(seq, moved)  # the sequence is gone: the reader cannot recompute the frame
    try:
        p = _cli("evaluate", copy, "--overlay-frames", "0")
    finally:
        shutil.move(moved, seq)
    assert p.returncode == 2
    assert not _foreign_lines(p.stderr), p.stderr
    errors = [line for line in p.stderr.splitlines() if line.startswith("error: ")]
    assert len(errors) == 1 and p.stderr.strip().endswith(errors[0]), p.stderr
    assert "frame 2 of stage triangulate" in errors[0] and "array keypoints3d" in errors[0]
    assert f"totalcapture verify {copy} --repair" in errors[0]
    assert not any(s in p.stderr for s in INTERNALS if s != "Stored and computed checksum"), p.stderr


# ------------------------------------------------------------------------------------------------ the filter
def test_the_filter_drops_native_lines_and_keeps_the_rest():
    f = logs._StderrFilter.__new__(logs._StderrFilter)
    f.dropped, f._skip_source_line = 0, False
    dropped = [
        b"W0000 00:00:1798067213.772775   20466 inference_feedback_manager.cc:114] Feedback manager requires ...",
        b"I1224 10:12:01.123456  4242 gl_context.cc:357] GL version: 3.2",
        b"INFO: Created TensorFlow Lite XNNPACK delegate for CPU.",
        b"WARNING: All log messages before absl::InitializeLog() is called are written to STDERR",
        b"/venv/lib/python3.11/site-packages/google/protobuf/symbol_database.py:55: UserWarning: deprecated",
        b"  warnings.warn('SymbolDatabase.GetPrototype() is deprecated. Please '",
    ]
    kept = [
        b"WARNING totalcapture.pipeline.engine.store: frame 3: damaged chunk; it will be recomputed",
        b"error: /work/store.zarr/fit_keypoints/...: frame 7 ... is damaged on disk",
        b"E0000 00:00:1798067213.772775   20466 calculator_graph.cc:887] INTERNAL: a native error stays",
        b"  an indented line that follows no warning",
        str(logs.PACKAGE_DIR / "pipeline" / "cli.py").encode() + b":3: UserWarning: ours",
    ]
    assert [f._keep(line) for line in dropped] == [False] * len(dropped)
    assert [f._keep(line) for line in kept] == [True] * len(kept)
    assert f.dropped == len(dropped)


def test_configure_sets_the_native_variables_and_verbose_removes_them(monkeypatch):
    for name in logs.NATIVE_ENV:
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("TF_CPP_MIN_LOG_LEVEL", "1")  # the user's own setting is kept
    monkeypatch.setattr(logs, "_state", {"verbose": None, "env_set": [], "filter": None})
    monkeypatch.delenv(logs.VERBOSE_ENV, raising=False)
    import logging

    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    try:
        logs.configure(False)  # under pytest sys.stderr is captured: no descriptor filter is installed
        assert logs._state["filter"] is None
        import os

        assert os.environ["GLOG_minloglevel"] == "2" and os.environ["TF_CPP_MIN_LOG_LEVEL"] == "1"
        logs.configure(True)
        assert "GLOG_minloglevel" not in os.environ and os.environ["TF_CPP_MIN_LOG_LEVEL"] == "1"
        assert os.environ[logs.VERBOSE_ENV] == "1"  # a worker process started now stays verbose
        logs._state["verbose"] = None  # as in that worker, which never ran `configure`
        logs.quiet_native_logs()
        assert "GLOG_minloglevel" not in os.environ
    finally:
        for h in list(root.handlers):
            if h not in handlers:
                root.removeHandler(h)
        root.setLevel(level)
        logging.captureWarnings(False)
