"""Stage code versions: the checked-in lock matches the code, a code change without a version bump fails, and only
real changes move a stage (not docstrings, comments or formatting; a config section's edit only its own stages).

Edits are made to source text in memory (`stage_sources(stage, sources={module: text})`), never to the files."""

import ast
import importlib
import sys
import textwrap
from functools import cache

import pytest
from totalcapture.pipeline.engine import versions
from totalcapture.pipeline.engine.graph import Stage
from totalcapture.pipeline.stages import STAGES
from totalcapture.schemas.data_manifest import ArrayDecl

FLOW = "totalcapture.tasks.capture.flow"
CONFIG = "totalcapture.schemas.config"
FLOW_STAGES = {"flow_1", "flow_2", "flow_3"}
FLOW_SECTION_STAGES = FLOW_STAGES | {"joint_uncertainty"}
"""The stages whose config section is `flow` (joint_uncertainty reads the final fit's)."""


def _stage(name):
    return next(s for s in STAGES if s.name == name)


@cache
def _baseline() -> dict[str, str]:
    return {s.name: versions.sources_hash(versions.stage_sources(s)) for s in STAGES}


def _moved(sources: dict[str, str]) -> set[str]:
    """The stages whose lock entry the edited `sources` (module -> text) would change."""
    return {s.name for s in STAGES if versions.sources_hash(versions.stage_sources(s, sources)) != _baseline()[s.name]}


def _text(module: str) -> str:
    return versions._module_file(module).read_text(encoding="utf-8")


def _replace(text: str, node: ast.AST, new: str) -> str:
    """`text` with the source of `node` replaced by `new`."""
    data = text.encode()  # offsets are in UTF-8 bytes
    starts = [0]
    for line in text.splitlines(keepends=True):
        starts.append(starts[-1] + len(line.encode()))
    a, b = starts[node.lineno - 1] + node.col_offset, starts[node.end_lineno - 1] + node.end_col_offset
    return (data[:a] + new.encode() + data[b:]).decode()


def _class(tree: ast.Module, name: str) -> ast.ClassDef:
    return next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == name)


def _first_default(text: str, cls: str) -> str:
    """`text` with the first numeric `Field(<default>, ...)` of class `cls` changed (its value plus one)."""
    for node in _class(ast.parse(text), cls).body:
        if isinstance(node, ast.AnnAssign) and isinstance(node.value, ast.Call) and node.value.args:
            default = node.value.args[0]
            if isinstance(default, ast.Constant) and type(default.value) in (int, float):
                return _replace(text, default, repr(default.value + 1))
    raise AssertionError(f"no numeric Field default in {cls}")


def test_the_lock_matches_the_code():
    problems = versions.check(STAGES, versions.read_lock())
    assert problems == [], "\n".join(problems)


def test_fit_stages_depend_on_the_fitting_and_model_code_not_on_the_engine():
    fit = versions.stage_sources(_stage("fit_icp_1"))
    assert "totalcapture.tasks.capture.fitting" in fit and "totalcapture.tasks.models.lbs" in fit
    assert not any(m.startswith("totalcapture.pipeline.engine") for m in fit)
    tri = versions.stage_sources(_stage("triangulate"))
    assert "totalcapture.tasks.capture.triangulation" in tri and "totalcapture.tasks.capture.fitting" not in tri


def test_stages_depend_on_their_own_config_model_not_on_the_whole_config_module():
    for s in STAGES:
        sources = versions.stage_sources(s)
        assert CONFIG not in sources, s.name
        assert f"config:{versions._section_class(s.config_section).__name__}" in sources, s.name
    fit = versions.stage_sources(_stage("fit_torso"))
    # fitting.py builds a FitWeightsConfig() at run time, so it counts; FitIcpConfig is only in its annotations
    assert f"{CONFIG}:FitWeightsConfig" in fit and f"{CONFIG}:FitIcpConfig" not in fit
    assert "totalcapture.schemas.base" in fit  # StrictModel, the base of every config model


def test_docstring_comment_and_formatting_edits_move_no_stage():
    for module in (FLOW, CONFIG):
        text = _text(module)
        tree = ast.parse(text)
        function = next(n for n in ast.walk(tree) if isinstance(n, ast.FunctionDef) and ast.get_docstring(n))
        doc = function.body[0].value
        edits = {
            "module docstring": text.replace('"""', '"""Edited. ', 1),
            "function docstring": _replace(text, doc, repr(ast.get_docstring(function, clean=False) + " Edited.")),
            "comment": "".join(
                line.replace("\n", "  # an edited comment\n") if line.startswith(("import ", "from ")) else line
                for line in text.replace("\ndef ", "\n# a new comment\ndef ", 1).splitlines(keepends=True)
            ),
            "reformat": ast.unparse(tree),  # every line laid out anew, quotes normalised, comments gone
        }
        for what, edited in edits.items():
            assert edited != text, (module, what)
            assert _moved({module: edited}) == set(), (module, what)
    # the config models' field docstrings are descriptions, not code
    text = _text(CONFIG)
    body = _class(ast.parse(text), "FlowConfig").body
    field_doc = next(
        b for a, b in zip(body, body[1:]) if isinstance(a, ast.AnnAssign) and versions._is_string_statement(b)
    )
    assert _moved({CONFIG: _replace(text, field_doc.value, repr("Edited."))}) == set()


