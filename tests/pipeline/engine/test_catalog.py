"""The stage table is the one source of the array declarations: `data_manifest.yaml`'s `artifacts` are generated
from it and agree with it, and `totalcapture stages` prints it."""

from __future__ import annotations

import json

import pytest
import yaml
from totalcapture.pipeline.cli import main
from totalcapture.pipeline.engine.runner import DATA_MANIFEST, load_data_manifest
from totalcapture.pipeline.stages import STAGES
from totalcapture.pipeline.stages.catalog import manifest_text, write_manifest


def test_the_committed_manifest_is_generated_from_the_table():
    current = DATA_MANIFEST.read_text(encoding="utf-8")
    assert manifest_text(STAGES, current) == current, (
        "data_manifest.yaml differs from the stage table: run `totalcapture stages --write-manifest`"
    )
    loaded = load_data_manifest()
    assert list(loaded.artifacts) == [s.name for s in STAGES]
    for s in STAGES:
        assert loaded.artifacts[s.name] == s.outputs, s.name
    assert loaded.assets, "the hand-kept assets section is carried over"


def test_writing_the_manifest_regenerates_artifacts_and_keeps_assets(tmp_path):
    current = DATA_MANIFEST.read_text(encoding="utf-8")
    stale = tmp_path / "data_manifest.yaml"
    stale.write_text(current.replace("dtype: float64", "dtype: float32", 1), encoding="utf-8")
    assert write_manifest(STAGES, stale) and stale.read_text(encoding="utf-8") == current
    assert not write_manifest(STAGES, stale)
    data = yaml.safe_load(current)
    assert set(data) == {"artifacts", "assets"}
    generated = current.split("\nassets:")[0]
    assert not any(
        line.lstrip().startswith(("<<", "&")) or ": &" in line or ": *" in line for line in generated.splitlines()
    ), "no YAML anchors or aliases"
    with pytest.raises(ValueError, match="no top-level `assets:` section"):
        manifest_text(STAGES, "artifacts: {}\n")


def test_every_stage_has_a_literal_declaration():
    """`grep flow_2` lands on its declaration: every stage's name is written literally in the table's source."""
    from totalcapture.pipeline import stages

    source = open(stages.__file__, encoding="utf-8").read()
    for s in STAGES:
        assert f'"{s.name}"' in source, s.name


def test_the_stages_command_prints_the_table(capsys):
    assert main(["stages"]) == 0
    text = capsys.readouterr().out
    flow_2 = next(s for s in STAGES if s.name == "flow_2")
    assert f"flow_2  [frame, config: flow, block: 16, version {flow_2.version}]" in text
    assert "in   filled_before    <- flow_1.filled (optional)" in text
    assert "out  params                   (frame, person, param) float64" in text
    assert "adam_shape  [reduction over dataset, config: adam, block: -" in text
    assert main(["stages", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["name"] for r in rows] == [s.name for s in STAGES]
    flow_2 = rows[[r["name"] for r in rows].index("flow_2")]
    assert flow_2["version"] == next(s for s in STAGES if s.name == "flow_2").version
    assert flow_2["inputs"]["params"] == "flow_1.params [-1, 0, 1] (optional)"
    assert flow_2["outputs"]["propagated"] == "(frame, person, candidate, flow_vertex, xyz) float32"
