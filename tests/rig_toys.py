"""A synthetic HD camera rig and noiseless detections, shared by the triangulation and uncertainty tests (tests/ is
on the test path)."""

from __future__ import annotations

import numpy as np
from totalcapture.schemas.camera import CameraArrays
from totalcapture.tasks.geometry.camera import project_points


def rig(rng: np.random.Generator, n_view: int, radius: float = 3.0, distortion: bool = True):
    """Cameras uniformly on a sphere looking at (about) the origin, HD intrinsics, small distortion.

    Returns K (V,3,3), dist (V,5), R (V,3,3), t (V,3) metres, image_width (V,) pixels.
    """
    K, dist, R, t = [], [], [], []
    for _ in range(n_view):
        centre = rng.normal(size=3)
        centre *= radius / np.linalg.norm(centre)
        z = rng.normal(0, 0.05, size=3) - centre
        z /= np.linalg.norm(z)
        up = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
        x = np.cross(z, up)
        x /= np.linalg.norm(x)
        rot = np.stack([x, np.cross(z, x), z])
        f = rng.uniform(1400, 1600)
        K.append([[f, 0.0, 960 + rng.normal(0, 5)], [0.0, f * 1.001, 540 + rng.normal(0, 5)], [0.0, 0.0, 1.0]])
        d = [rng.uniform(-0.1, 0.0), rng.uniform(0.0, 0.05), rng.normal(0, 2e-4), rng.normal(0, 2e-4), 0.0]
        dist.append(d if distortion else [0.0] * 5)
        R.append(rot)
        t.append(-rot @ centre)
    return np.array(K), np.array(dist), np.array(R), np.array(t), np.full(n_view, 1920.0)


def cams(K, dist, R, t, width):
    """The cameras as one value (height 1080 px)."""
    width = np.asarray(width)
    return CameraArrays(K, dist, R, t, np.stack([width, np.full(width.shape, 1080.0)], axis=-1))


def detect(points_world, K, dist, R, t):
    """Noiseless detections (frame, view, keypoint, 3) of points (frame, keypoint, 3), confidence 1."""
    uv, _ = project_points(points_world, K, dist, R, t)  # (view, frame, keypoint, 2)
    uv = uv.transpose(1, 0, 2, 3)
    return np.concatenate([uv, np.ones(uv.shape[:-1] + (1,))], axis=-1)
