"""The three bundled models (Frankenstein, body-only, ground truth) agree on their keypoints; Frankenstein C rows and
seams.

Identity: zero coefficients everywhere (default params). Every bundled model is exported at the same reference
identity (the ground-truth mean, `pipeline.build.anny_export`), so zero identity is the same person on all three models;
`test_parts_share_the_reference_identity` checks this at the source.

Pose: a moderate random rotation vector (0.25 rad per axis) on each body-part joint, applied
- to the body-only model and the Frankenstein through the joint of the same name (the Frankenstein keeps the body
  part's joint names for the body; its grafted face / hand roots are fixed joints that follow "head" and the
  wrists, so they get no rotation);
- to the ground truth on the first Anny bone of that joint in ``metadata["joint_bones"]`` of the body part (the
  bones merged into one body joint: "pelvis" -> "root", "spine2" -> "spine03", "left_wrist" -> "wrist.L", ...),
  the other merged bones staying at rest.
"left_foot" / "right_foot" / "left_hand" / "right_hand" stay at rest (toes and fingers are merged bones whose
posed shape the body part only approximates).

Excluded keypoints, and why:
- the finger joint centres (HAND_21 1-3, 5-7, ... "hand_*.<finger>1..3"): the body-only model has no finger
  joints (they are approximated on its surface), so they compare only between the Frankenstein and the ground
  truth;
- posed, the hands (HAND_21, all 21 points) when comparing against the body-only model: its hands are rigid
  while the rotations of the merged wrist bones move the others' fingers differently.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from totalcapture.pipeline.io import models as models_mod
from totalcapture.schemas.keypoints import TOTAL_137
from totalcapture.tasks.models import lbs
from totalcapture.tasks.models.frankenstein import seam_gap

try:
    FM = models_mod.default_frankenstein()
except FileNotFoundError as err:  # pragma: no cover - assets absent
    pytest.skip(f"bundled models missing: {err}", allow_module_level=True)

NAMES = list(TOTAL_137.names)
FINGER_JOINTS = np.array([n.startswith("hand_") and n[-1] in "123" for n in NAMES])
HANDS = np.array([n.startswith("hand_") for n in NAMES])


@pytest.fixture(scope="module")
def models():
    fr, body_only, gt = FM.model, models_mod.body_only_model(), models_mod.groundtruth_model()
    return {"frankenstein": fr, "body_only": body_only, "groundtruth": gt, "body": models_mod.body_part()}


def _interp(ex) -> sp.csr_array:
    return sp.csr_array(
        (ex["interp_data"].astype(np.float64), ex["interp_indices"], ex["interp_indptr"]),
        shape=tuple(ex["interp_shape"]),
    )


def test_parts_share_the_reference_identity(models):
    """At zero coefficients the face part is the ground truth's head, the hands its hands, the body part its
    (interpolated) body, vertices and joints; all files carry the same Anny reference coefficients."""
    from totalcapture.pipeline.io.model_files import load_model, read_npz

    gt, body = models["groundtruth"], models["body"]
    regions = read_npz(models_mod.ASSETS / "anny_regions.npz")
    ref = read_npz(models_mod.ASSETS / "anny_groundtruth.npz")["anny_coef_mean"]
    ex = read_npz(models_mod.ASSETS / "anny_body.npz")
    np.testing.assert_array_equal(ex["anny_coef_mean"], ref)
    np.testing.assert_allclose(body.verts_template, _interp(ex) @ gt.verts_template, atol=1e-6)
    for jn, bone in (
        ("pelvis", "root"),
        ("neck", "neck01"),
        ("head", "head"),
        ("left_wrist", "wrist.L"),
        ("right_wrist", "wrist.R"),
        ("left_knee", "lowerleg01.L"),
    ):
        np.testing.assert_allclose(
            body.joints_template[body.joint_index(jn)], gt.joints_template[gt.joint_index(bone)], atol=1e-6
        )
    parts = (
        ("anny_face", "head", {"neck": "neck01", "head": "head", "left_eye": "eye.L", "right_eye": "eye.R"}),
        ("anny_hand_left", "hand_left", {"left_wrist": "wrist.L", "left_index1": "finger2-1.L"}),
        ("anny_hand_right", "hand_right", {"right_wrist": "wrist.R", "right_pinky3": "finger5-3.R"}),
    )
    for name, region, joints in parts:
        part = load_model(models_mod.ASSETS / f"{name}.npz")
        np.testing.assert_array_equal(read_npz(models_mod.ASSETS / f"{name}.npz")["anny_coef_mean"], ref)
        idx = regions[f"{region}_full_index"]
        np.testing.assert_allclose(part.verts_template, gt.verts_template[idx], atol=1e-6, err_msg=name)
        for jn, bone in joints.items():
            pj, gj = part.joints_template[part.joint_index(jn)], gt.joints_template[gt.joint_index(bone)]
            np.testing.assert_allclose(pj, gj, atol=1e-6, err_msg=f"{name}:{jn}")


def _params(models, rotvec: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Packed params of the three models for body-joint rotation vectors keyed by body-part joint name."""
    out = {}
    for name in ("frankenstein", "body_only"):
        m = models[name]
        pose = np.zeros((m.num_joints, 3))
        for j, jn in enumerate(m.joint_names):
            if str(jn) in rotvec:
                pose[j] = rotvec[str(jn)]
        out[name] = m.pack_params(global_rotation=pose[0], body_pose=pose[m.block_joints("body_pose")])
    gt, bones = models["groundtruth"], dict(models["body"].metadata)["joint_bones"]
    pose = np.zeros((gt.num_joints, 3))
    for jn, rv in rotvec.items():
        pose[gt.joint_index(bones[jn][0])] = rv
    out["groundtruth"] = gt.pack_params(global_rotation=pose[0], body_pose=pose[gt.block_joints("body_pose")])
    return out


