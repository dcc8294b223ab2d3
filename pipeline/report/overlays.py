"""`WORK/report/`: fitted meshes over input frames for two cameras, silhouette IoU on held-out views; index.html
(`html.write_html_report`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from totalcapture.pipeline.engine.runner import ArtifactStore, latest_instance, read_output, store_location
from totalcapture.pipeline.engine.store import DONE
from totalcapture.pipeline.io import layout
from totalcapture.pipeline.io.panoptic import discover_sequence, image_path, read_image


def _read_mask(seq: Path, cam: str, frame: int) -> np.ndarray | None:
    import cv2

    path = layout.gt_mask_file(seq, cam, frame)
    if not path.exists():
        return None
    m = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    return None if m is None else m > 127


def write_overlays(
    work: str, seq: str | Path, stage: str, report_dir: str | Path, n_cameras: int = 2, frame: int | None = None
) -> dict:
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
    result: dict = {"stage": stage, "frame": int(frames[pick]), "images": [], "cameras": [], "silhouette_iou": {}}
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
        result["cameras"].append(cam)
        ious = []
        for i in done:
            gm = _read_mask(seq, cam, int(frames[i]))
            if gm is not None:
                ious.append(iou(silhouette(read_output(inst, "vertices", int(i)).astype(np.float64), camera), gm))
        if ious:
            result["silhouette_iou"][cam] = float(np.mean(ious))
    return result


def write_index(
    report_dir: str | Path,
    evaluation: dict | None,
    overlays: dict,
    summary_text: str,
    glb: str | Path | None = None,
    sheets: dict | None = None,
    work: str | Path | None = None,
) -> Path:
    """REPORT/index.html (`html.write_html_report`: the verdict and summary, the 3D viewer of `glb` (default: the
    exported `WORK/results/<stage>/<stage>.glb` of the overlays' (else the sheets') stage, or every
    `person_<k>/<stage>.glb`), the tables, figures, cameras and the run). `summary_text`: the run summary as the
    command printed it; work: default REPORT's parent."""
    from totalcapture.pipeline.report.html import write_html_report

    return write_html_report(
        report_dir, evaluation, work=work, overlays=overlays, sheets=sheets, glb=glb, summary_text=summary_text
    )
