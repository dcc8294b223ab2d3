"""The report's interactive 3D viewer of an exported `.glb`: three.js (bundled, no network), play / pause, a frame
slider, orbit controls. It opens from disk (file://): the page loads two classic scripts next to it,
`viewer/viewer.js` (three.js + the viewer, built from `viewer_assets/viewer_src.js` by
`.ci/web-deps.sh --build-viewer`) and `viewer/model.js` (the .glb as base64), because browsers refuse ES modules
and fetch() from file:// pages.

Why vendored: the bundle (three.js from the npm package `three`, MIT licence in `viewer_assets/THREE_LICENSE`)
ships as package data, so `pip install totalcapture` writes working reports with no node, npm or network; the
npm packages are only needed to rebuild it.
"""

from __future__ import annotations

import base64
import html
import json
import shutil
from pathlib import Path

from totalcapture import resource_path

ASSETS = resource_path("pipeline", "report", "viewer_assets")
BUNDLE = "viewer.bundle.js"
THREE_VERSION = "0.187.0"
"""The npm `three` version the vendored bundle was built from (checked by the tests when npm packages exist)."""

VIEW = {"width": 960, "height": 540, "fov": 35.0, "margin": 1.25, "background": "#f4f4f4"}
"""Canvas size (px), vertical field of view (degrees), framing margin and background of the viewer. The camera
starts on +z (glTF y-up) at the centre of the frame-0 person's box, at the distance that fits `margin` times the
box's height (or width / aspect) in view, plus half its depth."""


def write_viewer(report_dir: str | Path, glb: str | Path, autoplay: bool = True) -> str:
    """Copy the viewer and the model next to `report_dir/index.html`; returns the HTML of the viewer section."""
    report_dir, glb = Path(report_dir), Path(glb)
    if not glb.is_file():
        raise FileNotFoundError(
            f"{glb}: no exported .glb to show (export with `totalcapture export WORK --format glb`)"
        )
    out = report_dir / "viewer"
    out.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(ASSETS / BUNDLE, out / "viewer.js")
    shutil.copyfile(ASSETS / "THREE_LICENSE", out / "THREE_LICENSE")
    (out / "model.js").write_text("window.TC_VIEWER_MODEL = " + json.dumps(base64.b64encode(glb.read_bytes()).decode())
                                  + ";\n")  # fmt: skip
    opts = {**VIEW, "autoplay": autoplay}
    return f"""<h2>3D viewer ({html.escape(glb.name)})</h2>
<div id="tc-viewer" style="width:{VIEW["width"]}px;height:{VIEW["height"]}px"></div>
<div><button id="tc-play">play</button> <input id="tc-slider" type="range" min="0" max="0" value="0"
 style="width:600px"> <span id="tc-frame"></span></div>
<p id="tc-status">the viewer needs JavaScript and WebGL</p>
<script src="viewer/model.js"></script>
<script src="viewer/viewer.js"></script>
<script>
(function () {{
  var o = {json.dumps(opts)};
  if (location.hash.indexOf("paused") >= 0) o.autoplay = false;
  TCViewer.start(Object.assign(o, {{
    canvasParent: document.getElementById("tc-viewer"), status: document.getElementById("tc-status"),
    slider: document.getElementById("tc-slider"), play: document.getElementById("tc-play"),
    label: document.getElementById("tc-frame"), glbBase64: window.TC_VIEWER_MODEL}}));
}})();
</script>"""
