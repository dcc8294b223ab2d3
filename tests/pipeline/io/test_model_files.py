"""Model files: round trips, bad-file errors, and SMPL / MANO / FLAME layouts stitched into a Frankenstein."""

import numpy as np
import pytest
from model_layouts import write_smpl_layout as _write_smpl_layout
from totalcapture.pipeline.io.model_files import (
    ModelFileError,
    load_flame,
    load_frankenstein,
    load_mano,
    load_model,
    load_smpl,
    model_to_arrays,
    save_frankenstein,
    save_model,
)
from totalcapture.tasks.geometry.rotations import rotvec_to_rotmat
from totalcapture.tasks.models import lbs
from totalcapture.tasks.models.frankenstein import PartSpec, build_frankenstein, fit_similarity, seam_gap
from totalcapture.tasks.models.synthetic import body_region_masks, make_body, make_face, make_hand


def _same_model(a, b):
    for k, v in model_to_arrays(a).items():
        np.testing.assert_array_equal(model_to_arrays(b)[k], v, err_msg=k)


def test_round_trip_part_and_frankenstein(tmp_path):
    body = make_body()
    path = save_model(tmp_path / "body.npz", body)
    _same_model(load_model(path), body)
    m = body_region_masks()
    fm = build_frankenstein(
        body, PartSpec(make_face(), m["face"], "head"), PartSpec(make_hand(), m["hand_left"], "left_wrist")
    )
    fm2 = load_frankenstein(save_frankenstein(tmp_path / "fr.npz", fm))
    _same_model(fm2.model, fm.model)
    np.testing.assert_array_equal(fm2.seam_body_bary, fm.seam_body_bary)
    assert fm2.part_names == fm.part_names
    p = fm.model.default_params() + 0.1
    np.testing.assert_allclose(lbs.forward(fm2.model, p).verts, lbs.forward(fm.model, p).verts)


def test_bad_project_files_name_file_and_array(tmp_path):
    with pytest.raises(ModelFileError, match=r"missing\.npz: model file not found"):
        load_model(tmp_path / "missing.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(ModelFileError, match=r"junk\.npz: not a readable \.npz file"):
        load_model(tmp_path / "junk.npz")
    arrays = model_to_arrays(make_body())
    del arrays["joint_shapedirs"]
    np.savez(tmp_path / "nojsd.npz", **arrays)
    with pytest.raises(ModelFileError, match=r"nojsd\.npz: missing array 'joint_shapedirs'"):
        load_model(tmp_path / "nojsd.npz")
    arrays = model_to_arrays(make_body())
    arrays["shapedirs"] = arrays["shapedirs"][:10]
    np.savez(tmp_path / "short.npz", **arrays)
    with pytest.raises(ModelFileError, match=r"short\.npz: shapedirs: shape \(10, 3, 4\), expected \(544, 3, Ks\)"):
        load_model(tmp_path / "short.npz")


def test_foreign_topology_frankenstein_from_smpl_flame_mano_files(tmp_path):
    body, face = make_body(), make_face()
    smpl = load_smpl(_write_smpl_layout(tmp_path / "smpl.npz", body), num_betas=4)
    flame = load_flame(
        _write_smpl_layout(tmp_path / "flame.npz", face, extra_dirs=face.exprdirs), num_shape=5, num_expression=4
    )
    assert smpl.num_joints == 19 and flame.num_expression == 4 and flame.num_identity == 5
    rng = np.random.default_rng(12)
    masks = body_region_masks()
    specs = {}
    for side in ("left", "right"):
        sim = np.eye(4)
        sim[:3, :3] = 1.2 * rotvec_to_rotmat(rng.normal(size=3))  # delivered in another frame and scale
        sim[:3, 3] = rng.normal(size=3)
        hand = make_hand(side)
        mano = load_mano(_write_smpl_layout(tmp_path / f"mano_{side}.npz", hand, transform=sim), side)
        assert mano.block_sizes[f"hand_{side}_pose"] == 45
        align = fit_similarity(mano.joints_template, hand.joints_template)  # landmark correspondences
        specs[side] = PartSpec(mano, masks[f"hand_{side}"], f"joint_{15 if side == 'left' else 16}", align)
    fm = build_frankenstein(
        smpl, PartSpec(flame, masks["face"], "joint_12"), specs["left"], specs["right"], name="smpl_flame_mano"
    )
    m = fm.model
    np.testing.assert_allclose(m.blend.sum(axis=1), 1.0, atol=1e-12)
    assert seam_gap(fm, lbs.forward(m, m.default_params()).verts).max() <= 2e-3
    p = m.default_params() + rng.normal(size=m.num_params) * 0.2
    p[m.param_slices["hand_left_scale"]] = 1.0
    p[m.param_slices["hand_right_scale"]] = 1.0
    out = lbs.forward(m, p)
    assert np.isfinite(out.verts).all() and out.verts.shape == (m.num_verts_out, 3)
    jac = lbs.keypoint_jacobian(m, out)
    assert jac.shape == (m.num_keypoints, 3, m.num_params) and np.isfinite(jac).all()


def test_licensed_file_errors(tmp_path):
    path = _write_smpl_layout(tmp_path / "smpl.npz", make_body())
    arrays = dict(np.load(path))
    del arrays["kintree_table"]
    np.savez(tmp_path / "nokin.npz", **arrays)
    with pytest.raises(ModelFileError, match=r"nokin\.npz: missing array 'kintree_table'"):
        load_smpl(tmp_path / "nokin.npz")
    arrays = dict(np.load(path))
    arrays["weights"] = arrays["weights"][:, :5]
    np.savez(tmp_path / "badw.npz", **arrays)
    with pytest.raises(ModelFileError, match=r"badw\.npz: array 'weights' has shape \(544, 5\), expected \(544, 19\)"):
        load_smpl(tmp_path / "badw.npz")
    np.savez(tmp_path / "pickled.npz", v_template=np.array([object()], dtype=object))
    with pytest.raises(ModelFileError, match=r"pickled\.npz: holds pickled objects"):
        load_flame(tmp_path / "pickled.npz")
    with pytest.raises(
        ModelFileError,
        match=r"flame\.npz: array 'shapedirs' has 5 components, expected at least num_shape \+ num_expression = 103",
    ):
        load_flame(_write_smpl_layout(tmp_path / "flame.npz", make_face()), num_shape=3)
    with pytest.raises(ValueError, match="side: 'middle', expected 'left' or 'right'"):
        load_mano(path, "middle")
