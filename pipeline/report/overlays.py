"""`WORK/report/`: fitted meshes over input frames for two cameras, silhouette IoU on held-out views, index.html."""

from __future__ import annotations

import html
import json
from pathlib import Path

import numpy as np
from totalcapture.pipeline.engine.runner import ArtifactStore, latest_instance, read_output, store_location
from totalcapture.pipeline.engine.store import DONE
from totalcapture.pipeline.io.panoptic import discover_sequence, image_path, read_image


def _read_mask(seq: Path, cam: str, frame: int) -> np.ndarray | None:
    import cv2

    path = seq / "gt" / "masks" / cam / f"{cam}_{frame:08d}.png"
    if not path.exists():
        return None
    m = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    return None if m is None else m > 127


def write_overlays(work: str, seq: str | Path, stage: str, report_dir: str | Path, n_cameras: int = 2,
                   frame: int | None = None) -> dict:  # fmt: skip
    """Images of the fitted mesh over the input frames of `n_cameras` cameras (held-out ones first) and, where
    ground-truth masks exist, the silhouette IoU of every finished frame in those cameras. Several person slots:
    every person's mesh in its own colour (`tasks.viz.overlay.PERSON_PALETTE`, slot k), the IoU of their union;
    `persons` lists the slots shown with their colours."""
    import cv2
    from totalcapture.pipeline.io.models import model_of_config
    from totalcapture.tasks.viz.overlay import (
        PERSON_PALETTE,
        iou,
        mask_border,
        overlay,
        overlay_people,
        render_people,
        render_silhouette_and_shading,
    )

    seq = Path(seq)
    manifest = discover_sequence(seq)
    inst = latest_instance(ArtifactStore(store_location(work), create=False), stage)
    model, _ = model_of_config(inst.attrs["config"])
    done = np.flatnonzero(inst.status() == DONE)
    if done.size == 0:
        return {}
    frames = np.asarray(inst.frames)
    pick = int(done[len(done) // 2]) if frame is None else inst.frame_index(frame)
    cams = list(manifest.rig.eval_cameras) + [c for c in manifest.rig.fit_cameras if c not in manifest.rig.eval_cameras]
    cams = [c for c in cams if image_path(seq, c, int(frames[pick])) is not None][:n_cameras]
    out_dir = Path(report_dir) / "figures"
    out_dir.mkdir(parents=True, exist_ok=True)
    result: dict = {"stage": stage, "frame": int(frames[pick]), "images": [], "silhouette_iou": {}}
    people = read_output(inst, "vertices", pick).astype(np.float64)  # (person, vertex, 3)
    several = len(people) > 1
    if several:
        shown = np.flatnonzero(np.isfinite(people).all(axis=(1, 2)))
        result["persons"] = {int(k): list(PERSON_PALETTE[k % len(PERSON_PALETTE)]) for k in shown}

    def silhouette(verts_people: np.ndarray, camera) -> np.ndarray:
        if several:
            return render_people(verts_people, model.faces, camera)[0] >= 0
        return render_silhouette_and_shading(verts_people[0], model.faces, camera)[0]

    for cam in cams:
        camera = manifest.rig.arrays([cam])
        gt_mask = _read_mask(seq, cam, int(frames[pick]))
        outline = None if gt_mask is None else mask_border(gt_mask)
        image = read_image(seq, cam, int(frames[pick]))
        if several:
            label, shade = render_people(people, model.faces, camera)
            img = overlay_people(image, label, shade, outline=outline)
        else:
            mask, shade = render_silhouette_and_shading(people[0], model.faces, camera)
            img = overlay(image, mask, shade, outline=outline)
        path = out_dir / f"overlay_{stage}_{cam}_{int(frames[pick]):08d}.png"
        cv2.imwrite(str(path), img[:, :, ::-1])
        result["images"].append(str(path))
        ious = []
        for i in done:
            gm = _read_mask(seq, cam, int(frames[i]))
            if gm is not None:
                ious.append(iou(silhouette(read_output(inst, "vertices", int(i)).astype(np.float64), camera), gm))
        if ious:
            result["silhouette_iou"][cam] = float(np.mean(ious))
    return result


def write_index(report_dir: str | Path, evaluation: dict | None, overlays: dict, summary_text: str,
                glb: str | Path | None = None, sheets: dict | None = None) -> Path:  # fmt: skip
    """A small index.html linking the figures and tables, with the 3D viewer of `glb` (default: the exported
    `WORK/results/<stage>/<stage>.glb` of the overlays' (else the sheets') stage, else the first
    `person_<k>/<stage>.glb`, when it exists) and the per-camera sheets of `camera_sheets.write_camera_sheets` (`sheets`, its result)."""
    from totalcapture.pipeline.report.camera_sheets import sheets_html
    from totalcapture.pipeline.report.viewer import write_viewer

    report_dir = Path(report_dir)
    report_dir.mkdir(parents=True, exist_ok=True)
    parts = ["<html><head><meta charset='utf-8'><title>totalcapture report</title></head><body>",
             "<h1>totalcapture report</h1>", f"<h2>Run</h2><pre>{html.escape(summary_text)}</pre>"]  # fmt: skip
    stage = overlays.get("stage") or (sheets or {}).get("stage")
    if glb is None and stage:
        results = report_dir.parent / "results" / stage
        name = f"{stage}.glb"
        found = [results / name] + sorted(results.glob(f"person_*/{name}"))  # several people: the first person's
        glb = next((p for p in found if p.is_file()), None)
    if glb is not None:
        parts.append(write_viewer(report_dir, glb))
    if evaluation:
        from totalcapture.pipeline.report.evaluate import format_table

        parts.append(f"<h2>Accuracy</h2><pre>{html.escape(format_table(evaluation))}</pre>")
        figures = report_dir / "figures"
        for name, width in (("errors_per_frame.png", 800), ("acceleration_per_frame.png", 800), ("bone_cv.png", 640),
                            ("reprojection_per_camera.png", 800)):  # fmt: skip
            if (figures / name).is_file():  # the evaluation writes what its inputs allow (gt or not)
                parts.append(f"<img src='figures/{name}' width='{width}'>")
    if overlays.get("stage"):
        parts.append(f"<h2>Fitted mesh ({overlays['stage']}, frame {overlays['frame']})</h2>")
        if overlays.get("persons"):
            legend = ", ".join(f"<span style='color:rgb{tuple(c)}'>&#9632; person slot {k}</span>"
                               for k, c in overlays["persons"].items())  # fmt: skip
            parts.append(f"<p>{legend}</p>")
        if overlays["silhouette_iou"]:
            parts.append(f"<p>silhouette IoU on held-out views: {json.dumps(overlays['silhouette_iou'])}</p>")
        for p in overlays["images"]:
            parts.append(f"<img src='figures/{Path(p).name}' width='640'>")
    if sheets:
        parts.append(sheets_html(sheets))
    parts.append("</body></html>")
    path = report_dir / "index.html"
    path.write_text("\n".join(parts))
    return path
