"""The Adam model file: round trip, and a clear error (naming the file and the problem) for a file that does not match
what the code expects."""

import numpy as np
import pytest
from adam_toys import synthetic_build_inputs
from totalcapture.pipeline.io.model_files import ModelFileError, load_adam, read_npz, save_adam, save_model
from totalcapture.tasks.models import lbs
from totalcapture.tasks.models.adam import ADAM_FORMAT_VERSION, build_adam, seam_loops_of


@pytest.fixture(scope="module")
def adam():
    rng = np.random.default_rng(0)
    fm, space = synthetic_build_inputs(rng)
    m = fm.model
    return build_adam(
        m,
        seam_loops_of(fm),
        space.mean,
        space.components,
        space.stddev,
        space.explained_variance_ratio,
        joint_samples=8,
    )


def test_round_trip(adam, tmp_path):
    path = save_adam(tmp_path / "adam.npz", adam)
    back = load_adam(path)
    a, b = adam.model, back.model
    p = a.default_params() + np.random.default_rng(1).normal(size=a.num_params) * 0.1
    np.testing.assert_array_equal(lbs.forward(a, p).verts, lbs.forward(b, p).verts)
    np.testing.assert_array_equal(back.source_vertex, adam.source_vertex)
    np.testing.assert_array_equal(back.shape_stddev, adam.shape_stddev)
    assert back.open_loops == adam.open_loops and b.metadata["kind"] == "adam"
    assert int(read_npz(path)["adam_format_version"]) == ADAM_FORMAT_VERSION


def _rewrite(path, out, **changes):
    arrays = read_npz(path)
    for k, v in changes.items():
        if v is None:
            del arrays[k]
        else:
            arrays[k] = v
    np.savez(out, **arrays)
    return out


def test_files_that_do_not_match_the_code_are_clear_errors(adam, tmp_path):
    good = save_adam(tmp_path / "adam.npz", adam)
    plain = save_model(tmp_path / "plain.npz", adam.model)
    with pytest.raises(
        ModelFileError,
        match=r"plain\.npz: not an Adam model file \(no 'adam_format_version'; looks "
        r"like a plain model file\)",
    ):
        load_adam(plain)
    future = _rewrite(good, tmp_path / "future.npz", adam_format_version=np.asarray(ADAM_FORMAT_VERSION + 1))
    with pytest.raises(
        ModelFileError,
        match=rf"future\.npz: Adam format version {ADAM_FORMAT_VERSION + 1}, this code "
        rf"reads version {ADAM_FORMAT_VERSION}",
    ):
        load_adam(future)
    cut = _rewrite(good, tmp_path / "cut.npz", adam_source_vertex=np.arange(3))
    with pytest.raises(ModelFileError, match=r"cut\.npz: array 'adam_source_vertex' has shape \(3,\), expected"):
        load_adam(cut)
    gone = _rewrite(good, tmp_path / "gone.npz", adam_shape_stddev=None)
    with pytest.raises(ModelFileError, match=r"gone\.npz: missing array 'adam_shape_stddev'"):
        load_adam(gone)
    shapes = _rewrite(good, tmp_path / "shapes.npz", shapedirs=np.zeros((5, 3, 4)))
    with pytest.raises(ModelFileError, match=r"shapes\.npz: shapedirs: shape \(5, 3, 4\)"):
        load_adam(shapes)
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(ModelFileError, match=r"junk\.npz: not a readable \.npz file"):
        load_adam(tmp_path / "junk.npz")
    with pytest.raises(ModelFileError, match=r"missing\.npz: model file not found"):
        load_adam(tmp_path / "missing.npz")


def test_fitting_a_missing_or_wrong_adam_file_names_it(adam, tmp_path, monkeypatch):
    from totalcapture.pipeline.engine.errors import InputError
    from totalcapture.pipeline.io import models
    from totalcapture.pipeline.stages.fit import fit_model
    from totalcapture.schemas.config import ModelPartFile, PipelineConfig

    monkeypatch.setattr(models, "ASSETS", tmp_path)
    models.adam_model.cache_clear()  # the bundled one may be loaded already
    with pytest.raises(
        FileNotFoundError,
        match=r"adam\.npz: the bundled Adam model is missing; build one with "
        r"`totalcapture adam build",
    ):
        models.get_model("adam")
    plain = save_model(tmp_path / "plain.npz", adam.model)
    with pytest.raises(InputError, match=r"plain\.npz: not an Adam model file"):
        fit_model("adam", 10, ModelPartFile(path=plain))
    with pytest.raises(models.ModelFileError, match=r"nothere\.npz: Adam model file not found"):
        models.resolve_model_parts(PipelineConfig().with_model_file(tmp_path / "nothere.npz"))
    good = save_adam(tmp_path / "mine.npz", adam)
    cfg = models.resolve_model_parts(PipelineConfig().with_model_file(good))
    assert cfg.fit_icp.model_file.sha256 == models.file_sha256(good) and cfg.flow.model_file.path.is_absolute()
    model, extras = models.model_of_config(cfg.fit_icp.model_dump(mode="json"))
    assert extras is None and model.num_verts == adam.model.num_verts
    good.write_bytes(plain.read_bytes())  # changed after the config was resolved
    models.adam_model.cache_clear()
    with pytest.raises(models.ModelFileError, match=r"mine\.npz: Adam file changed since the config was resolved"):
        models.model_of_config(cfg.fit_icp.model_dump(mode="json"))
    models.adam_model.cache_clear()


def test_command_line_model_options_select_adam(adam, tmp_path):
    from pathlib import Path

    from totalcapture.pipeline.cli import _load_config, build_parser

    args = build_parser().parse_args(["run", "SEQ", "--work", "W", "--model", "adam"])
    cfg = _load_config(None, args.model)
    assert cfg.fit_torso.model == cfg.flow.model == "adam" and cfg.fit_icp.model_file is None
    path = save_adam(tmp_path / "mine.npz", adam)
    args = build_parser().parse_args(["run", "SEQ", "--work", "W", "--model-file", str(path)])
    assert isinstance(args.model, Path)
    cfg = _load_config(None, args.model)
    assert cfg.identity.model == "adam" and cfg.identity.model_file.path == path.resolve()
    assert len(cfg.fit_keypoints.model_file.sha256) == 64
