"""Every person in every image (issue 25): the multi-person detector on a rendered crowd (`pipeline.sim.crowd_render`:
two people interacting, four cameras), its ROIs as MediaPipe builds them, the `detect` stage with
`ingest.max_people: auto`."""

from __future__ import annotations

import numpy as np
import pytest
from optional import need
from scipy.optimize import linear_sum_assignment
from totalcapture.pipeline.io import layout
from totalcapture.tasks.geometry.camera import project_points

FRAMES, VIEWS = 3, 4


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    from totalcapture.pipeline.sim.crowd_render import write_crowd_images

    return write_crowd_images(
        tmp_path_factory.mktemp("rendered") / "seq", people=2, frames=FRAMES, views=VIEWS, width=640, height=360, seed=0
    )


def _truth(seq, manifest):
    """(frame, view, person, 25, 2) the true body keypoints projected."""
    gt = np.load(layout.gt_keypoints_file(seq))["body25"]  # (frame, person, 25, 3)
    cams = manifest.rig.arrays(manifest.rig.fit_cameras)
    uv = project_points(gt.reshape(-1, 25, 3), cams.K, cams.dist, cams.R, cams.t).uv
    return uv.reshape(VIEWS, FRAMES, gt.shape[1], 25, 2).transpose(1, 0, 2, 3, 4)


