"""Background subtraction, area-weighted surface error, ground truth with a subset of groups, suite table."""

from __future__ import annotations

import numpy as np
import pytest
from totalcapture.pipeline.report.benchmark_suite import aggregate, format_suite_table
from totalcapture.pipeline.report.evaluate import _gt_errors, load_gt_keypoints
from totalcapture.pipeline.report.silhouettes import background_model, subtract_background
from totalcapture.schemas.keypoints import TOTAL_137
from totalcapture.tasks.capture.metrics import area_surface_distances, region_means, sample_surface, silhouette_iou


def test_background_subtraction_recovers_a_silhouette():
    import cv2

    rng = np.random.default_rng(0)
    h, w = 270, 480
    bg = cv2.GaussianBlur(rng.uniform(40, 200, (h, w, 3)).astype(np.float32), (0, 0), 3)
    frames = np.clip(bg[None] + rng.normal(0, 2, (8, h, w, 3)), 0, 255).astype(np.uint8)
    mean, sigma = background_model(frames)
    true = np.zeros((h, w), np.uint8)
    cv2.ellipse(true, (240, 135), (40, 100), 0, 0, 360, 1, -1)
    true = true.astype(bool)
    img = np.clip(bg + rng.normal(0, 2, bg.shape), 0, 255)
    person = rng.uniform(0, 255, (h, w, 3))
    img[true] = person[true]  # some pixels happen to match the background: holes the clean-up fills
    sub = subtract_background(img.astype(np.uint8), mean, sigma)
    assert silhouette_iou(sub, true) > 0.97
    assert silhouette_iou(np.zeros_like(true), np.zeros_like(true)) == 1.0
    with pytest.raises(ValueError, match="empty-studio"):
        background_model(frames[:1])


def test_area_sampling_is_uniform_and_distances_split_by_region():
    # a unit square made of one large and many tiny triangles: vertex sampling is biased, area sampling is not
    verts = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    pts, tri = sample_surface(verts, faces, 20000, np.random.default_rng(0))
    assert abs(np.mean(tri == 0) - 0.5) < 0.02 and abs(pts[:, 0].mean() - 0.5) < 0.01
    shifted = verts + [0, 0, 0.01]
    region = np.array([0, 0, 1, 2])
    d = area_surface_distances(shifted, faces, region, verts, faces, region, n=5000)
    np.testing.assert_allclose(d["gt_to_fit"], 0.01, atol=1e-5)
    means = region_means(d["fit_to_gt"], d["fit_region"])
    assert abs(means["body"] - 10.0) < 0.01  # both triangles are body by majority (and tie) of their vertices
    assert np.isnan(means["hands"]) and np.isnan(means["face"])


def test_gt_with_a_subset_of_groups(tmp_path):
    frames = np.arange(3)
    np.savez(tmp_path / "keypoints3d.npz", frames=frames, body25=np.zeros((3, 25, 3)))
    f, kp = load_gt_keypoints(tmp_path)
    assert kp.shape == (3, 137, 3) and np.isnan(kp[:, 25:]).all() and np.isfinite(kp[:, :25]).all()
    est = np.full((2, 137, 3), 0.01)
    est[1, :5] = np.nan  # 5 body keypoints not found in one frame
    entry = {"per_frame": {}}
    _gt_errors(entry, est, kp[:2], n_frames=3)  # the third frame failed: counted, not dropped
    assert "hands_mm" not in entry and "face_mm" not in entry
    assert abs(entry["body_mm"] - np.sqrt(3) * 10) < 1e-6
    assert abs(entry["body_found"] - (50 - 5) / 50 * 2 / 3) < 1e-9 and entry["body_missed"] == 5
    np.savez(tmp_path / "keypoints3d.npz", frames=frames)
    with pytest.raises(ValueError, match="at least one of"):
        load_gt_keypoints(tmp_path)
    np.savez(tmp_path / "keypoints3d.npz", frames=frames, face70=np.zeros((2, 70, 3)))
    with pytest.raises(ValueError, match="face70 has shape"):
        load_gt_keypoints(tmp_path)
    assert len(TOTAL_137) == 137


def test_suite_table_gives_mean_and_std_across_seeds():
    runs = {
        "realistic": {
            1: {"stages": {"fit_icp_2": {"body_mm": 10.0, "fit_vs_true_iou": 0.9}}},
            2: {"stages": {"fit_icp_2": {"body_mm": 14.0, "fit_vs_true_iou": 0.8}}},
        }
    }
    s = aggregate(runs)
    assert s["realistic"]["fit_icp_2"]["body_mm"] == {"mean": 12.0, "std": 2.0, "n": 2}
    table = format_suite_table(s)
    assert "| realistic | fit_icp_2 | 12.0 ± 2.0 |" in table and "0.850 ± 0.050" in table