def test_every_module_behind_the_stages_reformatted_moves_no_stage():
    modules = {m for s in STAGES for m in versions.stage_sources(s) if ":" not in m} | {CONFIG}
    edited = {}
    for m in modules:
        tree = ast.parse(_text(m))
        for node in ast.walk(tree):  # every docstring edited too
            body = getattr(node, "body", None)
            if isinstance(body, list) and body and versions._is_string_statement(body[0]):
                body[0].value.value += " (edited)"
        edited[m] = ast.unparse(tree)
    assert _moved(edited) == set()


def test_one_operator_in_the_flow_code_moves_exactly_the_flow_stages():
    # a module counts whole: the stages whose closure holds tasks/capture/flow.py are the flow passes only because
    # every stage family has its own adapter module (identity's is not the flow passes' temporal.py)
    importers = {s.name for s in STAGES if FLOW in versions.stage_sources(s)}
    assert importers == FLOW_STAGES
    text = _text(FLOW)
    plus = next(n for n in ast.walk(ast.parse(text)) if isinstance(n, ast.BinOp) and isinstance(n.op, ast.Add))
    lines = [line.encode() for line in text.splitlines(keepends=True)]  # offsets are in UTF-8 bytes
    line = lines[plus.lineno - 1]
    assert plus.left.end_lineno == plus.lineno == plus.right.lineno
    at = line.index(b"+", plus.left.end_col_offset)
    assert at < plus.right.col_offset
    lines[plus.lineno - 1] = line[:at] + b"-" + line[at + 1 :]
    assert _moved({FLOW: b"".join(lines).decode()}) == importers


def test_a_config_section_edit_moves_only_the_stages_of_that_section():
    text = _text(CONFIG)
    assert _stage("flow_1").config_section == "flow"
    assert _moved({CONFIG: _first_default(text, "FlowConfig")}) == FLOW_SECTION_STAGES
    assert _moved({CONFIG: _first_default(text, "DetectConfig")}) == {"detect"}
    assert _moved({CONFIG: _first_default(text, "PointcloudConfig")}) == {"pointcloud"}
    # a base class moves the sections derived from it: identity and flow are FitIcpConfig's
    assert (
        _moved({CONFIG: _first_default(text, "FitIcpConfig")})
        == {"fit_icp_1", "fit_icp_2", "identity"} | FLOW_SECTION_STAGES
    )
    # PipelineConfig itself: its validators change the values a stage receives, which are in the stage's cache key
    pipeline = _class(ast.parse(text), "PipelineConfig")
    validator = next(n for n in pipeline.body if isinstance(n, ast.FunctionDef) and n.name == "_check")
    message = next(n for n in ast.walk(validator) if isinstance(n, ast.Constant) and isinstance(n.value, str))
    assert _moved({CONFIG: _replace(text, message, repr(message.value + "!"))}) == set()


def _toy_stage(module, version):
    x = ArrayDecl(dims=("frame",), dtype="float32", chunks=(1,))
    return Stage(
        name="toy",
        func=module.run,
        inputs={},
        outputs={"x": x},
        config_section="triangulate",
        version=version,
        dim_sizes=module.sizes,
    )


def test_a_code_change_without_a_version_bump_fails(tmp_path, monkeypatch):
    src = tmp_path / "toy_stage_module.py"
    body = textwrap.dedent('''
        """A toy stage."""
        from totalcapture.schemas.config import FACE_CONTOUR_SIGMA, FlowConfig
        from totalcapture.tasks.geometry import rotations

        def run(config: FlowConfig):
            return {"x": 1.0 * FACE_CONTOUR_SIGMA}

        def sizes(ctx, config):
            return {}
    ''')
    src.write_text(body)
    monkeypatch.syspath_prepend(str(tmp_path))
    module = importlib.import_module("toy_stage_module")
    versions._module_file.cache_clear()
    try:
        lock = versions.update([_toy_stage(module, "1")], {}, set())
        modules = lock["toy"]["modules"]
        assert "totalcapture.tasks.geometry.rotations" in modules and "config:TriangulateConfig" in modules
        assert f"{CONFIG}:FACE_CONTOUR_SIGMA" in modules and f"{CONFIG}:FlowConfig" not in modules  # annotation only
        assert versions.check([_toy_stage(module, "1")], lock) == []
        src.write_text(body.replace("A toy stage.", "A toy stage, edited.").replace("return {", "return {  # edit\n"))
        assert versions.check([_toy_stage(module, "1")], lock) == []
        src.write_text(body.replace('{"x": 1.0', '{"x": 2.0'))
        (problem,) = versions.check([_toy_stage(module, "1")], lock)
        assert "code changed (toy_stage_module) but its version is still '1'" in problem
        with pytest.raises(SystemExit, match=r"changed at the same version"):
            versions.update([_toy_stage(module, "1")], lock, set())
        (problem,) = versions.check([_toy_stage(module, "2")], lock)
        assert "version '1' -> '2' is not recorded" in problem
        bumped = versions.update([_toy_stage(module, "2")], lock, set())
        assert versions.check([_toy_stage(module, "2")], bumped) == []
        refactored = versions.update([_toy_stage(module, "1")], lock, {"toy"})  # same results, new code: allowed
        assert versions.check([_toy_stage(module, "1")], refactored) == []
    finally:
        sys.modules.pop("toy_stage_module", None)
        versions._module_file.cache_clear()
