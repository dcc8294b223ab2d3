"""`ingest.max_people: auto` (issue 25): the number of people found before planning, single-person sequences
exactly the single-person pipeline, bystanders reported and not fitted, explicit numbers unchanged."""

import json
import logging

import numpy as np
import pytest
from totalcapture.pipeline.engine import graph as G
from totalcapture.pipeline.engine.runner import load_sequences, run_pipeline
from totalcapture.pipeline.io.panoptic import discover_sequence, openpose_path
from totalcapture.pipeline.sim.crowd_sample import write_crowd
from totalcapture.pipeline.stages import STAGES
from totalcapture.pipeline.stages.people_count import resolve_people
from totalcapture.schemas.config import PipelineConfig
from totalcapture.schemas.keypoints import TOTAL_137
from totalcapture.tasks.geometry.camera import project_points

ONE = PipelineConfig.model_validate({"ingest": {"max_people": 1}})


def _arrays(res) -> dict:
    out = {}
    for (stage, _seq), inst in res.instances.items():
        for name in inst.array_names():
            out[(stage, name)] = np.asarray(inst.group[name][...])
    return out


def test_auto_on_one_person_is_the_single_person_pipeline(sample_seq, tmp_path):
    """auto resolves to exactly the config of max_people 1 (same cache keys) and a run gives byte-identical arrays
    to a run with max_people 1, in another store."""
    resolved, counts = resolve_people(PipelineConfig(), load_sequences(str(sample_seq), ""))
    assert counts[next(iter(counts))].people == 1
    assert resolved == ONE and resolved.model_dump(mode="json") == ONE.model_dump(mode="json")
    auto = run_pipeline(
        sample_seq, str(tmp_path / "auto"), resolved, "synchronous", until="uncertainty", progress=False
    )
    one = run_pipeline(sample_seq, str(tmp_path / "one"), ONE, "synchronous", until="uncertainty", progress=False)
    assert auto.ok and one.ok and auto.summary.instance_keys == one.summary.instance_keys
    a, b = _arrays(auto), _arrays(one)
    assert a.keys() == b.keys() and ("triangulate", "keypoints3d") in a
    for k in a:
        assert a[k].dtype == b[k].dtype and a[k].tobytes() == b[k].tobytes(), k


def test_unresolved_auto_plans_one_person(sample_seq):
    plan = G.plan(STAGES, PipelineConfig(), load_sequences(str(sample_seq), ""), until="triangulate")
    assert plan.inactive == {"track"}
    tri = plan.instances_of("triangulate")[0]
    assert dict((s.name, s.shape) for s in tri.arrays)["keypoints3d"][1] == 1


def test_explicit_numbers_keep_their_configs_and_keys():
    for k in (1, 3):
        cfg = PipelineConfig.model_validate({"ingest": {"max_people": k}})
        dumped = cfg.ingest.model_dump(mode="json")
        assert set(dumped) == {"require_all_views", "max_people", "max_detections_per_view", "association"}
        assert cfg.max_people == k and cfg.track.max_people == k and cfg.people_resolved
        assert resolve_people(cfg, [])[0] is cfg
    auto = PipelineConfig()
    assert not auto.people_resolved and auto.max_people == 1 and "people" in auto.ingest.model_dump()
    assert PipelineConfig.model_validate(json.loads(json.dumps(auto.model_dump(mode="json")))) == auto
    with pytest.raises(ValueError, match="with ingest.max_people auto: leave it out"):
        PipelineConfig.model_validate({"track": {"max_people": 2}})
    with pytest.raises(ValueError, match="auto or 1..16"):
        PipelineConfig.model_validate({"ingest": {"max_people": 0}})


def _add_bystander(root, seq, views=(0, 1), offset=(2.6, 0.0, 1.4)):
    """Person 0's true body moved `offset` metres, written as an extra detection into `views` only (a bystander at
    the edge of two cameras): projected exactly, confidence 0.9, body only."""
    manifest = discover_sequence(root)
    cams = manifest.rig.arrays(manifest.rig.fit_cameras)
    for f in manifest.frames:
        body = seq.keypoints_world[f, 0, TOTAL_137.slices["body25"]] + np.asarray(offset)
        uv = project_points(body, cams.K, cams.dist, cams.R, cams.t).uv  # (view, 25, 2)
        for v in views:
            path = openpose_path(root, manifest.rig.fit_cameras[v], f)
            data = json.loads(path.read_text())
            pose = np.concatenate([uv[v], np.full((25, 1), 0.9)], axis=1)
            data["people"].append(
                {
                    "person_id": [-1],
                    "pose_keypoints_2d": pose.reshape(-1).round(2).tolist(),
                    "hand_left_keypoints_2d": [],
                    "hand_right_keypoints_2d": [],
                    "face_keypoints_2d": [],
                }
            )
            path.write_text(json.dumps(data))


def test_auto_counts_the_participants_and_reports_a_bystander(tmp_path, caplog):
    root, seq = write_crowd(tmp_path / "seq", 3, 12, 8, width=960, height=540, seed=2)
    _add_bystander(root, seq)
    with caplog.at_level(logging.WARNING):
        resolved, counts = resolve_people(PipelineConfig(), load_sequences(str(root), ""))
    count = counts["crowd"]
    assert resolved.ingest.max_people == 3 and resolved.track.max_people == 3 and resolved.ingest.fit_min_views == 3
    assert count.people == 3 and count.bystanders.size == 1 and count.max_views[count.bystanders[0]] == 2
    assert any(
        "1 bystander(s) seen by fewer than 3 views: reported, not fitted" in r.getMessage() for r in caplog.records
    )
    res = run_pipeline(root, str(tmp_path / "w"), resolved, "synchronous", until="ingest", progress=False)
    ing = res.instances[("ingest", "crowd")]
    assert (ing.read_all("persons_few_views") == 1).all()  # reported in every frame
    assert (ing.read_all("persons_found") == 3).all()
    views = ing.read_all("person_views")
    assert (views >= 3).all()  # the slots hold the participants only
    explicit = run_pipeline(
        root,
        str(tmp_path / "w3"),
        PipelineConfig.model_validate({"ingest": {"max_people": 4}}),
        "synchronous",
        until="ingest",
        progress=False,
    )
    found = explicit.instances[("ingest", "crowd")].read_all("person_views")
    assert ((found == 2).sum(axis=1) == 1).all()  # with a number and room, the bystander would be fitted


def test_more_participants_than_the_maximum_keep_the_most_supported(tmp_path, caplog):
    root, _ = write_crowd(tmp_path / "seq", 3, 10, 8, width=960, height=540, seed=1)
    config = PipelineConfig.model_validate({"ingest": {"people": {"max_people": 2}}})
    with caplog.at_level(logging.WARNING):
        resolved, counts = resolve_people(config, load_sequences(str(root), ""))
    assert resolved.ingest.max_people == 2 and counts["crowd"].over.size == 1
    assert any("participants beyond people.max_people = 2" in r.getMessage() for r in caplog.records)
