"""The `adam` config section: off by default, its model must be the fit stages' when the build is on."""

from __future__ import annotations

from typing import get_args

import pytest
from pydantic import ValidationError
from totalcapture.schemas.adam import AdamFitModel, AdamTargetsConfig
from totalcapture.schemas.config import BUNDLED_FIT_MODELS, PipelineConfig


def test_the_build_is_off_by_default_and_turned_on_by_a_flag():
    assert PipelineConfig().adam.build is False
    cfg = PipelineConfig.model_validate({"adam": {"build": True}})
    assert cfg.adam.build and cfg.adam.model == "frankenstein" and cfg.adam.shape.components == 40
    assert set(get_args(AdamFitModel)) == set(BUNDLED_FIT_MODELS)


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
