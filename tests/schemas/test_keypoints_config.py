import numpy as np
import pytest
import yaml
from totalcapture.schemas.config import ConfigError, PipelineConfig
from totalcapture.schemas.keypoints import BODY_25, COCO19, COCO19_TO_BODY25, FACE_70, HAND_21, TOTAL_137


def test_layout_sizes_and_order():
    assert (len(BODY_25), len(HAND_21), len(FACE_70), len(COCO19), len(TOTAL_137)) == (25, 21, 70, 19, 137)
    assert BODY_25.names[8] == "MidHip" and BODY_25.names[24] == "RHeel"
    assert HAND_21.names[4] == "Thumb4" and HAND_21.names[20] == "Little4"
    assert FACE_70.names[68] == "RPupil"


def test_mirror_maps_swap_sides():
    for layout in (BODY_25, FACE_70, COCO19):
        m = np.asarray(layout.mirror)
        assert np.array_equal(m[m], np.arange(len(layout)))
        for i, name in enumerate(layout.names):
            if name.startswith("R") and name[1].isupper():
                # same part on the other side; face contours run in opposite directions (iBUG: 17 <-> 26)
                assert layout.names[m[i]].rstrip("0123456789") == "L" + name[1:].rstrip("0123456789"), name
    assert FACE_70.mirror[0] == 16 and FACE_70.mirror[36] == 45 and FACE_70.mirror[48] == 54
    total = TOTAL_137.mirror
    assert total[TOTAL_137.slices["hand_left"].start] == TOTAL_137.slices["hand_right"].start


def test_coco19_mapping():
    for i, name in enumerate(COCO19.names):
        target = "MidHip" if name == "BodyCenter" else name
        assert BODY_25.names[COCO19_TO_BODY25[i]] == target


def test_config_yaml_round_trip(tmp_path):
    text = PipelineConfig().to_yaml()
    path = tmp_path / "cfg.yaml"
    path.write_text(text)
    assert PipelineConfig.from_yaml(path) == PipelineConfig()
    data = yaml.safe_load(text)
    data["triangulate"]["inlier_threshold_px"] = 20
    path.write_text(yaml.safe_dump(data))
    assert PipelineConfig.from_yaml(path).triangulate.inlier_threshold_px == 20


@pytest.mark.parametrize(
    "body, message",
    [
        ({"triangulate": {"min_confidence": 2.0}}, r"cfg.yaml: invalid config:\n  triangulate.min_confidence"),
        ({"triangulate": {"no_such_param": 1}}, r"triangulate.no_such_param: Extra inputs are not permitted"),
        ({"nonexistent_stage": {}}, r"nonexistent_stage"),
        ([1, 2], r"expected a mapping"),
    ],
)
def test_config_errors_name_file_and_field(tmp_path, body, message):
    path = tmp_path / "cfg.yaml"
    path.write_text(yaml.safe_dump(body))
    with pytest.raises(ConfigError, match=message):
        PipelineConfig.from_yaml(path)


