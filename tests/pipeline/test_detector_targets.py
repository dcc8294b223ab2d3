"""Detection targets for the built-in detector in an Adam file (paper §5.1): the file round trip, `totalcapture adam
detector-targets`' checks, and the fits of that detector's detections matching them while reporting the model's own
keypoints (known answer: hips the detector puts 5 cm off the model's own)."""

import dataclasses

import numpy as np
import pytest
import scipy.sparse as sp
from totalcapture.pipeline.io.model_files import ModelFileError, load_adam, read_npz, save_adam
from totalcapture.pipeline.io.models import bundled_adam_path, file_sha256
from totalcapture.schemas.config import FitKeypointsConfig, FitTorsoConfig, ModelPartFile
from totalcapture.schemas.keypoints import TOTAL_137
from totalcapture.tasks.adam.retarget import HEAD_KEYPOINTS, detector_rows, with_detector_targets
from totalcapture.tasks.models import lbs

HIPS = ("body25.MidHip", "body25.RHip", "body25.LHip")


def _detector_hips(adam) -> sp.csr_array:
    """The model's keypoint regressor with each hip row replaced by the output vertex nearest to a point 5 cm in
    front of the hip at rest (a detector whose hips sit on the body's front)."""
    m = adam.model
    reg = sp.lil_array(m.keypoint_regressor)
    rest = lbs.forward(m, m.default_params())
    names = [str(n) for n in m.keypoint_names]
    front = np.cross(
        rest.keypoints[names.index("body25.RHip")] - rest.keypoints[names.index("body25.LHip")],
        rest.keypoints[names.index("body25.Neck")] - rest.keypoints[names.index("body25.MidHip")],
    )
    front /= np.linalg.norm(front)
    for h in HIPS:
        k = names.index(h)
        v = int(np.argmin(np.linalg.norm(rest.verts - (rest.keypoints[k] + 0.05 * front), axis=1)))
        reg[[k], :] = 0.0
        reg[k, v] = 1.0
    return sp.csr_array(reg)


@pytest.fixture(scope="module")
def detector_adam(tmp_path_factory):
    adam = dataclasses.replace(load_adam(bundled_adam_path()), detector_regressor=None)  # the model's own elsewhere
    take = detector_rows(adam.model.keypoint_names)
    out = with_detector_targets(adam, _detector_hips(adam), take, {"detector_targets_source": "builtin:mediapipe==x"})
    path = save_adam(tmp_path_factory.mktemp("adam") / "adam_dt.npz", out)
    return adam, out, path


def test_the_file_keeps_its_detection_targets(detector_adam, tmp_path):
    adam, out, path = detector_adam
    back = load_adam(path)
    assert (back.detector_regressor != out.detector_regressor).nnz == 0
    assert (back.model.keypoint_regressor != adam.model.keypoint_regressor).nnz == 0  # the reported keypoints
    names = [str(n) for n in adam.model.keypoint_names]
    take = detector_rows(names)
    assert take.sum() == 20 and not take[[names.index(n) for n in HEAD_KEYPOINTS]].any()
    assert detector_rows(names, "all").all()
    fitting = back.fitting_model(True)
    assert (fitting.keypoint_regressor != back.detector_regressor).nnz == 0 and back.fitting_model(False) is back.model
    plain = dataclasses.replace(load_adam(bundled_adam_path()), detector_regressor=None)
    assert plain.fitting_model(True) is plain.model  # no detection targets: the model itself
    from totalcapture.pipeline.io.model_files import _sparse_to_arrays

    arrays = read_npz(path)
    arrays.update(_sparse_to_arrays("adam_detector_regressor", sp.eye_array(137, 7, format="csr")))
    bad = tmp_path / "bad.npz"
    np.savez(bad, **arrays)
    with pytest.raises(
        ModelFileError, match=r"bad\.npz: array 'adam_detector_regressor' has shape \(137, 7\), expected"
    ):
        load_adam(bad)


