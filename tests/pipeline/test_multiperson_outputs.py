"""Several people in the outputs (issue 15): `export --person`, per-person `evaluate` with the ground truth matched
to the slots, identity switches, overlays with one colour per person; a crowd with fewer people than slots; bad
input. The crowd is `pipeline.sim.crowd_sample` (8 frames, 8 views of 960x540), run through `triangulate` (and
`fit_keypoints` on two frames): seconds.
"""

import logging
import shutil

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment
from totalcapture.pipeline.engine.runner import export_stage, run_pipeline
from totalcapture.pipeline.io.params import ExportError, load_params
from totalcapture.pipeline.report.evaluate import evaluate, format_table
from totalcapture.pipeline.report.evaluate_people import match_people
from totalcapture.pipeline.sim.crowd_sample import write_crowd
from totalcapture.schemas.config import PipelineConfig
from totalcapture.schemas.keypoints import TOTAL_137

FRAMES, VIEWS = 8, 8
BODY = TOTAL_137.slices["body25"]


def _run(tmp_path_factory, people: int, slots: int, until: str = "triangulate"):
    root, seq = write_crowd(
        tmp_path_factory.mktemp("crowd") / "seq", people, FRAMES, VIEWS, width=960, height=540, seed=0
    )
    work = str(tmp_path_factory.mktemp("work") / "w")
    config = PipelineConfig.model_validate({"ingest": {"max_people": slots}})
    res = run_pipeline(root, work, config, scheduler="synchronous", until="triangulate", progress=False)
    assert res.ok, res.summary.failed
    if until == "fit_keypoints":
        res = run_pipeline(root, work, config, scheduler="synchronous", until=until, frames="0:2", progress=False)
        assert res.ok, res.summary.failed
    return root, seq, work, res


def _array(res, stage, name):
    inst = res.instances[(stage, res.plan.instances_of(stage)[0].sequence)]
    return np.asarray(inst.group[name][...])


@pytest.fixture(scope="module")
def crowd(tmp_path_factory):
    return _run(tmp_path_factory, 3, 3, "fit_keypoints")


@pytest.fixture(scope="module")
def sparse(tmp_path_factory):
    """2 people, 3 slots: slot 2 stays empty."""
    return _run(tmp_path_factory, 2, 3)


def test_export_writes_one_set_per_person(crowd, tmp_path):
    _, _, work, res = crowd
    kp = _array(res, "triangulate", "keypoints3d")  # (frame, slot, 137, 4)
    out = tmp_path / "tri"
    written = export_stage(work, "triangulate", out, mesh_format="ply,trc")
    data = np.load(out / "keypoints3d.npz")
    assert data["persons"].tolist() == [0, 1, 2] and data["frames"].tolist() == list(range(FRAMES))
    np.testing.assert_array_equal(data["body25"], kp[:, :, BODY, :3].astype(np.float64))  # (frame, person, 25, 3)
    np.testing.assert_array_equal(data["face70_confidence"], kp[:, :, TOTAL_137.slices["face70"], 3])
    assert {f"trc_person{k}" for k in range(3)} <= set(written)
    assert all((out / f"person_{k}" / "keypoints3d.trc").is_file() for k in range(3))
    # one person: the same layout with a person axis of one
    one = tmp_path / "one"
    export_stage(work, "triangulate", one, mesh_format="ply", person="1")
    data = np.load(one / "keypoints3d.npz")
    assert data["persons"].tolist() == [1] and data["hand_left"].shape == (FRAMES, 1, 21, 3)
    np.testing.assert_array_equal(data["hand_left"][:, 0], kp[:, 1, TOTAL_137.slices["hand_left"], :3])


def test_export_of_a_fit_stage_per_person_round_trips(crowd, tmp_path):
    _, _, work, res = crowd
    params = _array(res, "fit_keypoints", "params")[:2]  # (frame, slot, param)
    written = export_stage(work, "fit_keypoints", tmp_path, mesh_format="ply,params,glb")
    for k in range(3):
        motion = load_params(written[f"params_person{k}"])
        assert motion.frames.tolist() == [0, 1]
        np.testing.assert_array_equal(motion.params, params[:, k])
        assert sorted(p.name for p in (tmp_path / f"person_{k}" / "meshes").iterdir()) == [
            "mesh_00000000.ply",
            "mesh_00000001.ply",
        ]
        assert written[f"glb_person{k}"] == tmp_path / f"person_{k}" / "fit_keypoints.glb"


