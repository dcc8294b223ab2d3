"""The report people look at (issue 29): `WORK/report/index.html` after a run, an export and an evaluation, as the
demo writes it. Its structure (a judged summary at the top, HTML tables with units, figures with captions, a
section per camera, the run as tables, one self-contained folder), and the page in headless Chromium from disk and
from a static web server: no console error, the viewer draws the person in its colour and its keypoints (the
checkbox hides them), and a screenshot (`TC_REPORT_SCREENSHOT=docs/report_screenshot.png` keeps one)."""

from __future__ import annotations

import functools
import html.parser
import http.server
import json
import logging
import os
import re
import shutil
import subprocess
import threading
from pathlib import Path

import numpy as np
import pytest
from totalcapture.pipeline.engine import runner
from totalcapture.pipeline.engine.store import ArtifactStore
from totalcapture.pipeline.report.html import (
    AMBER,
    GREEN,
    RED,
    THRESHOLD_BY_KEY,
    THRESHOLDS,
    Threshold,
    summary_rows,
    verdict,
    write_html_report,
)
from totalcapture.pipeline.report.viewer import VIEW
from totalcapture.pipeline.sim.simulate import simulate
from totalcapture.schemas.simulation import SimulationConfig
from totalcapture.tasks.viz.overlay import PERSON_PALETTE

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
FLAGS = [
    "--headless",
    "--no-sandbox",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--hide-scrollbars",
    "--disable-gpu-sandbox",
    "--no-first-run",
    "--virtual-time-budget=8000",
    "--enable-logging=stderr",
    "--v=0",
]
SIM = SimulationConfig(frames=6, views=4, eval_views=1, width=320, height=180, seed=3)
STAGE = "fit_keypoints"


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    """A simulated 6-frame, 4 + 1 camera sequence run through fit_keypoints and uncertainty, exported as glb,
    evaluated against its ground truth, with the demo's overlays and the camera sheets (seconds)."""
    from totalcapture.pipeline.report.camera_sheets import write_camera_sheets
    from totalcapture.pipeline.report.evaluate import evaluate, write_report
    from totalcapture.pipeline.report.overlays import write_index, write_overlays

    root = tmp_path_factory.mktemp("report")
    seq = simulate(root / "seq", SIM, scheduler="synchronous", progress=False)
    work = root / "work"
    assert runner.run_pipeline(seq, str(work), scheduler="synchronous", until="uncertainty", progress=False).ok
    result = runner.run_pipeline(seq, str(work), scheduler="synchronous", until=STAGE, progress=False)
    assert result.ok
    runner.export_stage(str(work), STAGE, mesh_format="glb", force=True)
    evaluation = evaluate(str(work))
    report_dir = work / "report"
    write_report(evaluation, report_dir)
    overlays = write_overlays(str(work), seq, STAGE, report_dir)
    sheets = write_camera_sheets(str(work), seq, STAGE, report_dir, frames_per_camera=2)
    index = write_index(report_dir, evaluation, overlays, runner.format_summary(result), sheets=sheets)
    return seq, work, index, evaluation


class _Page(html.parser.HTMLParser):
    """The page's tags: (tag, attrs, text inside) of tables, headers, figures, links, scripts."""

    def __init__(self):
        super().__init__()
        self.tags: list[tuple[str, dict]] = []
        self.stack: list[str] = []
        self.text: dict[str, list[str]] = {}

    def handle_starttag(self, tag, attrs):
        self.tags.append((tag, dict(attrs)))
        self.stack.append(tag)

    def handle_endtag(self, tag):
        while self.stack and self.stack.pop() != tag:
            pass

    def handle_data(self, data):
        for tag in set(self.stack):
            self.text.setdefault(tag, []).append(data)


def _parse(index: Path) -> _Page:
    page = _Page()
    page.feed(index.read_text(encoding="utf-8"))
    return page


