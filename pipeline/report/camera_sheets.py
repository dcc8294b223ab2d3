"""`WORK/report/figures/cameras/`: the fitted mesh over a few frames of every camera's real image, one contact sheet
per camera (fitting and held-out cameras), and `WORK/report/camera_sheets.json` listing them.

The images come from the sequence's image folders or, decoded one frame at a time, from its videos
(`pipeline.io.panoptic.read_image`). Each tile is the image shrunk to `tile_width` px with the mesh ray-cast at that
size (the camera's intrinsics scaled, lens distortion kept), so the cost does not grow with the image size. A
camera whose images or video are missing or unreadable is left out with a log line; it never fails the report.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import numpy as np
from totalcapture.pipeline.engine.errors import FrameError, InputError
from totalcapture.pipeline.engine.runner import ArtifactStore, has_output, latest_instance, read_output, store_location
from totalcapture.pipeline.engine.store import DONE

log = logging.getLogger(__name__)

DEFAULT_FRAMES = 3
"""Frames per camera in the report's sheets (spread over the finished frames)."""
DEFAULT_TILE_WIDTH = 480
"""Width of one tile, pixels (images narrower than this are not enlarged)."""
SHEETS_JSON = "camera_sheets.json"


def spread_frames(done: np.ndarray, k: int) -> np.ndarray:
    """Up to `k` positions into the sorted finished positions `done` (n,), evenly spread from the first to the last."""
    done = np.asarray(done)
    if k <= 0 or done.size == 0:
        return done[:0]
    return np.unique(done[np.linspace(0, done.size - 1, min(k, done.size)).round().astype(np.int64)])


def mesh_stage(work: str, stages: tuple[str, ...], sequence: str | None = None) -> str | None:
    """The last of `stages` present in the store whose latest instance holds fitted `vertices`; None if none."""
    store = ArtifactStore(store_location(work), create=False)
    for stage in reversed(stages):
        if store.instances(stage) and has_output(latest_instance(store, stage, None, sequence), "vertices"):
            return stage
    return None