def test_the_command_checks_where_the_targets_come_from(detector_adam, tmp_path, capsys):
    from totalcapture.pipeline.build.adam_build import detector_targets_main

    adam, out, path = detector_adam
    with pytest.raises(ModelFileError, match=r"adam\.npz: its targets were learned from unknown, not the built-in"):
        detector_targets_main(str(bundled_adam_path()), str(bundled_adam_path()), str(tmp_path / "x.npz"))
    learned = dataclasses.replace(  # a build whose own keypoints were learned from the detector
        adam.model,
        keypoint_regressor=_detector_hips(adam),
        metadata={**adam.model.metadata, "targets_source": "builtin:mediapipe==0.10.14 holistic"},
    )
    src = save_adam(tmp_path / "source.npz", dataclasses.replace(adam, model=learned))
    detector_targets_main(str(bundled_adam_path()), str(src), str(tmp_path / "made.npz"), "all")
    made = load_adam(tmp_path / "made.npz")
    assert made.model.metadata["detector_targets_source"] == "builtin:mediapipe==0.10.14 holistic"
    assert (made.detector_regressor != out.detector_regressor).nnz == 0  # "all": the source's rows everywhere
    assert ": 137 detection targets for builtin:mediapipe==0.10.14 holistic (rows all)" in capsys.readouterr().out
    other = read_npz(src)
    other["adam_source_vertex"] = other["adam_source_vertex"][::-1].copy()
    np.savez(tmp_path / "other.npz", **other)
    with pytest.raises(ModelFileError, match=r"other\.npz: not on the mesh of"):
        detector_targets_main(str(bundled_adam_path()), str(tmp_path / "other.npz"), str(tmp_path / "y.npz"))


def test_the_built_in_detectors_detections_are_fitted_to_its_targets(detector_adam):
    """Targets made from a pose through the detector's hips (5 cm in front of the model's own): a fit told they are
    the built-in detector's (`detected` given) matches its targets and reports hips at the model's own, within a
    few mm of the truth; the same targets fitted as OpenPose files pull the model's own hips towards the detector's."""
    from totalcapture.pipeline.stages.fit import fit_keypoints_frame, fit_torso_frame

    adam, out, path = detector_adam
    m = adam.model
    rng = np.random.default_rng(2)
    x = m.default_params()
    ps = m.param_slices
    x[ps["global_rotation"]] = [np.pi, 0.3, 0.0]
    x[ps["translation"]] = [0.1, -1.0, 2.5]
    x[ps["body_pose"]] += rng.normal(0, 0.08, x[ps["body_pose"]].size)
    fitting = out.fitting_model(True)
    own = np.full((len(TOTAL_137), 3), np.nan)
    seen = np.full((len(TOTAL_137), 3), np.nan)
    index = [TOTAL_137.names.index(str(n)) for n in m.keypoint_names]
    own[index] = lbs.forward(m, x).keypoints
    seen[index] = lbs.forward(fitting, x).keypoints
    targets = np.concatenate([seen, np.where(np.isfinite(seen[:, :1]), 0.9, 0.0)], axis=1)[None]
    model_file = ModelPartFile(path=path, sha256=file_sha256(path))
    hips = [TOTAL_137.names.index(h) for h in HIPS]
    err = {}
    for name, detected in (("detector", np.ones((1, 4), np.int16)), ("files", None)):
        torso = fit_torso_frame(targets, FitTorsoConfig(model_file=model_file), detected=detected)
        res = fit_keypoints_frame(
            targets, torso["params"], FitKeypointsConfig(model_file=model_file), detected=detected
        )
        err[name] = np.linalg.norm(res["keypoints"][0, hips] - own[hips], axis=1)
    assert err["detector"].max() < 0.01, err
    assert err["files"].mean() > 0.02, err


def test_rows_add_to_the_targets_a_model_already_has(detector_adam, tmp_path):
    """`--rows hands` onto a model with body targets: the hands' rows come from the source, the body's stay."""
    from totalcapture.pipeline.build.adam_build import detector_targets_main

    adam, out, path = detector_adam  # `out` has the 5 cm hips among its body targets
    names = [str(n) for n in adam.model.keypoint_names]
    hands = detector_rows(names, "hands")
    assert hands.sum() == 42 and detector_rows(names, "body,hands").sum() == 62
    assert detector_rows(names, "head").sum() == len(HEAD_KEYPOINTS) and detector_rows(names, "face").sum() == 70
    shifted = sp.lil_array(adam.model.keypoint_regressor)
    first = names.index("hand_left.Thumb4")
    shifted[[first], :] = sp.lil_array(adam.model.keypoint_regressor)[[names.index("hand_left.Index4")], :]
    learned = dataclasses.replace(
        adam.model,
        keypoint_regressor=sp.csr_array(shifted),
        metadata={**adam.model.metadata, "targets_source": "builtin:mediapipe==0.10.14 holistic"},
    )
    src = save_adam(tmp_path / "source.npz", dataclasses.replace(adam, model=learned))
    detector_targets_main(str(path), str(src), str(tmp_path / "made.npz"), "hands")
    made = load_adam(tmp_path / "made.npz")
    det = sp.csr_array(made.detector_regressor)
    body = detector_rows(names, "body")
    assert (det[np.flatnonzero(body)] != sp.csr_array(out.detector_regressor)[np.flatnonzero(body)]).nnz == 0
    assert (det[np.flatnonzero(hands)] != sp.csr_array(shifted)[np.flatnonzero(hands)]).nnz == 0
    assert "then source.npz" in made.model.metadata["detector_targets_file"]
    with pytest.raises(ModelFileError, match=r"--rows: rows: 'hand'; expected comma-separated groups of body, hands"):
        detector_targets_main(str(path), str(src), str(tmp_path / "x.npz"), "hand")


