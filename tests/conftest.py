import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # before numpy: tests run small problems, threads only contend

import shutil  # noqa: E402
from pathlib import Path  # noqa: E402

import pytest  # noqa: E402
from totalcapture.pipeline.sim.stick_sample import write_sample  # noqa: E402


@pytest.fixture(scope="session")
def sample_master(tmp_path_factory) -> Path:
    """A small built-in sample (8 frames, 6 views, 640x360); copy it before modifying it."""
    return write_sample(tmp_path_factory.mktemp("sample") / "seq", n_frames=8, n_views=6, width=640, height=360)


@pytest.fixture
def sample_seq(sample_master, tmp_path) -> Path:
    """A private copy of the small sample, safe to modify."""
    dst = tmp_path / "seq"
    shutil.copytree(sample_master, dst)
    return dst
