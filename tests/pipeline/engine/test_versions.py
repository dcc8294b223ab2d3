"""Stage code versions: the checked-in lock matches the code, and a code change without a version bump fails."""

import importlib
import sys
import textwrap

import pytest
from totalcapture.pipeline.engine import versions
from totalcapture.pipeline.engine.graph import Stage
from totalcapture.pipeline.stages import STAGES


def test_the_lock_matches_the_code():
    problems = versions.check(STAGES, versions.read_lock())
    assert problems == [], "\n".join(problems)


def test_fit_stages_depend_on_the_fitting_and_model_code_not_on_the_engine():
    fit = versions.stage_sources(next(s for s in STAGES if s.name == "fit_icp_1"))
    assert "totalcapture.tasks.capture.fitting" in fit and "totalcapture.tasks.models.lbs" in fit
    assert not any(m.startswith("totalcapture.pipeline.engine") for m in fit)
    tri = versions.stage_sources(next(s for s in STAGES if s.name == "triangulate"))
    assert "totalcapture.tasks.capture.triangulation" in tri and "totalcapture.tasks.capture.fitting" not in tri


def _toy_stage(module, version):
    return Stage("toy", module.run, {}, ("x",), "triangulate", version, module.sizes)


def test_a_code_change_without_a_version_bump_fails(tmp_path, monkeypatch):
    src = tmp_path / "toy_stage_module.py"
    body = textwrap.dedent("""
        from totalcapture.tasks.geometry import rotations

        def run(config):
            return {"x": 1.0}

        def sizes(ctx, config):
            return {}
    """)
    src.write_text(body)
    monkeypatch.syspath_prepend(str(tmp_path))
    module = importlib.import_module("toy_stage_module")
    versions._module_file.cache_clear()
    lock = versions.update([_toy_stage(module, "1")], {}, set())
    assert "totalcapture.tasks.geometry.rotations" in lock["toy"]["modules"]
    assert versions.check([_toy_stage(module, "1")], lock) == []
    src.write_text(body.replace('{"x": 1.0}', '{"x": 2.0}'))
    (problem,) = versions.check([_toy_stage(module, "1")], lock)
    assert "code changed (toy_stage_module) but its version is still '1'" in problem
    with pytest.raises(SystemExit, match=r"changed at the same version"):
        versions.update([_toy_stage(module, "1")], lock, set())
    (problem,) = versions.check([_toy_stage(module, "2")], lock)
    assert "version '1' -> '2' is not recorded" in problem
    bumped = versions.update([_toy_stage(module, "2")], lock, set())
    assert versions.check([_toy_stage(module, "2")], bumped) == []
    refactored = versions.update([_toy_stage(module, "1")], lock, {"toy"})  # same results, new code: allowed, named
    assert versions.check([_toy_stage(module, "1")], refactored) == []
    sys.modules.pop("toy_stage_module", None)