def _match(found: np.ndarray, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Detections (n, 137, 3) matched to true people (p, 25, 2): (person index of each detection or -1, median px)."""
    real = np.flatnonzero(np.any(found[:, :25, 2] > 0, axis=1))
    d = np.linalg.norm(found[real, None, :25, :2] - truth[None], axis=-1)
    cost = np.nanmedian(np.where(found[real, None, :25, 2] > 0, d, np.nan), axis=-1)
    r, c = linear_sum_assignment(np.nan_to_num(cost, nan=1e9))
    who = np.full(found.shape[0], -1)
    err = np.full(found.shape[0], np.nan)
    ok = cost[r, c] < 40.0
    who[real[r[ok]]], err[real[r[ok]]] = c[ok], cost[r, c][ok]
    return who, err


def test_rois_are_built_as_mediapipe_builds_them(rendered):
    """`tasks.detect.people.alignment_roi` of the person detector's keypoints = MediaPipe's own detection -> ROI
    (AlignmentPointsRectsCalculator + RectTransformationCalculator of `PoseDetectionToRoi`)."""
    need("mediapipe")
    from mediapipe.calculators.util import (
        detections_to_rects_calculator_pb2,  # noqa: F401
        rect_transformation_calculator_pb2,  # noqa: F401
    )
    from mediapipe.python.solution_base import SolutionBase
    from totalcapture.pipeline.detect.people import _FINDER_GRAPH, PersonFinder
    from totalcapture.pipeline.io.panoptic import discover_sequence, read_image

    graph = _FINDER_GRAPH.format(threshold=0.2).replace('output_stream: "detections"\n', 'output_stream: "rois"\n', 1)
    graph += """
node { calculator: "ImagePropertiesCalculator" input_stream: "IMAGE_CPU:image" output_stream: "SIZE:size" }
node { calculator: "AlignmentPointsRectsCalculator" input_stream: "DETECTIONS:detections" input_stream: "IMAGE_SIZE:size"
  output_stream: "NORM_RECTS:raw" options: { [mediapipe.DetectionsToRectsCalculatorOptions.ext] {
  rotation_vector_start_keypoint_index: 0 rotation_vector_end_keypoint_index: 1
  rotation_vector_target_angle_degrees: 90 } } }
node { calculator: "RectTransformationCalculator" input_stream: "NORM_RECTS:raw" input_stream: "IMAGE_SIZE:size"
  output_stream: "rois" options: { [mediapipe.RectTransformationCalculatorOptions.ext] { scale_x: 1.25
  scale_y: 1.25 square_long: true } } }
"""
    reference = SolutionBase(graph_config=graph)
    manifest = discover_sequence(rendered)
    img = read_image(rendered, manifest.rig.fit_cameras[3], 0)
    h, w = img.shape[:2]
    ours, _ = PersonFinder(0.2)._find(img, 0)  # every detection, before merging
    theirs = reference.process({"image": img}).rois
    assert len(ours) == len(theirs) >= 1
    mp = np.array([[r.x_center * w, r.y_center * h, r.width * w, r.rotation] for r in theirs])
    mp = mp[np.argsort(mp[:, 0])]
    ours = ours[np.argsort(ours[:, 0])]
    np.testing.assert_allclose(ours, mp, rtol=1e-4, atol=0.05)
    np.testing.assert_allclose([r.height * h for r in theirs], [r.width * w for r in theirs], rtol=1e-4)  # square


def test_every_person_is_found_with_a_track_per_camera(rendered):
    """Both people in the views that show them (one is hidden behind the other in view 1), body keypoints within
    a few pixels of the truth, each person keeping their per-camera id over the frames, no one found twice."""
    need("mediapipe")
    from totalcapture.pipeline.detect.people import PeopleDetector, PeopleSettings
    from totalcapture.pipeline.io.panoptic import discover_sequence, read_image

    manifest = discover_sequence(rendered)
    truth = _truth(rendered, manifest)
    ids_of = {}
    errors = []
    with PeopleDetector(VIEWS, PeopleSettings(), manifest.rig.arrays(manifest.rig.fit_cameras)) as det:
        for f in manifest.frames:
            kp, ids = det.detect([read_image(rendered, c, f) for c in manifest.rig.fit_cameras], f)
            assert kp.shape == (VIEWS, 8, 137, 3) and ids.shape == (VIEWS, 8)
            for v in range(VIEWS):
                who, err = _match(kp[v], truth[f, v])
                n = int((ids[v] >= 0).sum())
                assert (who[:n] >= 0).all(), (f, v, who)  # every detection is one of the two people
                assert len(set(who[:n])) == n  # ... each once
                if v != 1:
                    assert n == 2, (f, v, ids[v])
                for k in range(n):
                    ids_of.setdefault((v, who[k]), set()).add(int(ids[v, k]))
                errors += err[:n].tolist()
    assert all(len(s) == 1 for s in ids_of.values()), ids_of  # one track per person and camera
    assert np.median(errors) < 12.0, np.median(errors)


def test_detect_stage_and_auto_capture_both_people(rendered, tmp_path):
    """`ingest.max_people: auto` on images: the detector runs first, the association counts two participants, and
    the run captures both (each triangulated near their true body: median over the body keypoints; their arms
    cross, and with three views a wrist can go to the wrong person)."""
    need("mediapipe")
    from totalcapture.pipeline.engine.runner import load_sequences, run_pipeline
    from totalcapture.pipeline.stages.people_count import resolve_people
    from totalcapture.schemas.config import DetectConfig, PipelineConfig

    work = str(tmp_path / "work")
    config = PipelineConfig(detect=DetectConfig(track_frames=FRAMES))
    runs = []

    def run_detect(cfg):
        runs.append(cfg)
        return run_pipeline(str(rendered), work, cfg, "synchronous", until="detect", progress=False)

    contexts = load_sequences(str(rendered), "")
    resolved, counts = resolve_people(config, contexts, run_detect)
    assert len(runs) == 1 and resolved.ingest.max_people == 2 and resolved.track.max_people == 2
    assert resolved.ingest.fit_min_views == 3 and next(iter(counts.values())).people == 2
    res = run_pipeline(str(rendered), work, resolved, "synchronous", until="triangulate", progress=False)
    assert res.ok, res.summary.failed
    name = next(iter(res.plan.contexts))
    assert res.summary.cached.get("detect", 0) >= 1  # the detector ran once, in the pre-pass
    kp = res.instances[("triangulate", name)].read_all("keypoints3d")[..., :25, :3]  # (frame, slot, 25, 3)
    gt = np.load(layout.gt_keypoints_file(rendered))["body25"]
    for f in range(FRAMES):
        d = np.nanmedian(np.linalg.norm(kp[f, :, None] - gt[f, None], axis=-1), axis=-1)  # (slot, person)
        r, c = linear_sum_assignment(np.nan_to_num(d, nan=1e3))
        assert sorted(c) == [0, 1] and (d[r, c] < 0.08).all(), d
