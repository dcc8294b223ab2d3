"""The three bundled models (Frankenstein, body-only, ground truth) agree on their keypoints; Frankenstein C rows and
seams.

Identity: the mean of each model (default params), with the ground-truth identity fitted (least squares in its
basis) to the body part's mean mesh, as the body part was exported from that basis.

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
The Frankenstein's face identity is fitted (least squares) to the ground-truth head at that identity, since the
face part has its own mean. The Frankenstein comparisons currently fail (strict xfail, see FRANKENSTEIN_GAP).
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from schemas.keypoints import TOTAL_137
from tasks import lbs
from tasks.frankenstein import seam_gap

models_mod = pytest.importorskip("pipeline.models")
try:
    FM = models_mod.default_frankenstein()
except FileNotFoundError as err:  # pragma: no cover - assets absent
    pytest.skip(f"bundled models missing: {err}", allow_module_level=True)

NAMES = list(TOTAL_137.names)
FINGER_JOINTS = np.array([n.startswith("hand_") and n[-1] in "123" for n in NAMES])
HANDS = np.array([n.startswith("hand_") for n in NAMES])


@pytest.fixture(scope="module")
def models():
    from pipeline.model_io import read_npz

    fr, body_only, gt = FM.model, models_mod.body_only_model(), models_mod.groundtruth_model()
    body = models_mod.body_part()
    ex = read_npz(models_mod.ASSETS / "anny_body.npz")
    interp = sp.csr_array(
        (ex["interp_data"].astype(np.float64), ex["interp_indices"], ex["interp_indptr"]),
        shape=tuple(ex["interp_shape"]),
    )
    a = (interp @ gt.shapedirs.reshape(gt.num_verts, -1)).reshape(body.num_verts * 3, -1)
    beta = np.linalg.lstsq(a, (body.verts_template - interp @ gt.verts_template).ravel(), rcond=None)[0]
    # the face part has its own mean: fit the Frankenstein's face identity to the ground-truth head at that identity
    head = read_npz(models_mod.ASSETS / "anny_regions.npz")["head_full_index"]
    target = (gt.verts_template + gt.shapedirs @ beta)[head]  # (n, 3)
    f0, f1 = FM.part_vertex_start[FM.part_names.index("face") : FM.part_names.index("face") + 2]
    cols = slice(fr.num_body_identity, fr.num_identity)
    a = fr.shapedirs[f0:f1, :, cols].reshape((f1 - f0) * 3, -1)
    face_beta = np.linalg.lstsq(a, (target - fr.verts_template[f0:f1]).ravel(), rcond=None)[0]
    return {"frankenstein": fr, "body_only": body_only, "groundtruth": gt, "body": body, "gt_beta": beta,
            "face_beta": face_beta}  # fmt: skip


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
    out["frankenstein"][models["frankenstein"].param_slices["face_identity"]] = models["face_beta"]
    gt, bones = models["groundtruth"], dict(models["body"].metadata)["joint_bones"]
    pose = np.zeros((gt.num_joints, 3))
    for jn, rv in rotvec.items():
        pose[gt.joint_index(bones[jn][0])] = rv
    p = gt.pack_params(global_rotation=pose[0], body_pose=pose[gt.block_joints("body_pose")])
    p[gt.param_slices["body_identity"]] = models["gt_beta"]
    out["groundtruth"] = p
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


FRANKENSTEIN_GAP = pytest.mark.xfail(
    strict=True,
    reason="known (reported): with its face identity fitted, the Frankenstein's transferred BODY_25 nose/eyes/ears "
    "are 11-14 mm off and its hands (parts without identity basis) ~10 mm off the ground truth; at zero face "
    "identity the face part's mean is ~15 mm off the body mean",
)
PAIRS = [
    pytest.param(("frankenstein", "body_only"), marks=FRANKENSTEIN_GAP, id="frankenstein-body_only"),
    pytest.param(("frankenstein", "groundtruth"), marks=FRANKENSTEIN_GAP, id="frankenstein-groundtruth"),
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