def test_the_page_is_a_judged_summary_then_tables_figures_cameras_and_the_run(report):
    seq, work, index, evaluation = report
    text = index.read_text(encoding="utf-8")
    page = _parse(index)
    sections = ("summary", "viewer", "tables", "figures", "cameras", "run", "thresholds")
    order = [re.search(f"id=['\"]{s}['\"]", text).start() for s in sections]
    assert order == sorted(order), "the sections' order"
    # the verdict and the summary: every stage, judged figures
    assert re.search(r"<div class='verdict (green|amber|red)'>", text)
    summary = text[text.index("<table class='sortable summary'>") : text.index("</table>", text.index("summary'>"))]
    for stage in ("triangulate", "fit_torso", STAGE):
        assert re.search(f">{stage} <span class='(green|amber|red)' title='worst figure: ", summary), stage
    assert len(re.findall(r"<td class='n (green|amber|red)'", summary)) >= 3 * 8
    for header in (
        "failed (%)",
        "cover. body (%)",
        "reproj. body (px)",
        "bone CV (%)",
        "jitter body (mm/frame²)",
        "error body (mm)",
        "surface error (mm)",
        "σ body (mm)",
        "error/σ body (ratio)",
        "silh. IoU",
    ):
        assert header in summary, header
    # the thresholds are in the page, each with its rule
    for t in THRESHOLDS:
        assert f">{t.label}</th>" in text and t.rule().replace(">", "&gt;") in text.replace("&#x27;", "'")
    # real tables, no fixed-width text but the run summary as printed (folded)
    assert "<pre>" not in text.replace("<details><summary>as printed by the command</summary><pre>", "")
    heads = " ".join(page.text.get("th", []))
    for unit in ("(mm)", "(px)", "(%)", "(mm/frame²)", "(frames)", "(ratio)", "(s)"):
        assert unit in heads, unit
    assert "cached (frames)" in heads and "instance key" in heads  # the run as a table
    # figures: each with a caption; camera sections with the camera's name and role
    figures = [
        a["src"] for t, a in page.tags if t == "img" and a["src"].startswith("figures/") and "overlay" not in a["src"]
    ]
    assert {Path(f).name for f in figures} >= {"errors_per_frame.png", "acceleration_per_frame.png", "bone_cv.png"}
    assert text.count("<figcaption>") >= len(figures)
    from totalcapture.pipeline.io.panoptic import discover_sequence

    rig = discover_sequence(seq).rig
    for cam in rig.fit_cameras:
        assert f"<h3>Camera {cam} <span class='role'>fitting camera</span></h3>" in text
    for cam in rig.eval_cameras:
        assert f"<h3>Camera {cam} <span class='role'>held-out camera</span></h3>" in text
        assert "silhouette IoU" in text[text.index(f"<h3>Camera {cam} ") :][:2000]
    # self-contained: every local file it names is in the folder, nothing from the network
    for _, attrs in page.tags:
        for key in ("src", "href"):
            ref = attrs.get(key)
            if ref and not ref.startswith("#"):
                assert not re.match(r"[a-z]+:", ref), ref
                assert (index.parent / ref).is_file(), ref


def test_the_page_in_chromium_from_disk(report, tmp_path):
    import cv2

    if CHROMIUM is None:
        pytest.skip("Debian's chromium is not installed (apt-get install chromium; .ci/web-deps.sh does it)")
    _, _, index, _ = report
    url = index.as_uri() + "#paused"
    dom = _chromium("--dump-dom", url)
    assert 'data-viewer="ready"' in dom.stdout, dom.stderr[-3000:]
    assert 'data-errors="0"' in dom.stdout, dom.stdout[:3000]
    assert not _console_errors(dom.stderr), _console_errors(dom.stderr)
    shot = tmp_path / "report.png"
    _chromium(f"--screenshot={shot}", "--window-size=1280,1500", url)
    img = cv2.imread(str(shot))[:, :, ::-1].astype(int)
    canvas = _canvas(img)
    drawn = np.abs(canvas - _background()).max(axis=2) > 2
    assert drawn.mean() > 0.01, drawn.mean()  # the viewer draws the person
    person = canvas[drawn].mean(axis=0)
    assert person[2] > person[0] + 20, person  # in the first person's colour (blue: PERSON_PALETTE[0])
    hidden = tmp_path / "no_keypoints.png"
    _chromium(f"--screenshot={hidden}", "--window-size=1280,1500", index.as_uri() + "#paused,nokeypoints")
    without = _canvas(cv2.imread(str(hidden))[:, :, ::-1].astype(int))
    changed = np.abs(without - canvas).max(axis=2) > 40
    assert 20 < changed.sum() < 0.05 * changed.size, changed.sum()  # the keypoints and bones, and only they
    keep = os.environ.get("TC_REPORT_SCREENSHOT")
    if keep:
        _chromium(f"--screenshot={keep}", "--window-size=1280,1320", url)


def test_the_page_from_a_static_web_server(report):
    if CHROMIUM is None:
        pytest.skip("Debian's chromium is not installed (apt-get install chromium; .ci/web-deps.sh does it)")
    _, _, index, _ = report
    handler = functools.partial(_QuietHandler, directory=str(index.parent))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        dom = _chromium("--dump-dom", f"http://127.0.0.1:{server.server_address[1]}/index.html#paused")
    finally:
        server.shutdown()
        thread.join(5)
    assert 'data-viewer="ready"' in dom.stdout and 'data-errors="0"' in dom.stdout, dom.stderr[-3000:]
    assert not _console_errors(dom.stderr), _console_errors(dom.stderr)