def test_export_skips_empty_slots_and_names_a_bad_person(sparse, tmp_path, caplog):
    _, _, work, _ = sparse
    with caplog.at_level(logging.INFO):
        export_stage(work, "triangulate", tmp_path, mesh_format="ply,c3d")
    assert np.load(tmp_path / "keypoints3d.npz")["persons"].tolist() == [0, 1]
    assert not (tmp_path / "person_2").exists()
    assert any("slots [2] hold no person in any exported frame; skipped" in r.getMessage() for r in caplog.records)
    with pytest.raises(
        ExportError, match=r"--person 5: .* has 3 person slot\(s\) \(0\.\.2\); those holding a person: \[0, 1\]"
    ):
        export_stage(work, "triangulate", tmp_path / "x", person=5)
    with pytest.raises(ExportError, match=r"--person 2: slot 2 of .* holds no person"):
        export_stage(work, "triangulate", tmp_path / "x", person="2")
    with pytest.raises(ExportError, match=r"--person 'first': expected a slot number \(0\.\.2\) or 'all'"):
        export_stage(work, "triangulate", tmp_path / "x", person="first")


def test_cli_export_bad_person(sparse, capsys):
    from totalcapture.pipeline.cli import main

    _, _, work, _ = sparse
    assert main(["export", work, "--stage", "triangulate", "--person", "7"]) == 2
    assert "--person 7:" in capsys.readouterr().err


def _expected_body_mm(kp: np.ndarray, gt: np.ndarray) -> tuple[dict, dict]:
    """{gt person: slot} by Hungarian on the mean body distance, {gt person: mean body error mm}."""
    d = np.linalg.norm(kp[:, :, None, BODY] - gt[:, None, :, BODY], axis=-1)  # (F, S, G, 25)
    cost = np.nanmean(d, axis=(0, 3)).T  # (G, S)
    g, s = linear_sum_assignment(np.nan_to_num(cost, nan=1e6))
    slot_of = {int(a): int(b) for a, b in zip(g, s) if np.isfinite(cost[a, b])}
    return slot_of, {a: float(np.nanmean(d[:, b, a]) * 1000) for a, b in slot_of.items()}


def test_evaluate_matches_gt_persons_and_reports_each(crowd):
    _, seq, work, res = crowd
    out = evaluate(work, stages=("triangulate",))
    r = out["triangulate"]
    kp = _array(res, "triangulate", "keypoints3d")[..., :3].astype(np.float64)
    slot_of, body_mm = _expected_body_mm(kp, seq.keypoints_world)
    assert len(slot_of) == 3 and r["person_match"] == {str(g): s for g, s in slot_of.items()}
    persons = {p["person"]: p for p in r["persons"]}
    for g, s in slot_of.items():
        assert persons[g]["slot"] == s and persons[g]["identity_switches"] == 0
        assert persons[g]["body_mm"] == pytest.approx(body_mm[g], rel=1e-9)
        assert persons[g]["body_found"] == 1.0 and 0 < persons[g]["reproj_body_px"] < 15
    assert r["body_mm"] == pytest.approx(np.mean(list(body_mm.values())), rel=1e-9)
    assert r["identity_switches"] == 0 and len(r["per_frame"]["body_mm"]) == FRAMES
    assert len(out["gt"]["persons"]) == 3
    text = format_table(out)
    assert "triangulate (mean)" in text and f"triangulate[person 0, slot {slot_of[0]}]" in text
    assert "0 frames with an identity switch" in text


def test_evaluate_with_fewer_gt_people_than_slots(sparse):
    _, seq, work, _ = sparse
    r = evaluate(work)["triangulate"]
    assert sorted(r["person_match"]) == ["0", "1"] and sorted(r["person_match"].values()) == [0, 1]
    assert [p["person"] for p in r["persons"]] == [0, 1]  # the empty slot 2 is no row
    assert r["body_found"] == 1.0 and r["body_mm"] < 50


def test_identity_switches_are_counted():
    rng = np.random.default_rng(0)
    gt = np.full((10, 3, len(TOTAL_137), 3), np.nan)
    gt[:, :, BODY] = rng.uniform(-1, 1, (1, 3, 25, 3)) + np.arange(3)[None, :, None, None] * 2.0
    gt[:, 2, :, :][6:] = np.nan  # person 2 leaves after frame 5
    est = gt[:, [1, 0, 2, 2]].copy()  # slot 0 = person 1, slot 1 = person 0, slot 2 = person 2, slot 3 a copy
    est[..., 3, :, :] = np.nan
    est[7:9, 0], est[7:9, 1] = gt[7:9, 0], gt[7:9, 1]  # slots 0 and 1 swap people in frames 7 and 8
    m = match_people(est, gt)
    assert m["slot_of"] == {0: 1, 1: 0, 2: 2}
    assert m["switches"] == {0: 2, 1: 2, 2: 0} and m["identity_switches"] == 2


