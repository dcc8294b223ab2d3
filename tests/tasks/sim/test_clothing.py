"""Clothing stays where clothes go: no shirt over the face, the torso and shoulders still covered."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree
from totalcapture.schemas.keypoints import BODY_25, TOTAL_137
from totalcapture.tasks.models.lbs import forward, rest_shape
from totalcapture.tasks.sim.clothing import SEG_HEAD, dress, random_garments, segment_body
from totalcapture.tasks.sim.render import REGION_SHIRT


@pytest.fixture(scope="module")
def gt_model():
    from totalcapture.pipeline.sim.simulate import GROUNDTRUTH_MODEL, load_groundtruth_model

    if not GROUNDTRUTH_MODEL.exists():
        pytest.skip("assets/anny_groundtruth.npz missing")
    return load_groundtruth_model()


def _rest_bodies(model, n=6, seed=0):
    """(rest vertices, rest keypoints) of `n` random identities (body identity ~ N(0, 1.5^2))."""
    rng = np.random.default_rng(seed)
    sl = model.param_slices["body_identity"]
    for _ in range(n):
        p = model.default_params()
        p[sl] = np.clip(rng.normal(scale=1.5, size=sl.stop - sl.start), -3.5, 3.5)
        yield rest_shape(model, p)[0], forward(model, p).keypoints


def test_shirt_never_covers_the_face_but_covers_the_torso(gt_model):
    """Before the fix the torso's wide radius at the neck put a 1-4 cm shirt over the chin, mouth and nose of
    about a third of the subjects' faces (1,100-1,400 vertices within 3 cm of a face landmark on the suite's
    test subjects), hiding the face landmarks from every view."""
    for i, (verts, kp) in enumerate(_rest_bodies(gt_model)):
        seg = segment_body(verts, kp)
        garments = random_garments(np.random.default_rng(100 + i))
        cloth = dress(verts, gt_model.faces, kp, garments, seg=seg)
        face = kp[TOTAL_137.slices["face70"]]
        near_face = cKDTree(face).query(verts)[0] < 0.03
        assert near_face.sum() > 1000
        assert not (near_face & (cloth.region == REGION_SHIRT)).any(), i
        assert (seg.segment[near_face] == SEG_HEAD).all(), i
        lower_face = face[np.r_[0:17, 27:36, 48:68]]  # jaw line, nose, mouth (the brows may meet the hair)
        bare = cKDTree(lower_face).query(verts)[0] < 0.03
        assert np.abs(cloth.displacement[bare]).max() < 1e-9, i
        # the upper chest (a band 5-15 cm below the neck keypoint, within 12 cm of the midline) is still shirt
        neck = kp[BODY_25.index("Neck")]
        rel = verts - neck
        below = -(rel @ seg.up)
        horizontal = np.linalg.norm(rel - np.outer(rel @ seg.up, seg.up), axis=1)
        chest = (below > 0.05) & (below < 0.15) & (horizontal < 0.12)
        assert chest.sum() > 20
        assert (cloth.region[chest] == REGION_SHIRT).mean() > 0.95, i
        # and so are the shoulders' tops
        for name in ("RShoulder", "LShoulder"):
            top = np.argsort(np.linalg.norm(verts - kp[BODY_25.index(name)], axis=1))[:30]
            assert (cloth.region[top] == REGION_SHIRT).mean() > 0.9, (i, name)
