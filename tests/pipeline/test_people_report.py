"""Bystanders in what a run says (issue 25 §2): `totalcapture run` prints how many people were fitted and how many
bystanders (tracks never seen by `ingest.people.min_views` views) were reported and not fitted, the run log holds
it, and the HTML report shows it; a single-person run says nothing of the kind."""

from __future__ import annotations

import json
import re

import numpy as np
from totalcapture.pipeline.cli import main
from totalcapture.pipeline.io.panoptic import discover_sequence, openpose_path
from totalcapture.pipeline.report.html import people_section, write_html_report
from totalcapture.pipeline.sim.crowd_sample import write_crowd
from totalcapture.schemas.keypoints import TOTAL_137
from totalcapture.tasks.geometry.camera import project_points

FRAMES = 8


def _add_bystander(root, seq, views=(0, 1), offset=(2.6, 0.0, 1.4)):
    """Person 0's true body moved `offset` metres, written as an extra detection into `views` only (a bystander at
    the edge of two cameras; as in test_multiperson_auto)."""
    manifest = discover_sequence(root)
    cams = manifest.rig.arrays(manifest.rig.fit_cameras)
    for f in manifest.frames:
        body = seq.keypoints_world[f, 0, TOTAL_137.slices["body25"]] + np.asarray(offset)
        uv = project_points(body, cams.K, cams.dist, cams.R, cams.t).uv  # (view, 25, 2)
        for v in views:
            path = openpose_path(root, manifest.rig.fit_cameras[v], f)
            data = json.loads(path.read_text())
            pose = np.concatenate([uv[v], np.full((25, 1), 0.9)], axis=1).reshape(-1).round(2).tolist()
            data["people"].append({"person_id": [-1], "pose_keypoints_2d": pose})
            path.write_text(json.dumps(data))


def test_run_prints_logs_and_reports_the_bystanders_not_fitted(tmp_path, capsys):
    root, seq = write_crowd(tmp_path / "seq", 2, FRAMES, 8, width=960, height=540, seed=2)
    _add_bystander(root, seq)
    work = tmp_path / "work"
    args = ["run", str(root), "--work", str(work), "--until", "ingest", "--scheduler", "synchronous"]
    assert main([*args, "--no-progress"]) == 0
    out = capsys.readouterr().out
    (line,) = [x for x in out.splitlines() if x.startswith("people[crowd]:")]
    assert line == (
        "people[crowd]: 2 participant(s) fitted; 1 bystander(s) reported, not fitted (seen by at most 2 of the 3 "
        f"views needed); {FRAMES} person-frame(s) seen by fewer than 3 views left out (ingest persons_few_views)"
    )
    (log,) = sorted((work / "runs").glob("run_*.json"))
    people = json.loads(log.read_text())["people"]["crowd"]
    assert people["participants"] == 2 and people["bystanders"] == 1 and people["bystander_max_views"] == [2]
    assert people["person_frames_few_views"] == FRAMES and people["fit_min_views"] == 3
    page = write_html_report(tmp_path / "report", work=work).read_text()
    assert "<h3>People</h3>" in page and "bystanders (reported, not fitted)" in page
    row = re.search(r"<th scope='row'>crowd</th>(.*?)</tr>", page.split("<h3>People</h3>")[1], re.S)
    cells = re.findall(r"data-v='([^']*)'", row.group(1))
    assert cells[:2] == ["2.0", "1.0"]  # participants, bystanders


def test_a_single_person_run_says_one_participant_and_no_bystander(sample_seq, tmp_path, capsys):
    work = tmp_path / "work"
    args = ["run", str(sample_seq), "--work", str(work), "--until", "ingest", "--scheduler", "synchronous"]
    assert main([*args, "--no-progress"]) == 0
    lines = [x for x in capsys.readouterr().out.splitlines() if x.startswith("people[")]
    assert lines == ["people[sample]: 1 participant(s) fitted; no bystanders"]
    (log,) = sorted((work / "runs").glob("run_*.json"))
    people = json.loads(log.read_text())["people"]["sample"]
    assert people["participants"] == 1 and people["bystanders"] == 0
    assert "person_frames_few_views" not in people  # one person: no association, nothing left out
    # an explicit number counts no one: no people lines, no section
    assert main([*args, "--no-progress", "--config", str(_config(tmp_path))]) == 0
    assert "people[" not in capsys.readouterr().out
    assert people_section({}) == ""


def _config(tmp_path):
    path = tmp_path / "one.yaml"
    path.write_text("ingest:\n  max_people: 1\n")
    return path


def test_a_run_without_ingest_reports_no_people():
    """`run --until detect` with `max_people: auto` (the default): the count is never resolved, so there is
    nothing to report (it raised a TypeError comparing 'auto' with 1)."""
    from totalcapture.pipeline.stages.people_count import people_report
    from totalcapture.schemas.config import PipelineConfig

    config = PipelineConfig()
    assert config.ingest.max_people == "auto"
    assert people_report({}, {}, config) == {}
