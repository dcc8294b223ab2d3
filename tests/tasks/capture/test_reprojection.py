"""The fits' reprojection term: its Jacobian against finite differences, the structured normal equations against
the term-by-term ones, and a face one camera sees from the front recovered from its 2D detections alone."""

import numpy as np
import pytest
from totalcapture.pipeline.io.models import get_model
from totalcapture.schemas.camera import CameraArrays
from totalcapture.schemas.config import FitKeypointsConfig, FitWeightsConfig
from totalcapture.schemas.keypoints import TOTAL_137
from totalcapture.tasks.capture.fitting import FitModel, FitPhase, _Problem, fit_frame
from totalcapture.tasks.capture.reprojection import KeypointViews
from totalcapture.tasks.geometry.camera import project_points
from totalcapture.tasks.models import lbs
from totalcapture.tasks.models.body_model import PART_BODY

FACE = TOTAL_137.slices["face70"]


@pytest.fixture(scope="module")
def fm():
    return _fit_model("frankenstein")


def _fit_model(model_name: str) -> FitModel:
    """`model_name`'s fit model in the TOTAL_137 layout (its ICP mask and seams, or the body's for a plain model)."""
    model, parts = get_model(model_name)
    icp_mask = parts.icp_mask if parts is not None else model.vertex_part == PART_BODY
    seam = parts.seam_map() if parts is not None else None
    return FitModel.build(model, TOTAL_137.names, TOTAL_137.group, icp_mask, seam, 400)


def _person(fm, rng):
    model = fm.model
    ps = model.param_slices
    x = model.default_params()
    x[ps["global_rotation"]] = [np.pi, 0.4, 0.1]  # a y-down world, as in Panoptic data
    x[ps["translation"]] = [0.0, -1.0, 0.0]
    x[ps["body_pose"]] += rng.normal(0, 0.1, x[ps["body_pose"]].size)
    x[ps["face_expression"]] = rng.normal(0, 1.5, x[ps["face_expression"]].size)
    return x


def _camera_facing(point: np.ndarray, forward: np.ndarray, distance: float, width=1920, height=1080, turn_deg=0.0):
    """One camera `distance` metres from `point` along `forward` turned `turn_deg` about the world y axis, looking
    at `point` (image y down)."""
    a = np.radians(turn_deg)
    rot = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    d = rot @ (forward / np.linalg.norm(forward))
    centre = point + distance * d
    z = -d
    x = np.cross([0.0, 1.0, 0.0], z)  # world y down: image x = y_down x z
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    K = np.array([[1.4 * height, 0, width / 2], [0, 1.4 * height, height / 2], [0, 0, 1.0]])
    return CameraArrays(
        K=K[None],
        dist=np.array([[0.05, -0.02, 0.001, 0.0005, 0.0]]),
        R=R[None],
        t=(-R @ centre)[None],
        size=np.array([[width, height]]),
    )