def test_the_report_recomputes_a_damaged_frame_it_shows(report, tmp_path, caplog):
    seq, work, _, evaluation = report
    copy = tmp_path / "work"
    shutil.copytree(work, copy)
    (inst,) = ArtifactStore(str(copy / "store.zarr"), create=False).instances(STAGE)
    chunk = copy / "store.zarr" / inst._chunk_key("keypoints", inst._array("keypoints"), 2)
    chunk.write_bytes(chunk.read_bytes()[:-3])
    with caplog.at_level(logging.WARNING):
        index = write_html_report(copy / "report", evaluation, work=copy)
    assert f"{STAGE}/{inst.key}: frame 2: damaged chunk (keypoints: " in caplog.text
    assert "recomputed frame 2 from its inputs in the store" in caplog.text
    kp = json.loads((index.parent / "viewer" / "keypoints.js").read_text().split("=", 1)[1].rstrip(";\n"))
    assert kp["frames"] == list(range(SIM.frames))


def test_several_people_are_drawn_each_in_its_colour(tmp_path):
    """Two exported people (person_0/, person_1/ as `export` writes them with several slots), side by side: the
    viewer draws both, the first in PERSON_PALETTE[0] (blue), the second in PERSON_PALETTE[1] (orange)."""
    import cv2
    from export_fixtures import synthetic_motion
    from totalcapture.pipeline.io.export_gltf import write_glb
    from totalcapture.pipeline.io.models import default_frankenstein
    from totalcapture.pipeline.io.params import Motion

    if CHROMIUM is None:
        pytest.skip("Debian's chromium is not installed (apt-get install chromium; .ci/web-deps.sh does it)")
    first = synthetic_motion(default_frankenstein().model, n_frames=2)
    params = first.params.copy()
    params[:, first.model.param_slices["translation"].start] += 0.9  # 0.9 m to the right
    second = Motion(first.model, first.frames, params, first.fps, first.model_config)
    work = tmp_path / "work"
    for k, motion in enumerate((first, second)):
        write_glb(work / "results" / "fit_icp_2" / f"person_{k}" / "fit_icp_2.glb", motion)
    index = write_html_report(work / "report", None, work=work, overlays={"stage": "fit_icp_2"})
    models = json.loads((index.parent / "viewer" / "model.js").read_text().split("=", 1)[1].rstrip(";\n"))
    assert [m["color"] for m in models] == [list(PERSON_PALETTE[0]), list(PERSON_PALETTE[1])]
    assert "person slot 0" in index.read_text() and "person slot 1" in index.read_text()  # the legend
    shot = tmp_path / "two.png"
    _chromium(f"--screenshot={shot}", "--window-size=1280,1300", index.as_uri() + "#paused")
    canvas = _canvas(cv2.imread(str(shot))[:, :, ::-1].astype(int))
    blue = (canvas[..., 2] > canvas[..., 0] + 40).sum()
    orange = (canvas[..., 0] > canvas[..., 2] + 40).sum()
    assert blue > 2000 and orange > 2000, (blue, orange)
    left = np.flatnonzero((canvas[..., 2] > canvas[..., 0] + 40).any(axis=0)).mean()
    right = np.flatnonzero((canvas[..., 0] > canvas[..., 2] + 40).any(axis=0)).mean()
    assert left < right  # the first person on the left, the second (shifted right) on the right


# ------------------------------------------------------------------------------------------------ judgements
def test_docs_report_md_lists_the_thresholds_the_code_judges_by():
    from totalcapture.pipeline.report.html import unit_name

    doc = (Path(__file__).resolve().parents[3] / "docs" / "report.md").read_text(encoding="utf-8")
    for t in THRESHOLDS:
        assert f"| {t.label} | {unit_name(t)} | {t.rule()} | {t.why} |" in doc, t.key


def test_thresholds_judge_both_ways_and_by_frame_rate():
    low = Threshold("x", "x", "mm", 10, 20, "")
    assert [low.judge(v) for v in (5, 10, 15, 25, float("nan"))] == [GREEN, GREEN, AMBER, RED, None]
    high = Threshold("c", "c", "%", 95, 80, "", higher=True)
    assert [high.judge(v) for v in (99, 90, 50)] == [GREEN, AMBER, RED]
    band = Threshold("r", "r", "", 1.5, 2.0, "", band=True)
    assert [band.judge(v) for v in (1.0, 0.7, 1.8, 0.45, 3.0, 0.0)] == [GREEN, GREEN, AMBER, RED, RED, RED]
    jitter = Threshold("j", "j", "mm/frame²", 3, 10, "", per_frame2=True)
    assert jitter.judge(2.0) == GREEN and jitter.judge(2.0, fps=60) == AMBER  # the same mm/frame² is faster at 60
    assert low.rule() == "green ≤ 10 mm, amber ≤ 20 mm, red above"
    assert high.rule() == "green ≥ 95%, amber ≥ 80%, red below"


