"""Test helpers: body-model parts written in the public SMPL-family .npz key layout (SMPL, MANO, FLAME)."""

import numpy as np
from totalcapture.tasks.models.frankenstein import align_model


def joint_regressor(verts, joints):
    """(J, V): each joint the mean of its nearest vertices (the tube ring centred on it)."""
    d = np.linalg.norm(verts[None] - joints[:, None], axis=2)
    near = d <= d.min(axis=1, keepdims=True) + 1e-9
    return near / near.sum(axis=1, keepdims=True)


def write_smpl_layout(path, model, extra_dirs=None, transform=None):
    """Write a part in the public SMPL-family .npz key layout (optionally moved by a similarity)."""
    if transform is not None:
        model = align_model(model, transform)
    shapedirs = model.shapedirs if extra_dirs is None else np.concatenate([model.shapedirs, extra_dirs], 2)
    if transform is not None and extra_dirs is not None:
        shapedirs = np.concatenate([model.shapedirs, np.einsum("ab,vbk->vak", transform[:3, :3], extra_dirs)], 2)
    np.savez(
        path,
        v_template=model.verts_template,
        shapedirs=shapedirs,
        J_regressor=joint_regressor(model.verts_template, model.joints_template),
        weights=model.skinning_weights.toarray(),
        kintree_table=np.stack([model.parents, np.arange(model.num_joints)]).astype(np.int64),
        f=model.faces.astype(np.uint32),
        posedirs=np.zeros((model.num_verts, 3, 9)),
    )
    return path
