"""The report's 3D viewer in a real browser: headless Chromium opens index.html from disk, the model loads, and the
canvas shows the person (pixels differ from the background inside the projected box of the exported mesh)."""

import re
import shutil
import subprocess

import numpy as np
import pytest
from export_fixtures import synthetic_motion
from totalcapture.pipeline.io.export_gltf import write_glb
from totalcapture.pipeline.io.models import default_frankenstein
from totalcapture.pipeline.io.params import WORLD_TO_YUP
from totalcapture.pipeline.report.overlays import write_index
from totalcapture.pipeline.report.viewer import VIEW
from totalcapture.tasks.models.lbs import forward

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
FLAGS = [
    "--headless",
    "--no-sandbox",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--hide-scrollbars",
    "--disable-gpu-sandbox",
    "--no-first-run",
    "--virtual-time-budget=6000",
]


def _person_box(verts_yup: np.ndarray) -> tuple[float, float, float, float]:
    """(x0, y0, x1, y1) canvas pixels of the mesh, projected as the viewer's camera does (see `VIEW`)."""
    lo, hi = verts_yup.min(axis=0), verts_yup.max(axis=0)
    centre, size = (lo + hi) / 2, hi - lo
    w, h = VIEW["width"], VIEW["height"]
    aspect, half = w / h, np.tan(np.radians(VIEW["fov"]) / 2)
    dist = VIEW["margin"] * 0.5 * max(size[1], size[0] / aspect) / half + size[2] / 2
    depth = centre[2] + dist - verts_yup[:, 2]
    x = (verts_yup[:, 0] - centre[0]) / (depth * half * aspect)
    y = (verts_yup[:, 1] - centre[1]) / (depth * half)
    px, py = (x + 1) / 2 * w, (1 - y) / 2 * h
    return px.min(), py.min(), px.max(), py.max()


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    if CHROMIUM is None:
        pytest.skip("Debian's chromium is not installed (apt-get install chromium; .ci/web-deps.sh does it)")
    work = tmp_path_factory.mktemp("viewer_work")
    motion = synthetic_motion(default_frankenstein().model, n_frames=2)
    glb = write_glb(work / "results" / "fit_icp_2" / "fit_icp_2.glb", motion).path
    index = write_index(
        work / "report", None, {"stage": "fit_icp_2", "frame": 10, "images": [], "silhouette_iou": {}}, "run summary"
    )
    verts = forward(motion.model, motion.params[0]).verts @ WORLD_TO_YUP.T
    return index, glb, verts


def _chromium(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([CHROMIUM, *FLAGS, *args], capture_output=True, text=True, timeout=120, check=False)


def test_report_embeds_the_viewer_with_no_network(report):
    index, glb, _ = report
    page = index.read_text()
    assert "viewer/viewer.js" in page and "tc-slider" in page and "tc-play" in page
    assert not re.search(r"(src|href)=['\"]https?://", page)
    assert (index.parent / "viewer" / "THREE_LICENSE").is_file()


def test_chromium_shows_the_person(report, tmp_path):
    import cv2

    index, _, verts = report
    url = index.as_uri() + "#paused"
    dom = _chromium("--dump-dom", url)
    assert 'data-viewer="ready"' in dom.stdout, (dom.stdout[-2000:], dom.stderr[-2000:])
    shot = tmp_path / "shot.png"
    run = _chromium(f"--screenshot={shot}", "--window-size=1100,1000", url)
    assert shot.is_file(), run.stderr[-2000:]
    img = cv2.imread(str(shot))[:, :, ::-1].astype(int)
    background = np.array([int(VIEW["background"][i : i + 2], 16) for i in (1, 3, 5)])
    # the canvas: the largest block of background-coloured pixels
    is_bg = np.abs(img - background).max(axis=2) <= 2
    rows, cols = np.flatnonzero(is_bg.sum(axis=1) > VIEW["width"] // 3), np.flatnonzero(is_bg.sum(axis=0) > 50)
    top, left = rows[0], cols[0]
    assert rows[-1] - top + 1 == VIEW["height"] and cols[-1] - left + 1 == VIEW["width"]
    x0, y0, x1, y1 = _person_box(verts)
    inside = ~is_bg[top + int(y0) + 2 : top + int(y1) - 1, left + int(x0) + 2 : left + int(x1) - 1]
    assert inside.mean() > 0.15, inside.mean()  # the body fills a good part of its box
    canvas = ~is_bg[top : top + VIEW["height"], left : left + VIEW["width"]]
    outside = canvas.copy()
    outside[max(int(y0) - 6, 0) : int(y1) + 6, max(int(x0) - 6, 0) : int(x1) + 6] = False
    assert outside.mean() < 0.002, outside.mean()  # and nothing is drawn away from it


def test_vendored_bundle_is_the_pinned_three():
    """The bundle ships with three.js's licence; when the npm package is installed it is the pinned version."""
    import json
    from pathlib import Path

    from totalcapture.pipeline.report.viewer import ASSETS, BUNDLE, THREE_VERSION

    bundle = (ASSETS / BUNDLE).read_text()
    assert "Three.js Authors" in bundle and "SPDX-License-Identifier: MIT" in bundle and "TCViewer" in bundle
    assert "MIT License" in (ASSETS / "THREE_LICENSE").read_text()
    installed = Path(__file__).resolve().parents[3] / ".cache" / "node" / "node_modules" / "three" / "package.json"
    if installed.is_file():
        assert json.loads(installed.read_text())["version"] == THREE_VERSION
