"""The report's interactive 3D viewer of exported `.glb` files: three.js (bundled, no network), every person's mesh in
its person's colour (`tasks.viz.overlay.PERSON_PALETTE`, slot k, as the overlays), the stage's 3D keypoints and
bones over them (a checkbox shows or hides them), play / pause, a frame slider, orbit controls. Without a `.glb` it
shows the keypoints alone. It opens from disk (file://) and from a static web server: the page loads classic
scripts next to it, `viewer/viewer.js` (three.js + the viewer, built from `viewer_assets/viewer_src.js` by
`.ci/web-deps.sh --build-viewer`), `viewer/model.js` (the .glb files as base64) and `viewer/keypoints.js`,
because browsers refuse ES modules and fetch() from file:// pages.

Why vendored: the bundle (three.js from the npm package `three`, MIT licence in `viewer_assets/THREE_LICENSE`)
ships as package data, so `pip install totalcapture` writes working reports with no node, npm or network; the
npm packages are only needed to rebuild it.

The page's URL hash sets the viewer's start (for tests and links): `#paused` (no autoplay), `nokeypoints` (the
keypoints hidden), `frame=N` (start at the N-th frame of the slider).
"""

from __future__ import annotations

import base64
import html
import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from totalcapture import resource_path

ASSETS = resource_path("pipeline", "report", "viewer_assets")
BUNDLE = "viewer.bundle.js"
THREE_VERSION = "0.187.0"
"""The npm `three` version the vendored bundle was built from (checked by the tests when npm packages exist)."""

VIEW = {"width": 960, "height": 540, "fov": 35.0, "margin": 1.25, "background": "#f4f4f4"}
"""Canvas size (px), vertical field of view (degrees), framing margin and background of the viewer. The camera
starts on +z (glTF y-up) at the centre of the first frame's people's box, at the distance that fits `margin` times
the box's height (or width / aspect) in view, plus half its depth."""


@dataclass(frozen=True)
class ViewerModel:
    """One person's exported `.glb`, its colour (RGB 0-255; None: the file's own material) and legend label."""

    glb: Path
    color: tuple[int, int, int] | None = None
    label: str = ""


@dataclass(frozen=True)
class ViewerKeypoints:
    """3D keypoints shown over the meshes: `frames` (F,) frame numbers, `points` (F, person, keypoint, 3) metres in
    the capture's world frame (NaN = missing), one colour and label per person, `bones` (bone, 2) keypoint
    indices joined by lines."""

    frames: np.ndarray
    points: np.ndarray
    colors: tuple[tuple[int, int, int], ...]
    labels: tuple[str, ...]
    bones: np.ndarray
    fps: float = 30.0


def write_viewer(
    report_dir: str | Path,
    glb: str | Path | None = None,
    autoplay: bool = True,
    *,
    models: list[ViewerModel] | None = None,
    keypoints: ViewerKeypoints | None = None,
) -> str:
    """Copy the viewer and the models (`models`, or the one `glb`) next to `report_dir/index.html`; returns the
    HTML of the viewer section ('' when there is neither a model nor keypoints)."""
    from totalcapture.pipeline.io.params import WORLD_TO_YUP

    report_dir = Path(report_dir)
    models = list(models or ([] if glb is None else [ViewerModel(Path(glb))]))
    for m in models:
        if not Path(m.glb).is_file():
            raise FileNotFoundError(
                f"{m.glb}: no exported .glb to show (export with `totalcapture export WORK --format glb`)"
            )
    if not models and keypoints is None:
        return ""
    out = report_dir / "viewer"
    out.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(ASSETS / BUNDLE, out / "viewer.js")
    shutil.copyfile(ASSETS / "THREE_LICENSE", out / "THREE_LICENSE")
    entries = [
        {
            "label": m.label,
            "color": None if m.color is None else list(m.color),
            "glbBase64": base64.b64encode(Path(m.glb).read_bytes()).decode(),
        }
        for m in models
    ]
    (out / "model.js").write_text("window.TC_VIEWER_MODELS = " + json.dumps(entries) + ";\n")
    kp = None
    if keypoints is not None:
        yup = np.asarray(keypoints.points, np.float64) @ WORLD_TO_YUP.T  # (F, person, keypoint, 3)
        kp = {
            "frames": [int(f) for f in keypoints.frames],
            "fps": float(keypoints.fps),
            "bones": np.asarray(keypoints.bones, np.int64).tolist(),
            "persons": [
                {
                    "label": label,
                    "color": list(color),
                    "data": base64.b64encode(np.ascontiguousarray(yup[:, k], "<f4").tobytes()).decode(),
                }
                for k, (color, label) in enumerate(zip(keypoints.colors, keypoints.labels))
            ],
        }
    (out / "keypoints.js").write_text("window.TC_VIEWER_KEYPOINTS = " + json.dumps(kp) + ";\n")
    opts = {**VIEW, "autoplay": autoplay}
    legend = "".join(
        f"<span class='person'><span class='swatch' style='background:rgb{tuple(m.color)}'></span>"
        f"{html.escape(m.label)}</span>"
        for m in models
        if m.color is not None and m.label
    )
    if not models and keypoints is not None:
        legend = "".join(
            f"<span class='person'><span class='swatch' style='background:rgb{tuple(c)}'></span>"
            f"{html.escape(label)}</span>"
            for c, label in zip(keypoints.colors, keypoints.labels)
        )
    names = ", ".join(html.escape(Path(m.glb).name) for m in models) or "no exported .glb: keypoints only"
    toggle = (
        "<label><input id='tc-keypoints' type='checkbox' checked> keypoints and bones</label>" if kp is not None else ""
    )
    with_kp = ", with the stage's keypoints and bones" if kp is not None else ""
    return f"""<section id="viewer"><h2>3D viewer</h2>
<p class="caption">The fitted people in 3D ({names}), each in its person's colour{with_kp}: play, pause or pick a
frame with the slider; drag to orbit, scroll to zoom.</p>
<div id="tc-viewer" style="width:{VIEW["width"]}px;height:{VIEW["height"]}px"></div>
<div class="controls"><button id="tc-play">play</button> <input id="tc-slider" type="range" min="0" max="0" value="0"
 style="width:480px" aria-label="frame"> <span id="tc-frame"></span> {toggle}</div>
<p class="legend">{legend}</p>
<p id="tc-status">the viewer needs JavaScript and WebGL</p>
<script src="viewer/model.js"></script>
<script src="viewer/keypoints.js"></script>
<script src="viewer/viewer.js"></script>
<script>
(function () {{
  var o = {json.dumps(opts)};
  var hash = location.hash;
  if (hash.indexOf("paused") >= 0) o.autoplay = false;
  var toggle = document.getElementById("tc-keypoints");
  if (toggle && hash.indexOf("nokeypoints") >= 0) toggle.checked = false;
  TCViewer.start(Object.assign(o, {{
    canvasParent: document.getElementById("tc-viewer"), status: document.getElementById("tc-status"),
    slider: document.getElementById("tc-slider"), play: document.getElementById("tc-play"),
    label: document.getElementById("tc-frame"), keypointsToggle: toggle,
    models: window.TC_VIEWER_MODELS, keypoints: window.TC_VIEWER_KEYPOINTS}}));
  var m = /frame=(\\d+)/.exec(hash);
  if (m) {{
    var s = document.getElementById("tc-slider");
    var go = function () {{
      if (document.body.dataset.viewer !== "ready") return setTimeout(go, 20);
      s.value = m[1]; s.dispatchEvent(new Event("input"));
    }};
    go();
  }}
}})();
</script></section>"""