def test_overlay_gives_each_person_their_colour(crowd, tmp_path):
    import cv2
    from totalcapture.pipeline.report.overlays import write_overlays
    from totalcapture.tasks.viz.overlay import PERSON_PALETTE, render_people

    root, _, work, res = crowd
    seq = tmp_path / "seq"
    shutil.copytree(root, seq)
    cam = "00_03"
    (seq / "hdImgs" / cam).mkdir(parents=True)
    cv2.imwrite(str(seq / "hdImgs" / cam / f"{cam}_00000001.png"), np.zeros((540, 960, 3), np.uint8))
    result = write_overlays(work, seq, "fit_keypoints", tmp_path / "report", n_cameras=1, frame=1)
    assert result["persons"] == {k: list(PERSON_PALETTE[k]) for k in range(3)}
    img = cv2.imread(result["images"][0])[:, :, ::-1].astype(np.float64)
    from totalcapture.pipeline.io.models import model_of_config
    from totalcapture.pipeline.io.panoptic import discover_sequence

    inst = res.instances[("fit_keypoints", res.plan.instances_of("fit_keypoints")[0].sequence)]
    model, _ = model_of_config(inst.attrs["config"])
    from totalcapture.pipeline.engine.runner import read_output

    verts = read_output(inst, "vertices", 1).astype(np.float64)
    label, shade = render_people(verts, model.faces, discover_sequence(seq).rig.arrays([cam]))
    assert set(np.unique(label)) >= {-1, 0, 1, 2}
    from totalcapture.tasks.viz.overlay import render_silhouette_and_shading

    camera = discover_sequence(seq).rig.arrays([cam])
    for k in range(3):  # each labelled pixel is on that person's own silhouette; the union is all of theirs
        alone = render_silhouette_and_shading(verts[k], model.faces, camera)[0]
        assert not (label == k)[~alone].any()
        assert ((label >= 0) | ~alone).all()
    for k in range(3):  # black background, alpha 0.6: the pixel is 0.6 * palette[k] * shade
        px = label == k
        expected = 0.6 * np.asarray(PERSON_PALETTE[k])[None] * shade[px][:, None]
        np.testing.assert_allclose(img[px], expected, atol=1.0)
    assert (img[label < 0] == 0).all()


def test_evaluate_compares_surfaces_per_person(crowd, tmp_path):
    """gt person 0's meshes are its slot's fit itself (error ~0), person 1's the fit moved 3 mm along its normals
    (error ~3 mm both ways), person 2 has none (no surface metrics); the stage row is the mean of the two."""
    from totalcapture.pipeline.engine.runner import read_output
    from totalcapture.pipeline.io.meshes import write_mesh
    from totalcapture.pipeline.io.models import model_of_config
    from totalcapture.tasks.geometry.mesh import vertex_normals

    root, _, work, res = crowd
    gt_dir = tmp_path / "gt"
    shutil.copytree(root / "gt", gt_dir)
    slot_of = evaluate(work, stages=("triangulate",))["triangulate"]["person_match"]
    inst = res.instances[("fit_keypoints", res.plan.instances_of("fit_keypoints")[0].sequence)]
    faces = model_of_config(inst.attrs["config"])[0].faces
    for f in (0, 1):
        verts = read_output(inst, "vertices", f)  # (slot, vertex, 3)
        v0, v1 = verts[slot_of["0"]], verts[slot_of["1"]]
        write_mesh(gt_dir / "meshes" / "person_0" / f"mesh_{f:08d}.ply", v0.astype(np.float32), faces)
        v1 = v1 + 0.003 * vertex_normals(v1, faces)
        write_mesh(gt_dir / "meshes" / "person_1" / f"mesh_{f:08d}.ply", v1.astype(np.float32), faces)
    out = evaluate(work, gt_dir=gt_dir, stages=("fit_keypoints",))
    r = out["fit_keypoints"]
    persons = {p["person"]: p for p in r["persons"]}
    assert persons[0]["surface_area_mm"] < 0.05 and persons[0]["surface_mean_mm"] < 0.05
    assert persons[1]["surface_area_mm"] == pytest.approx(3.0, rel=0.1)
    assert persons[1]["surface_area_gt_to_fit_mm"] == pytest.approx(3.0, rel=0.1)
    assert persons[1]["surface_area_fit_to_gt_mm"] == pytest.approx(3.0, rel=0.1)
    assert persons[1]["per_frame"]["surface_frame"] == [0, 1]
    assert "surface_area_mm" not in persons[2]
    mean = 0.5 * (persons[0]["surface_area_mm"] + persons[1]["surface_area_mm"])
    assert r["surface_area_mm"] == pytest.approx(mean, rel=1e-12)
    text = format_table(out)
    assert f"fit_keypoints[person 1, slot {slot_of['1']}]" in text