def write_camera_sheets(
    work: str,
    seq: str | Path | None,
    stage: str,
    report_dir: str | Path,
    frames_per_camera: int = DEFAULT_FRAMES,
    tile_width: int = DEFAULT_TILE_WIDTH,
    sequence: str | None = None,
) -> dict:
    """One PNG per camera: `frames_per_camera` tiles (the same frames for every camera, spread over `stage`'s
    finished frames), each the camera's image with every person's fitted mesh shaded over it in the person's colour
    (`tasks.viz.overlay.PERSON_PALETTE`), titled "camera (fit|eval) frame N".

    seq: the sequence folder (default: the one `stage` was run on). Returns, and writes to
    REPORT/camera_sheets.json: {"stage", "sequence", "frames", "tile_size" [w, h] of the largest tiles, "seconds",
    "sheets": [{"camera", "role", "path" (relative to REPORT), "frames", "tile_size"}], "skipped": {camera: why}};
    {} when the stage has no finished frame or no frame is asked for.
    """
    import cv2
    from totalcapture.pipeline.io.models import model_of_config
    from totalcapture.pipeline.io.panoptic import discover_sequence, read_image
    from totalcapture.tasks.viz.contact_sheet import tile_grid, titled
    from totalcapture.tasks.viz.overlay import overlay_people, render_people, scaled_camera

    started = time.perf_counter()
    report_dir = Path(report_dir)
    inst = latest_instance(ArtifactStore(store_location(work), create=False), stage, None, sequence)
    picks = spread_frames(np.flatnonzero(inst.status() == DONE), frames_per_camera)
    if picks.size == 0:
        return {}
    seq = Path(seq if seq is not None else inst.attrs.get("sequence", ""))
    frames = [int(f) for f in np.asarray(inst.frames)[picks]]
    result: dict = {"stage": stage, "sequence": str(seq), "frames": frames, "sheets": [], "skipped": {}}
    try:
        rig = discover_sequence(seq).rig
    except (InputError, OSError) as exc:
        log.warning("%s: cannot read the sequence's cameras (%s); no camera sheets", seq, exc)
        result["skipped"]["*"] = str(exc)
        return _finish(result, report_dir, started)
    model, _ = model_of_config(inst.attrs["config"])
    people = [read_output(inst, "vertices", int(i)).astype(np.float64) for i in picks]  # (person, vertex, 3) each
    out_dir = report_dir / "figures" / "cameras"
    out_dir.mkdir(parents=True, exist_ok=True)
    roles = {c: "eval" for c in rig.eval_cameras} | {c: "fit" for c in rig.fit_cameras if c not in rig.eval_cameras}
    sizes = []
    for cam, role in roles.items():
        camera = rig.arrays([cam])
        width, _ = camera.image_size()
        small = scaled_camera(camera, min(1.0, tile_width / width))
        tile_size = small.image_size()
        tiles, shown, missing = [], [], []
        for f, verts in zip(frames, people):
            try:
                image = read_image(seq, cam, f)
            except (FrameError, InputError, OSError, cv2.error) as exc:
                missing.append((f, str(exc)))
                continue
            h, w = image.shape[:2]
            if h >= camera.image_size()[1] and w >= width:  # a padded video frame (1080 -> 1088): the calibrated part
                image = image[: camera.image_size()[1], :width]
            image = cv2.resize(image, tile_size, interpolation=cv2.INTER_AREA)
            label, shade = render_people(verts, model.faces, small, crop=True)
            tiles.append(titled(overlay_people(image, label, shade), f"{cam} ({role}) frame {f}"))
            shown.append(f)
        if missing:
            log.warning(
                "camera %s: no image for frame(s) %s (%s)%s",
                cam,
                [f for f, _ in missing],
                missing[0][1],
                "; camera skipped in the report" if not tiles else "",
            )
        if not tiles:
            result["skipped"][cam] = missing[0][1]
            continue
        path = out_dir / f"{stage}_{cam}.png"
        if not cv2.imwrite(str(path), tile_grid(tiles, len(frames))[:, :, ::-1]):
            log.warning("%s: could not write the camera sheet", path)
            result["skipped"][cam] = f"{path}: could not write"
            continue
        sizes.append(tile_size)
        result["sheets"].append(
            {
                "camera": cam,
                "role": role,
                "path": str(path.relative_to(report_dir)),
                "frames": shown,
                "tile_size": list(tile_size),
            }
        )
    result["tile_size"] = list(max(sizes)) if sizes else None
    return _finish(result, report_dir, started)


def _finish(result: dict, report_dir: Path, started: float) -> dict:
    result["seconds"] = time.perf_counter() - started
    report_dir.mkdir(parents=True, exist_ok=True)
    (report_dir / SHEETS_JSON).write_text(json.dumps(result, indent=1))
    return result


def sheets_html(sheets: dict, width: int = 1200) -> str:
    """The index.html section of `write_camera_sheets`' result ('' when there is none)."""
    import html

    if not sheets or not (sheets.get("sheets") or sheets.get("skipped")):
        return ""
    parts = [
        f"<h2>Fitted mesh on every camera ({html.escape(sheets['stage'])}, frames "
        f"{', '.join(map(str, sheets['frames']))})</h2>",
        f"<p>listed in <a href='{SHEETS_JSON}'>{SHEETS_JSON}</a></p>",
    ]
    for s in sheets["sheets"]:
        parts.append(
            f"<p>{html.escape(s['camera'])} ({s['role']})<br><img src='{html.escape(s['path'])}' width='{width}'></p>"
        )
    if sheets.get("skipped"):
        items = "".join(f"<li>{html.escape(c)}: {html.escape(why)}</li>" for c, why in sheets["skipped"].items())
        parts.append(f"<p>cameras without a readable image:</p><ul>{items}</ul>")
    return "\n".join(parts)
