"""The `adam` config section: off by default, its model must be the fit stages' when the build is on."""

from __future__ import annotations

from typing import get_args

import pytest
from pydantic import ValidationError
from totalcapture.schemas.adam import AdamFitModel, AdamTargetsConfig
from totalcapture.schemas.config import BUNDLED_FIT_MODELS, FIT_STAGES, PipelineConfig


def test_the_build_is_off_by_default_and_turned_on_by_a_flag():
    assert PipelineConfig().adam.build is False
    cfg = PipelineConfig.model_validate({"adam": {"build": True}})
    assert cfg.adam.build and cfg.adam.model == "frankenstein" and cfg.adam.shape.components == 40
    assert set(get_args(AdamFitModel)) == set(BUNDLED_FIT_MODELS)
    # the default model is Adam; a build learns from Frankenstein fits, so its fit stages fit the Frankenstein
    assert PipelineConfig().fit_icp.model == "adam"
    assert {getattr(cfg, s).model for s in FIT_STAGES} == {"frankenstein"}
    assert cfg == PipelineConfig().with_model("frankenstein").model_copy(update={"adam": cfg.adam})
    with pytest.raises(ValidationError, match=r"adam.model \(frankenstein\) must be .*\(adam\).*--model frankenstein"):
        PipelineConfig.model_validate({"adam": {"build": True}, "fit_icp": {"model": "adam"}})


def test_the_build_model_must_be_the_fit_model():
    body_only = PipelineConfig().with_model("body_only")  # build off: the adam section is not checked
    data = body_only.model_dump(mode="json")
    data["adam"] = {"build": True}
    with pytest.raises(
        ValidationError, match=r"adam.model \(frankenstein\) must be the fit stages' model \(body_only\)"
    ):
        PipelineConfig.model_validate(data)
    data["adam"]["model"] = "body_only"
    assert PipelineConfig.model_validate(data).adam.model == "body_only"


def test_targets_candidates_cover_the_support():
    with pytest.raises(ValidationError, match=r"max_candidates \(16\) must be >= max_support \(32\)"):
        AdamTargetsConfig(max_candidates=16)


def test_fitting_adam_selects_the_bundled_asset_or_a_users_file(tmp_path):
    import yaml

    default = PipelineConfig().model_dump(mode="json")
    assert "model_file" not in default["fit_icp"]  # unset: the other models' configs (and cache keys) are unchanged
    bundled = PipelineConfig().with_model("adam")
    assert bundled.flow.model == "adam" and bundled.fit_icp.model_file is None
    path = tmp_path / "adam.npz"
    (tmp_path / "c.yaml").write_text(
        yaml.safe_dump(
            {
                "fit_torso": {"model": "adam", "model_file": {"path": str(path)}},
                "fit_keypoints": {"model": "adam", "model_file": {"path": str(path)}},
                "fit_icp": {"model": "adam", "model_file": {"path": str(path)}},
            }
        )
    )
    cfg = PipelineConfig.from_yaml(tmp_path / "c.yaml")
    assert cfg.identity.model_file.path == path and cfg.flow.model_file.path == path  # inherited
    assert PipelineConfig.model_validate(cfg.model_dump(mode="json")) == cfg
    assert cfg.with_model("frankenstein").fit_icp.model_file is None
    assert PipelineConfig().with_model_file(path).fit_torso.model == "adam"
    with pytest.raises(ValidationError, match=r"model 'frankenstein' with model_file .*goes with `model: adam` only"):
        PipelineConfig.model_validate({"fit_icp": {"model": "frankenstein", "model_file": {"path": str(path)}}})
    data = PipelineConfig().with_model_file(path).model_dump(mode="json")
    data["flow"]["model_file"] = {"path": str(tmp_path / "other.npz")}
    with pytest.raises(ValidationError, match="every fit stage must fit the same Adam file"):
        PipelineConfig.model_validate(data)