def test_config_missing_and_malformed_file(tmp_path):
    with pytest.raises(ConfigError, match="nope.yaml: cannot read"):
        PipelineConfig.from_yaml(tmp_path / "nope.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("triangulate: [unclosed")
    with pytest.raises(ConfigError, match="bad.yaml: not valid YAML"):
        PipelineConfig.from_yaml(bad)


def test_partial_weights_keep_the_section_defaults(tmp_path):
    path = tmp_path / "partial.yaml"
    path.write_text(yaml.safe_dump({"flow": {"weights": {"sigma_hand": 0.02}}, "fit_keypoints": {"weights": {}}}))
    config = PipelineConfig.from_yaml(path)
    defaults = PipelineConfig()
    assert config.flow.weights.sigma_hand == 0.02
    # the flow section's own defaults (not FitWeightsConfig's) for every sigma the file does not name
    expected = defaults.flow.weights.model_copy(update={"sigma_hand": 0.02})
    assert (
        config.flow.weights == expected
        and config.flow.weights.sigma_icp == 0.02 != defaults.fit_keypoints.weights.sigma_icp
    )
    assert config.fit_keypoints.weights == defaults.fit_keypoints.weights
    path.write_text(yaml.safe_dump({"flow": {"weights": {"sigma_hnad": 0.02}}}))
    with pytest.raises(ConfigError, match="sigma_hnad"):
        PipelineConfig.from_yaml(path)


def test_adam_defaults_to_symmetric_icp(tmp_path):
    """Adam's shape space holds the clothing, so its ICP sections default to icp_inside_weight 1.0 (and a
    standard-normal shape prior, and the hands' sigma 0.007); the Frankenstein's stay at 0.3, and a value the user
    changed survives a switch of model."""
    defaults = PipelineConfig().with_model("frankenstein")
    assert PipelineConfig() == defaults.with_model("adam")  # Adam is the default model
    icp_sections = ("fit_icp", "identity", "flow")
    assert all(getattr(defaults, s).weights.icp_inside_weight == 0.3 for s in icp_sections)
    adam = defaults.with_model("adam")
    assert all(getattr(adam, s).weights.icp_inside_weight == 1.0 for s in icp_sections)
    # nothing else moves, and switching back gives the defaults exactly (same cache keys)
    assert adam.fit_icp.weights.sigma_identity == 1.0 != defaults.fit_icp.weights.sigma_identity
    assert all(getattr(adam, s).weights.sigma_hand == 0.007 for s in icp_sections)
    assert all(getattr(defaults, s).weights.sigma_hand == 0.01 for s in icp_sections)
    restored = adam.fit_icp.weights.model_copy(
        update={"icp_inside_weight": 0.3, "sigma_identity": 0.5, "sigma_hand": 0.01}
    )
    assert restored == defaults.fit_icp.weights
    assert adam.with_model("frankenstein") == defaults
    assert defaults.with_model_file(tmp_path / "a.npz").flow.weights.icp_inside_weight == 1.0
    # a file naming model: adam gets Adam's default, partial weights included; an explicit value is kept
    path = tmp_path / "adam.yaml"
    sections = {s: {"model": "adam"} for s in ("fit_torso", "fit_keypoints", *icp_sections)}
    sections["fit_icp"]["weights"] = {"sigma_icp": 0.01}
    sections["flow"]["weights"] = {"icp_inside_weight": 0.5}
    path.write_text(yaml.safe_dump(sections))
    config = PipelineConfig.from_yaml(path)
    assert config.fit_icp.weights.icp_inside_weight == 1.0 and config.fit_icp.weights.sigma_icp == 0.01
    assert config.identity.weights.icp_inside_weight == 1.0
    assert config.flow.weights.icp_inside_weight == 0.5
    assert config.with_model("frankenstein").flow.weights.icp_inside_weight == 0.5
    assert config.with_model("frankenstein").identity.weights.icp_inside_weight == 0.3
    # the keypoint-only sections have no ICP term: their weights do not depend on the model
    assert adam.fit_keypoints.weights == defaults.fit_keypoints.weights


def test_face_contour_sigma_defaults_and_round_trips(tmp_path):
    """The keypoint and ICP sections loosen the jaw line to 18 mm (the face: 6 mm), for every model; a value set
    by hand survives a switch of model; YAML round trip; bad values are named."""
    from totalcapture.schemas.config import FACE_CONTOUR_SIGMA

    sections = ("fit_keypoints", "fit_icp", "identity", "flow")
    cfg = PipelineConfig().with_model("frankenstein")
    assert all(getattr(cfg, s).weights.sigma_face_contour == FACE_CONTOUR_SIGMA == 0.018 for s in sections)
    assert cfg.fit_torso.weights.sigma_face_contour == cfg.fit_torso.weights.sigma_face == 0.006
    adam = cfg.with_model("adam")
    assert all(getattr(adam, s).weights.sigma_face_contour == 0.018 for s in sections)
    assert adam.with_model("frankenstein") == cfg
    path = tmp_path / "c.yaml"
    path.write_text("fit_icp:\n  weights:\n    sigma_face_contour: 0.006\n")
    mine = PipelineConfig.from_yaml(path)
    assert mine.fit_icp.weights.sigma_face_contour == 0.006 and mine.fit_keypoints.weights.sigma_face_contour == 0.018
    assert mine.fit_icp.weights.icp_inside_weight == 1.0  # the section's other defaults stay (the default Adam's)
    assert PipelineConfig.model_validate(mine.model_dump(mode="json")) == mine
    assert mine.with_model("adam").fit_icp.weights.sigma_face_contour == 0.006
    path.write_text("fit_icp:\n  weights:\n    sigma_face_contour: -1\n")
    with pytest.raises(ConfigError, match="sigma_face_contour"):
        PipelineConfig.from_yaml(path)