def _face_forward(keypoints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    names = list(TOTAL_137.names)
    nose = keypoints[names.index("body25.Nose")]
    ears = 0.5 * (keypoints[names.index("body25.LEar")] + keypoints[names.index("body25.REar")])
    return nose, nose - ears


def _detections(cams: CameraArrays, keypoints: np.ndarray, rng, noise_px=0.0) -> np.ndarray:
    """(view, 137, 3) the face keypoints projected (plus noise), confidence 0.9; NaN elsewhere."""
    uv = project_points(keypoints, cams.K, cams.dist, cams.R, cams.t).uv  # (view, 137, 2)
    det = np.full((cams.n_views, len(TOTAL_137), 3), np.nan)
    det[:, FACE, :2] = uv[:, FACE] + rng.normal(0, noise_px, uv[:, FACE].shape)
    det[:, FACE, 2] = 0.9
    return det


def _targets(kp_true: np.ndarray, with_face: bool) -> np.ndarray:
    tg = np.concatenate([kp_true, np.full((len(kp_true), 1), 0.9)], axis=1)
    if not with_face:
        tg[FACE] = [np.nan, np.nan, np.nan, 0.0]
    return tg


def test_the_term_matches_finite_differences_and_the_structured_path(fm):
    model = fm.model
    rng = np.random.default_rng(5)
    x_true = _person(fm, rng)
    kp_true = np.full((len(TOTAL_137), 3), np.nan)
    kp_true[fm.keypoint_target_index] = lbs.forward(model, x_true).keypoints
    nose, forward = _face_forward(kp_true)
    cams = _camera_facing(nose, forward, 2.0)
    views = KeypointViews.from_detections(
        _detections(cams, kp_true, rng, 1.0), cams, fm.keypoint_target_index, 4.0, 10.0
    )
    assert views.size == 70 and views.residual_rows.size == 140
    x = x_true.copy()
    x[model.param_slices["face_expression"]] *= 0.3
    x[model.param_slices["body_pose"]] += rng.normal(0, 0.03, 72)
    tg = np.nan_to_num(kp_true[fm.keypoint_target_index]) + 0.01
    scale = np.where(np.arange(model.num_keypoints) % 3 == 0, 30.0, 0.0)
    for with_full_forward in (False, True):  # keypoint state (fast) and full forward paths
        problems = []
        for structured in (False, True):
            prob = _Problem(
                fm, FitWeightsConfig(), tg, scale, structured=structured, fast_keypoints=not with_full_forward
            )
            prob.views2d, prob.views2d_scale = (
                views,
                views.weight * views.robust_weights(kp_true[fm.keypoint_target_index]),
            )
            problems.append(prob)
        r, jac = problems[0].residuals(x, True)
        r2d = problems[0].residuals(x, False, split=True)[1]["keypoints2d"]
        assert r2d.size == 140 and np.abs(r2d).max() > 0.3  # the start is off by more than a sigma somewhere
        h = 1e-6
        cols = np.r_[
            0:6,
            rng.choice(np.arange(6, 78), 8, replace=False),
            model.param_slices["face_expression"].start + np.arange(5),
        ]
        for c in cols:
            e = np.zeros_like(x)
            e[c] = h
            fd = (problems[0].residuals(x + e, False)[0] - problems[0].residuals(x - e, False)[0]) / (2 * h)
            np.testing.assert_allclose(jac[:, c], fd, rtol=1e-5, atol=1e-6 * max(np.abs(fd).max(), 1.0))
        (r_ref, ne_ref), (r_s, ne) = (p.normal_equations(x, True) for p in problems)
        np.testing.assert_array_equal(r_s, r_ref)
        np.testing.assert_allclose(ne.jtj, ne_ref.jtj, rtol=1e-10, atol=1e-10 * np.abs(ne_ref.jtj).max())
        np.testing.assert_allclose(ne.jtr, ne_ref.jtr, rtol=1e-10, atol=1e-10 * np.abs(ne_ref.jtr).max())


@pytest.mark.parametrize("model_name", ["frankenstein", "adam"])
def test_a_face_one_camera_sees_is_fitted_from_its_2d_detections(model_name):
    """Body and hands triangulated exactly, the face by no two views: one camera 2.5 m away, 15 degrees off the
    face's front, sees it (1 px noise at 1080p). Without the term the fitted face is the start's expression on the
    head; with it its keypoints' error falls below 40 % of that (frankenstein 33 %, Adam 29 %), and a triangulated face keeps its 3D fit
    (the detections of keypoints with a 3D target are left out)."""
    fm = _fit_model(model_name)
    rng = np.random.default_rng(11)
    x_true = _person(fm, rng)
    kp_true = np.full((len(TOTAL_137), 3), np.nan)
    kp_true[fm.keypoint_target_index] = lbs.forward(fm.model, x_true).keypoints
    nose, forward = _face_forward(kp_true)
    cams = _camera_facing(nose, forward, 2.5, turn_deg=15.0)
    det = _detections(cams, kp_true, rng, 1.0)
    views = KeypointViews.from_detections(det, cams, fm.keypoint_target_index, 4.0, 10.0)
    x0 = x_true.copy()
    x0[fm.model.param_slices["face_expression"]] = 0.0
    phase = FitPhase.keypoints(FitKeypointsConfig(model=model_name))
    errors = {}
    for name, v in (("without", None), ("with", views)):
        res = fit_frame(fm, _targets(kp_true, with_face=False), TOTAL_137.names, x0, phase, views2d=v)
        errors[name] = float(np.linalg.norm(res.keypoints[FACE] - kp_true[FACE], axis=1).mean())
    assert errors["without"] > 2e-3, errors  # the expression matters
    assert errors["with"] < 0.4 * errors["without"], errors
    # a face with 3D targets: the 2D detections change nothing
    tg = _targets(kp_true, with_face=True)
    a = fit_frame(fm, tg, TOTAL_137.names, x0, phase).params
    b = fit_frame(fm, tg, TOTAL_137.names, x0, phase, views2d=views).params
    np.testing.assert_array_equal(a, b)


def test_detections_are_checked_and_scaled_by_image_width():
    cams = CameraArrays(
        K=np.tile(np.eye(3), (2, 1, 1)),
        dist=np.zeros((2, 5)),
        R=np.tile(np.eye(3), (2, 1, 1)),
        t=np.zeros((2, 3)),
        size=np.array([[1920, 1080], [960, 540]]),
    )
    det = np.full((2, 4, 3), np.nan)
    det[0, 1] = [10.0, 20.0, 0.81]
    det[1, 2] = [5.0, 6.0, 0.25]
    det[1, 3] = [5.0, 6.0, 0.0]  # confidence 0: no detection
    views = KeypointViews.from_detections(det, cams, np.array([1, 2, 3]), 4.0, 10.0)
    np.testing.assert_array_equal(views.rows, [0, 1])
    np.testing.assert_allclose(views.weight, [0.9 / 4.0, 0.5 / 2.0])
    np.testing.assert_allclose(views.robust_px, [10.0, 5.0])
    per_keypoint = KeypointViews.from_detections(  # sigma and scale per target keypoint (a hand's and a face's)
        det, cams, np.array([1, 2, 3]), np.array([9.0, 4.0, 8.0, 9.0]), np.array([9.0, 10.0, 20.0, 9.0])
    )
    np.testing.assert_allclose(per_keypoint.weight, [0.9 / 4.0, 0.5 / 4.0])
    np.testing.assert_allclose(per_keypoint.robust_px, [10.0, 10.0])
    with pytest.raises(ValueError, match=r"expected \(2, keypoint, 3\)"):
        KeypointViews.from_detections(det[:1], cams, np.array([1, 2, 3]), 4.0, 10.0)
    assert KeypointViews.from_detections(np.full((2, 4, 3), np.nan), cams, np.array([1, 2, 3]), 4.0, 10.0) is None


@pytest.mark.parametrize("model_name", ["frankenstein", "adam"])
def test_a_hand_one_camera_sees_is_fitted_from_its_2d_detections(model_name):
    """Body and face triangulated exactly, the left hand by no two views (`hand_views`): one camera 1.5 m away, in
    front of the body, sees it (1 px noise at 1080p, the hands' sigma). Started from the hand's rest pose, without
    the term the fitted hand keeps the start's pose on the wrist; with it its keypoints' error falls below 30 % of
    that (frankenstein 42 -> 7.2 mm, Adam 35 -> 7.3 mm)."""
    fm = _fit_model(model_name)
    rng = np.random.default_rng(12)
    x_true = _person(fm, rng)
    ps = fm.model.param_slices
    hand_pose = [k for k in ps if "hand" in k and "pose" in k and "left" in k]
    assert hand_pose, list(ps)
    x_true[ps[hand_pose[0]]] += rng.normal(0, 0.3, x_true[ps[hand_pose[0]]].size)
    kp_true = np.full((len(TOTAL_137), 3), np.nan)
    kp_true[fm.keypoint_target_index] = lbs.forward(fm.model, x_true).keypoints
    hand = TOTAL_137.slices["hand_left"]
    nose, forward = _face_forward(kp_true)
    cams = _camera_facing(kp_true[hand].mean(axis=0), forward, 1.5)
    uv = project_points(kp_true, cams.K, cams.dist, cams.R, cams.t).uv
    det = np.full((1, len(TOTAL_137), 3), np.nan)
    det[:, hand, :2] = uv[:, hand] + rng.normal(0, 1.0, uv[:, hand].shape)
    det[:, hand, 2] = 0.9
    w = FitWeightsConfig()
    views = KeypointViews.from_detections(det, cams, fm.keypoint_target_index, w.sigma_hand_px, w.robust_hand_px)
    x0 = x_true.copy()
    x0[ps[hand_pose[0]]] = fm.model.default_params()[ps[hand_pose[0]]]
    tg = np.concatenate([kp_true, np.full((len(kp_true), 1), 0.9)], axis=1)
    tg[hand] = [np.nan, np.nan, np.nan, 0.0]
    phase = FitPhase.keypoints(FitKeypointsConfig(model=model_name))
    errors = {}
    for name, v in (("without", None), ("with", views)):
        res = fit_frame(fm, tg, TOTAL_137.names, x0, phase, views2d=v)
        errors[name] = float(np.linalg.norm(res.keypoints[hand] - kp_true[hand], axis=1).mean())
    assert errors["without"] > 5e-3, errors  # the hand's pose matters
    assert errors["with"] < 0.3 * errors["without"], errors