def test_the_verdict_is_the_last_stages_worst_figure():
    evaluation = {
        "triangulate": {"frames": 10, "failed_frames": 0, "coverage_body": 1.0, "reproj_body_px": 2.0, "fps": 30},
        "fit_keypoints": {"frames": 9, "failed_frames": 1, "coverage_body": 0.9, "reproj_body_px": 30.0, "fps": 30},
        "gt": {"frames": 10, "jitter_body_mm": 0.1},
    }
    rows = summary_rows(evaluation)
    assert [r["label"] for r in rows] == ["triangulate", "fit_keypoints"]  # the ground truth's row is not judged
    assert rows[1]["values"]["failed_pct"] == 10.0 and rows[1]["values"]["coverage_body_pct"] == 90.0
    v = verdict(rows, ("triangulate", "fit_keypoints"))
    assert v["stage"] == "fit_keypoints" and v["colour"] == RED
    assert [(key, c) for _, key, c in v["problems"]] == [
        ("failed_pct", RED),
        ("reproj_body_px", RED),
        ("coverage_body_pct", AMBER),
    ]
    people = {
        "triangulate": {
            "frames": 10,
            "persons": [
                {"person": 0, "slot": 1, "frames": 10, "failed_frames": 0, "identity_switches": 0},
                {"person": 1, "slot": 0, "frames": 10, "failed_frames": 0, "identity_switches": 3},
            ],
        }
    }
    rows = summary_rows(people)
    assert [r["label"] for r in rows] == ["triangulate · person 0, slot 1", "triangulate · person 1, slot 0"]
    assert rows[1]["judged"]["identity_switch_pct"] == RED and rows[0]["slot"] == 1


# ------------------------------------------------------------------------------------------------ helpers
class _QuietHandler(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *args):
        pass


def _chromium(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([CHROMIUM, *FLAGS, *args], capture_output=True, text=True, timeout=120, check=False)


def _console_errors(stderr: str) -> list[str]:
    """Console messages of the page at warning level or above (Chromium logs them as CONSOLE lines)."""
    return [line for line in stderr.splitlines() if "CONSOLE" in line and ("ERROR" in line or "Uncaught" in line)]


def _background() -> np.ndarray:
    return np.array([int(VIEW["background"][i : i + 2], 16) for i in (1, 3, 5)])


def _canvas(img: np.ndarray) -> np.ndarray:
    """The viewer's canvas in a screenshot: the block of background-coloured rows and columns of its size."""
    is_bg = np.abs(img - _background()).max(axis=2) <= 2
    rows = np.flatnonzero(is_bg.sum(axis=1) > VIEW["width"] // 3)
    cols = np.flatnonzero(is_bg.sum(axis=0) > 50)
    top, left = rows[0], cols[0]
    assert rows[-1] - top + 1 == VIEW["height"] and cols[-1] - left + 1 == VIEW["width"], (top, left)
    return img[top : top + VIEW["height"], left : left + VIEW["width"]]


def test_person_palette_is_what_the_viewer_colours():
    assert tuple(PERSON_PALETTE[0]) == (80, 170, 255)  # blue: the assertion on the screenshot above relies on it


def test_pixel_figures_are_judged_at_1080_rows():
    """Known answer: 6 px from 540-row images is 12 px at 1080 (amber), 12 px from 2160 rows is 6 px (green); the
    summary takes the evaluation's image height, and a figure without one is judged as it is."""
    rep = THRESHOLD_BY_KEY["reproj_body_px"]
    assert rep.judge(6.0) == GREEN and rep.judge(6.0, image_height=540) == AMBER
    assert rep.judge(12.0, image_height=2160) == GREEN and rep.judge(12.0) == AMBER
    assert THRESHOLD_BY_KEY["body_mm"].judge(15.0, image_height=540) == GREEN  # not a pixel figure
    evaluation = {"fit_keypoints": {"frames": 4, "failed_frames": 0, "reproj_body_px": 6.0, "fps": 30}}
    assert summary_rows(evaluation)[0]["judged"]["reproj_body_px"] == GREEN
    evaluation["fit_keypoints"]["image_height_px"] = 540.0
    assert summary_rows(evaluation)[0]["judged"]["reproj_body_px"] == AMBER
