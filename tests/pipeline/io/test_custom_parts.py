"""Fitting a user's licensed parts: SMPL / FLAME / MANO files (synthetic, in their public .npz layouts) stitched
into a Frankenstein through the config and `totalcapture run --model-parts`, with cache keys that follow the files."""

from __future__ import annotations

import numpy as np
import pytest
import yaml
from model_layouts import write_smpl_layout
from totalcapture.pipeline.cli import _load_config, main
from totalcapture.pipeline.engine.runner import store_location
from totalcapture.pipeline.engine.store import ArtifactStore
from totalcapture.pipeline.io.model_files import ModelFileError
from totalcapture.pipeline.io.models import custom_frankenstein, resolve_model_parts
from totalcapture.schemas.config import ModelPartsConfig, PipelineConfig
from totalcapture.schemas.keypoints import TOTAL_137
from totalcapture.tasks.models.synthetic import make_body, make_face, make_hand

# the synthetic body has 19 joints, so the SMPL reader names them joint_<j>
OPTIONS = {
    "body_identity": 4,
    "face_identity": 5,
    "face_expression": 4,
    "face_attach": "joint_12",
    "hand_left_attach": "joint_15",
    "hand_right_attach": "joint_16",
}


@pytest.fixture
def part_files(tmp_path):
    face = make_face()
    files = {
        "body": write_smpl_layout(tmp_path / "smpl.npz", make_body()),
        "face": write_smpl_layout(tmp_path / "flame.npz", face, extra_dirs=face.exprdirs),
        "hand_left": write_smpl_layout(tmp_path / "mano_l.npz", make_hand("left")),
        "hand_right": write_smpl_layout(tmp_path / "mano_r.npz", make_hand("right")),
    }
    return files


def _instances(work, stage):
    return ArtifactStore(store_location(str(work)), create=False).instances(stage)


def test_run_fits_a_frankenstein_of_the_users_parts(part_files, sample_seq, tmp_path):
    cfg = tmp_path / "parts.yaml"
    cfg.write_text(
        yaml.safe_dump(
            {
                s: {"model": "custom", "parts": {"body": {"path": "placeholder.npz"}, **OPTIONS}}
                for s in ("fit_torso", "fit_keypoints", "fit_icp")
            }
        )
    )
    spec = ",".join(f"{role}={path}" for role, path in part_files.items())
    work = tmp_path / "work"
    args = [
        "run",
        str(sample_seq),
        "--work",
        str(work),
        "--config",
        str(cfg),
        "--model-parts",
        spec,
        "--until",
        "fit_keypoints",
        "--frames",
        "0:2",
        "--scheduler",
        "synchronous",
        "--no-progress",
    ]
    assert main(args) == 0
    (inst,) = _instances(work, "fit_keypoints")
    parts = inst.attrs["config"]["parts"]
    assert parts["face_identity"] == 5 and parts["face"]["path"] == str(part_files["face"].resolve())
    assert all(len(parts[r]["sha256"]) == 64 for r in part_files)
    fm = custom_frankenstein(ModelPartsConfig.model_validate(parts))
    assert fm.part_names == ("body", "face", "hand_left", "hand_right")
    assert list(fm.model.keypoint_names) == list(TOTAL_137.names)  # transferred from the ground-truth model
    from totalcapture.pipeline.engine.runner import read_output

    verts = np.stack([read_output(inst, "vertices", i) for i in range(2)])  # derived from the custom model's params
    assert verts.shape[-2:] == (fm.model.num_verts_out, 3) and np.isfinite(verts).all()

    # an edited part file: new fit instances, the upstream stages are reused
    face = make_face(seed=1)
    write_smpl_layout(part_files["face"], face, extra_dirs=face.exprdirs)
    assert main(args) == 0
    assert len(_instances(work, "fit_torso")) == 2 and len(_instances(work, "triangulate")) == 1


def test_part_files_are_resolved_and_checked(part_files, tmp_path):
    parts = ModelPartsConfig.model_validate({**{r: {"path": p} for r, p in part_files.items()}, **OPTIONS})
    with pytest.raises(ModelFileError, match=r"smpl\.npz: body part file has no sha256 in the config"):
        custom_frankenstein(parts)
    config = resolve_model_parts(PipelineConfig().with_parts(parts))
    resolved = config.fit_icp.parts
    assert resolved.body.path.is_absolute() and resolved == config.fit_torso.parts
    assert _load_config(None, parts) == config  # what `run --model-parts` gives
    part_files["hand_left"].write_bytes(part_files["hand_left"].read_bytes() + b"\0")
    with pytest.raises(ModelFileError, match=r"mano_l\.npz: hand_left part file changed: sha256 [0-9a-f]{64}"):
        resolve_model_parts(config)
    with pytest.raises(ModelFileError, match=r"missing\.npz: body part file not found"):
        resolve_model_parts(PipelineConfig().with_parts(ModelPartsConfig(body={"path": tmp_path / "missing.npz"})))


def test_custom_model_config_is_consistent():
    with pytest.raises(ValueError, match="`parts` \\(the part files\\) goes with `model: custom`"):
        PipelineConfig.model_validate({"fit_torso": {"model": "custom"}})
    parts = {"body": {"path": "a.npz"}}
    with pytest.raises(ValueError, match="every fit stage must fit the same model"):
        PipelineConfig.model_validate({"fit_torso": {"model": "custom", "parts": parts}})
    other = {"body": {"path": "b.npz"}}
    data = {s: {"model": "custom", "parts": parts} for s in ("fit_torso", "fit_keypoints")}
    with pytest.raises(ValueError, match="every fit stage must fit the same parts"):
        PipelineConfig.model_validate({**data, "fit_icp": {"model": "custom", "parts": other}})
    with pytest.raises(ValueError, match="sha256"):
        ModelPartsConfig.model_validate({"body": {"path": "a.npz", "sha256": "abc"}})
    assert (
        PipelineConfig().with_parts(ModelPartsConfig(body=parts["body"])).with_model("body_only").fit_icp.parts is None
    )
