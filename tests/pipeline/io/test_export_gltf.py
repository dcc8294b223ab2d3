"""glTF export: Khronos validator, re-posing from the file's own data, skin weights, bad input."""

import json
import logging
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from export_fixtures import synthetic_motion
from gltf_sampling import pose_glb
from totalcapture.pipeline.io.export_gltf import top_influences, write_glb
from totalcapture.pipeline.io.models import body_only_model, default_frankenstein
from totalcapture.pipeline.io.params import WORLD_TO_YUP, ExportError
from totalcapture.tasks.models.lbs import forward

ROOT = Path(__file__).resolve().parents[3]
NODE_MODULES = Path(os.environ.get("TOTALCAPTURE_NODE_MODULES", ROOT / ".cache" / "node" / "node_modules"))


@pytest.fixture(scope="module")
def glb(tmp_path_factory):
    motion = synthetic_motion(default_frankenstein().model)
    path = tmp_path_factory.mktemp("glb") / "motion.glb"
    write_glb(path, motion)
    return path, motion


def test_glb_passes_the_khronos_validator(glb):
    if shutil.which("node") is None or not (NODE_MODULES / "gltf-validator").is_dir():
        pytest.skip(
            f"node or the npm package gltf-validator missing (install with .ci/web-deps.sh into {NODE_MODULES})"
        )
    run = subprocess.run(
        ["node", str(Path(__file__).with_name("validate_gltf.cjs")), str(glb[0])],
        capture_output=True,
        text=True,
        env={**os.environ, "NODE_PATH": str(NODE_MODULES)},
        timeout=60,
        check=False,
    )
    assert run.returncode == 0, run.stderr
    report = json.loads(run.stdout)
    assert report["issues"]["numErrors"] == 0, report["issues"]["messages"][:5]
    assert report["issues"]["numWarnings"] == 0, report["issues"]["messages"][:5]
    info = report["info"]
    assert info["hasSkins"] and info["hasMorphTargets"] and info["animationCount"] == 1 and info["maxInfluences"] == 4


def test_glb_reposes_to_the_model_mesh_within_1mm(glb):
    path, motion = glb
    for i in range(motion.num_frames):
        verts = pose_glb(path, i / motion.fps)
        expected = forward(motion.model, motion.params[i]).verts @ WORLD_TO_YUP.T
        err = np.linalg.norm(verts - expected, axis=1)
        assert err.max() < 1e-3, (i, err.max())
    # y-up: the head is above the feet
    assert np.ptp(verts[:, 1]) > 1.0 and verts[:, 1].max() > 0


def test_glb_has_the_skeleton_with_fingers_and_face_morphs(glb):
    import pygltflib

    path, motion = glb
    gltf = pygltflib.GLTF2().load(str(path))
    names = {n.name for n in gltf.nodes}
    assert {str(n) for n in motion.model.joint_names} <= names
    assert len(gltf.skins[0].joints) == motion.model.num_joints
    targets = gltf.meshes[0].extras["targetNames"]
    assert sum(t.startswith("expression_") for t in targets) == motion.model.num_expression
    paths = {c.target.path for c in gltf.animations[0].channels}
    assert paths == {"translation", "rotation", "scale", "weights"}


def test_top_influences_keep_four_renormalized():
    import scipy.sparse as sp

    w = sp.csr_array(np.array([[0.5, 0.2, 0.1, 0.1, 0.1, 0.0], [1.0, 0, 0, 0, 0, 0], [0, 0, 0.3, 0.7, 0, 0]]))
    joints, weights = top_influences(w, 4)
    assert joints.dtype == np.uint16 and weights.dtype == np.float32
    assert np.all(weights.sum(axis=1, dtype=np.float32) == np.float32(1))
    assert joints[0, 0] == 0 and weights[0, 0] == pytest.approx(0.5 / 0.9, abs=1e-6)
    assert joints[2, 0] == 3 and joints[2, 1] == 2 and weights[2, 2] == 0


def test_glb_never_overwrites_without_force(glb):
    path, motion = glb
    with pytest.raises(ExportError, match="exists; pass --force"):
        write_glb(path, motion)


def test_glb_of_a_model_without_expressions_says_so(tmp_path, caplog):
    motion = synthetic_motion(body_only_model(), n_frames=2, name="body_only")
    with caplog.at_level(logging.WARNING):
        stats = write_glb(tmp_path / "body.glb", motion)
    assert "no expression blendshapes" in caplog.text
    assert stats.morph_targets == motion.model.num_identity  # only the identity variation is morphed
