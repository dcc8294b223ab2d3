"""The distribution: a wheel installs `totalcapture` (and only it) and runs from outside the repository."""

import os
import re
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("dist")
    proc = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", str(REPO), "--no-deps", "-w", str(out)],
        capture_output=True,
        text=True,
        cwd=out,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    log = proc.stdout + proc.stderr
    ours = [line for line in log.splitlines() if "Warning" in line and "pip" not in line.lower()]
    assert ours == [], "build warnings:\n" + "\n".join(ours)
    (whl,) = out.glob("totalcapture-*.whl")
    return whl


def test_wheel_contents_are_namespaced_and_carry_the_data(wheel):
    names = zipfile.ZipFile(wheel).namelist()
    top = {n.split("/", 1)[0] for n in names}
    assert top == {"totalcapture", next(t for t in top if t.endswith(".dist-info"))}, top
    for needed in (
        "totalcapture/data_manifest.yaml",
        "totalcapture/assets/anny_body.npz",
        "totalcapture/pipeline/stages/code_versions.json",
        "totalcapture/tasks/capture/fitting.py",
    ):
        assert needed in names, needed
    assert not any(n.startswith("totalcapture/tests/") or n.startswith("totalcapture/benchmarks/") for n in names)
    meta = zipfile.ZipFile(wheel).read(next(n for n in names if n.endswith("METADATA"))).decode()
    assert "License-Expression: Apache-2.0" in meta


def test_installed_wheel_runs_outside_the_repository(wheel, tmp_path):
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    py = venv / "bin" / "python"
    site = subprocess.run(
        [str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    # dependencies come from the test environment (a path entry: its editable-install hook is not run)
    Path(site, "deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    subprocess.run([str(py), "-m", "pip", "install", "--no-deps", "--no-index", "-q", str(wheel)], check=True)
    exe = venv / "bin" / "totalcapture"
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH",)}
    outside = tmp_path / "elsewhere"
    outside.mkdir()

    def run(*args, timeout=600):
        proc = subprocess.run([str(exe), *args], capture_output=True, text=True, cwd=outside, env=env, timeout=timeout)
        assert proc.returncode == 0, f"{args}: {proc.stderr[-3000:]}"
        return proc.stdout

    where = subprocess.run(
        [str(py), "-c", "import totalcapture, totalcapture.pipeline.cli as c; print(c.__file__)"],
        capture_output=True,
        text=True,
        cwd=outside,
        env=env,
        check=True,
    ).stdout
    assert where.startswith(str(venv)), where
    assert run("--version").strip().startswith("totalcapture 0.")
    assert "fit_icp:" in run("config", "--defaults")
    run("sample", str(outside / "seq"), "--frames", "3", "--views", "5")
    out = run(
        "run", str(outside / "seq"), "--work", str(outside / "work"), "--scheduler", "synchronous", "--no-progress"
    )
    assert re.search(r"^fit_icp_2\s+0\s+3\s+0\s+0\s", out, re.M), out  # cached 0, computed 3, no failures
    assert (outside / "work" / "store.zarr" / "fit_icp_2").is_dir()


def test_every_sub_package_is_listed_in_pyproject():
    """The root is mapped to `totalcapture` with an explicit package list: a new folder must be added to it."""
    import tomllib

    listed = set(tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    on_disk = {"totalcapture"} | {
        "totalcapture." + ".".join(p.parent.relative_to(REPO).parts)
        for top in ("schemas", "tasks", "pipeline")
        for p in (REPO / top).rglob("__init__.py")
    }
    assert listed == on_disk, (
        f"pyproject.toml packages: missing {sorted(on_disk - listed)}, stale {sorted(listed - on_disk)}"
    )