def _keypoints(models, params):
    kps = {}
    for name, p in params.items():
        m = models[name]
        assert [str(n) for n in m.keypoint_names] == NAMES, f"{name}: keypoints not in the TOTAL_137 order"
        kps[name] = lbs.forward(m, p).keypoints
    return kps


def _random_rotvec(models, seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    body = models["body"]
    still = ("left_foot", "right_foot", "left_hand", "right_hand")
    return {str(n): rng.normal(scale=0.25, size=3) for n in body.joint_names if str(n) not in still}


PAIRS = [
    pytest.param(("frankenstein", "body_only"), id="frankenstein-body_only"),
    pytest.param(("frankenstein", "groundtruth"), id="frankenstein-groundtruth"),
    pytest.param(("body_only", "groundtruth"), id="body_only-groundtruth"),
]


def _compared(a: str, b: str, posed: bool) -> np.ndarray:
    keep = np.ones(len(NAMES), bool)
    if "body_only" in (a, b):
        keep &= ~FINGER_JOINTS
        if posed:
            keep &= ~HANDS
    return keep


@pytest.mark.parametrize("pair", PAIRS)
@pytest.mark.parametrize("seed", [None, 0, 1])
def test_keypoints_agree_across_models(models, pair, seed):
    rotvec = {} if seed is None else _random_rotvec(models, seed)
    kps = _keypoints(models, _params(models, rotvec))
    a, b = pair
    keep = _compared(a, b, seed is not None)
    err = np.linalg.norm(kps[a] - kps[b], axis=1)[keep]
    worst = np.asarray(NAMES)[keep][int(np.argmax(err))]
    print(f"{a} vs {b}, seed {seed}: max {err.max() * 1e3:.2f} mm ({worst}), mean {err.mean() * 1e3:.2f} mm")
    assert err.max() <= 5e-3, f"{a} vs {b}, seed {seed}: {worst} differs by {err.max() * 1e3:.2f} mm"


def test_frankenstein_blend_rows_sum_to_one():
    c = FM.model.blend
    assert c is not None and c.shape == (FM.model.num_verts_out, FM.model.num_verts)
    np.testing.assert_allclose(np.asarray(c.sum(axis=1)).ravel(), 1.0, atol=1e-12)
    assert c.data.min() >= -1e-6  # stored as float32
    single = np.diff(c.indptr) == 1
    assert single.mean() > 0.9, "most rows of C should be a single 1"


def test_frankenstein_seam_gap_at_rest_within_2mm():
    m = FM.model
    gap = seam_gap(FM, lbs.forward(m, m.default_params()).verts)
    assert gap.size > 0
    assert gap.max() <= 2e-3, f"seam gap {gap.max() * 1e3:.2f} mm"


def test_default_seams_are_the_attachment_openings():
    """The face seam is the neck opening (not a small hole such as a tear duct), the hand seams the wrists."""
    from totalcapture.pipeline.io.models import default_frankenstein
    from totalcapture.tasks.models.body_model import PART_FACE, PART_HAND_LEFT
    from totalcapture.tasks.models.frankenstein import seam_gap

    fm = default_frankenstein()
    model = fm.model
    out = lbs.forward(model, model.default_params())
    ring0 = fm.internal_to_output[fm.seam_vertex[fm.seam_ring == 0]]
    part = fm.seam_part[fm.seam_ring == 0]
    names = [str(n) for n in model.keypoint_names]
    chin = out.keypoints[names.index("face70.Jaw8")]
    nose = out.keypoints[names.index("face70.Nostril2")]
    neck = out.verts[ring0[part == PART_FACE], 1]  # model frame: +y up
    assert neck.mean() < chin[1] and neck.max() < nose[1] - 0.03
    wrist = out.keypoints[names.index("hand_left.Wrist")]
    assert np.linalg.norm(out.verts[ring0[part == PART_HAND_LEFT]] - wrist, axis=1).max() < 0.06
    assert seam_gap(fm, out.verts).max() <= 0.002