def test_the_report_reprojects_the_points_the_fit_matched(detector_adam):
    """Known answer: a fit of the built-in detector's detections matched its Adam's detection targets, so those are
    what `evaluate` reprojects against the detections (detections made by projecting them: 0 px), and the model's
    own keypoints, whose hips lie 5 cm behind, are reported beside them; fits of files, or of a Frankenstein, keep
    the keypoints."""
    from types import SimpleNamespace

    from totalcapture.pipeline.report.evaluate import Detections, detector_keypoints, keypoint_metrics
    from totalcapture.schemas.camera import CameraArrays
    from totalcapture.tasks.geometry.camera import project_points

    adam, out, path = detector_adam
    m = adam.model
    x = m.default_params()
    x[m.param_slices["global_rotation"]] = [np.pi, 0.3, 0.0]
    x[m.param_slices["translation"]] = [0.1, -1.0, 2.5]
    index = [TOTAL_137.names.index(str(n)) for n in m.keypoint_names]
    own = np.full((1, len(TOTAL_137), 3), np.nan)
    seen = np.full((1, len(TOTAL_137), 3), np.nan)
    own[0, index] = lbs.forward(m, x).keypoints
    seen[0, index] = lbs.forward(out.fitting_model(True), x).keypoints
    params = np.stack([x, np.full_like(x, np.nan)])[:, None]  # (frame, slot, param): frame 1's slot is empty
    config = FitKeypointsConfig(model_file=ModelPartFile(path=path, sha256=file_sha256(path))).model_dump(mode="json")

    def instance(cfg, upstream):
        return SimpleNamespace(
            attrs={"config": cfg, "upstream": upstream}, stored_names=("params",), read_all=lambda _: params
        )

    got = detector_keypoints(instance(config, {"detect": "k", "triangulate": "k"}), np.arange(2))
    assert got.shape == (2, 1, len(TOTAL_137), 3) and np.isnan(got[1]).all()
    np.testing.assert_allclose(got[0, 0], seen[0], atol=1e-12)
    assert detector_keypoints(instance(config, {"triangulate": "k"}), np.arange(2)) is None  # fitted to files
    franken = FitKeypointsConfig(model="frankenstein").model_dump(mode="json")
    assert detector_keypoints(instance(franken, {"detect": "k"}), np.arange(2)) is None
    moved = {**config, "model_file": {"path": str(path) + ".moved", "sha256": config["model_file"]["sha256"]}}
    gone = instance(moved, {"detect": "k"})
    gone.path = "W/fit_keypoints/k"
    assert detector_keypoints(gone, np.arange(2)) is None  # a warning; the report goes on with the keypoints

    rot = np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])  # a second camera, 90 degrees round
    K = np.array([[1000.0, 0.0, 960.0], [0.0, 1000.0, 540.0], [0.0, 0.0, 1.0]])
    cams = CameraArrays(
        K=np.stack([K, K]), dist=None, R=np.stack([np.eye(3), rot]), t=np.array([[0, 0, 0], [0, 1.0, 2.5]])
    )
    uv = np.moveaxis(project_points(seen, cams.K, cams.dist, cams.R, cams.t).uv, 0, 1)  # (frame, view, keypoint, 2)
    det = np.concatenate([uv, np.where(np.isfinite(uv[..., :1]), 1.0, 0.0)], axis=-1)
    detections = Detections(np.array([0]), np.nan_to_num(det), cams, ("front", "side"), 0.0)
    r = keypoint_metrics(own, np.array([0]), 1, None, detections, got[:1, 0])
    assert r["reprojected"] == "detection targets" and r["reproj_body_mean_px"] < 1e-6
    assert r["reproj_body_model_mean_px"] > 1.0  # 3 of 25 keypoints 5 cm off at 2.5 m: about 2.4 px
    plain = keypoint_metrics(own, np.array([0]), 1, None, detections)
    assert plain["reprojected"] == "keypoints" and plain["reproj_body_mean_px"] == r["reproj_body_model_mean_px"]
