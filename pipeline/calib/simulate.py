"""Known-answer sequences for the calibration on disk (tests, `benchmarks/bench_calib.py`): a simulated rig and
a person walking through it (`tasks.calib.synthetic`) written as OpenPose files, board views rendered through
the true cameras, and the true calibration (kept outside the sequence)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from totalcapture.pipeline.io.calibration_formats import write_cameras
from totalcapture.pipeline.io.panoptic import openpose_path, write_openpose


def camera_names(n: int) -> list[str]:
    return [f"cam_{chr(ord('a') + i)}" for i in range(n)]


def write_people_sequence(root: str | Path, scene, offsets=None, declare_sync: bool = True) -> Path:
    """SEQ/openpose/<cam>/<cam>_<frame>_keypoints.json from a scene's detections (desynchronized by `offsets`:
    camera c's frame f shows the moment f + offsets[c]), and sequence.yaml (`video_offsets: {}` when the
    synchronization is declared)."""
    from totalcapture.tasks.calib.synthetic import desynchronize

    root = Path(root)
    det = scene.detections if offsets is None else desynchronize(scene.detections, offsets)
    for v, n in enumerate(camera_names(det.shape[1])):
        for f in range(det.shape[0]):
            kp = det[f, v]
            write_openpose(openpose_path(root, n, f), [kp] if np.isfinite(kp[:25, 0]).any() else [])
    (root / "sequence.yaml").write_text("fps: 30\n" + ("video_offsets: {}\n" if declare_sync else ""))
    return root


def write_true_calibration(path: str | Path, cameras) -> Path:
    """The rig (`CameraArrays`) as a Pose2Sim TOML at `path`."""
    write_cameras(Path(path), cameras.to_cameras(camera_names(cameras.n_views)), "toml")
    return Path(path)


def write_board_views(
    root: str | Path,
    cameras,
    n_views: int,
    corners=(4, 7),
    square_m: float = 0.06,
    distance_m=(0.8, 1.6),
    seed: int = 0,
) -> Path:
    """SEQ/calibration/intrinsics/<cam>/view_XX.png: a checkerboard of `corners` inner corners rendered through
    each camera (`tasks.calib.synthetic.render_board_view`)."""
    import cv2
    from totalcapture.tasks.calib.synthetic import board_pose, checkerboard_image, render_board_view

    root = Path(root)
    sq_px = 60
    tex = checkerboard_image(corners[0], corners[1], square_px=sq_px, margin_px=sq_px)
    px_to_m = square_m / sq_px
    origin = (2 * sq_px - 0.5, 2 * sq_px - 0.5)  # texture pixel of the first inner corner
    h, w = tex.shape
    mid = ((w / 2 - origin[0]) * px_to_m, (h / 2 - origin[1]) * px_to_m)
    rng = np.random.default_rng(seed)
    for v, n in enumerate(camera_names(cameras.n_views)):
        folder = root / "calibration" / "intrinsics" / n
        folder.mkdir(parents=True, exist_ok=True)
        size = tuple(int(x) for x in cameras.size[v])
        for k in range(n_views):
            R, t = board_pose(rng, distance_m, 40.0, mid)
            img = render_board_view(tex, px_to_m, origin, cameras.K[v], cameras.dist[v], R, t, size, rng, blur_px=0.6)
            cv2.imwrite(str(folder / f"view_{k:02d}.png"), img)
    return root


def write_board_rig_views(root: str | Path, scene) -> Path:
    """SEQ/calibration/extrinsics/<cam>/moment_XXX.png: the views of a `tasks.calib.synthetic.board_rig_scene`
    (the same file name in every camera that saw the board at that moment)."""
    import cv2

    root = Path(root)
    for v, n in enumerate(camera_names(len(scene.images))):
        folder = root / "calibration" / "extrinsics" / n
        folder.mkdir(parents=True, exist_ok=True)
        for m, img in enumerate(scene.images[v]):
            if img is not None:
                cv2.imwrite(str(folder / f"moment_{m:03d}.png"), img)
    return root


__all__ = [
    "camera_names",
    "write_board_rig_views",
    "write_board_views",
    "write_people_sequence",
    "write_true_calibration",
]
