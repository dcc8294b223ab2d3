"""Several people through the pipeline (issue 15): multi-person ingest, the `track` stage, triangulation in stable
slots, per-person cloud shares; single-person runs unchanged; bad input.

The crowd is `pipeline.sim.crowd_sample` (3 people, 8 frames, 8 views of 960x540, detector-like noise, ghosts,
hand mix-ups): every person is seen by >= 3 views in every frame, so every person must be found in every frame.
The oracle is the same detections grouped by their true labels and triangulated with the same settings.
"""

import json
import logging
import shutil

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment
from totalcapture.pipeline.engine.runner import run_pipeline
from totalcapture.pipeline.io import layout
from totalcapture.pipeline.io.panoptic import discover_sequence, openpose_path, read_openpose, write_openpose
from totalcapture.pipeline.sim.crowd_sample import write_crowd
from totalcapture.pipeline.stages.triangulate import triangulate_frame
from totalcapture.schemas.config import PipelineConfig, TriangulateConfig
from totalcapture.schemas.keypoints import TOTAL_137
from totalcapture.tasks.capture.triangulation import triangulate

PEOPLE, FRAMES, VIEWS = 3, 8, 8
BODY = TOTAL_137.slices["body25"]


def _config(**ingest) -> PipelineConfig:
    return PipelineConfig.model_validate({"ingest": {"max_people": PEOPLE, **ingest}})


@pytest.fixture(scope="module")
def crowd(tmp_path_factory):
    root = tmp_path_factory.mktemp("crowd") / "seq"
    return write_crowd(root, PEOPLE, FRAMES, VIEWS, width=960, height=540, seed=0)


@pytest.fixture(scope="module")
def tracked(crowd, tmp_path_factory):
    root, _ = crowd
    work = tmp_path_factory.mktemp("crowd_work") / "work"
    res = run_pipeline(root, str(work), _config(), scheduler="synchronous", until="triangulate", progress=False)
    assert res.ok, res.summary.failed
    return res, str(work)


def _array(res, stage, name):
    inst = res.instances[(stage, res.plan.instances_of(stage)[0].sequence)]
    return np.asarray(inst.group[name][...])


def _oracle(seq, cameras) -> np.ndarray:
    """(frame, true person, 137, 3) every person's own detections triangulated (true labels)."""
    det = seq.detections  # (frame, view, detection, 137, 3)
    own = np.full((FRAMES, PEOPLE) + det.shape[1:2] + det.shape[3:], np.nan)
    own[..., 2] = 0.0
    for k in range(PEOPLE):
        f, v, d = np.nonzero(seq.person == k)
        own[f, k, v] = det[f, v, d]
    tri = triangulate(own.reshape(FRAMES * PEOPLE, *own.shape[2:]), cameras, TOTAL_137.group, TriangulateConfig())
    return tri.xyz.reshape(FRAMES, PEOPLE, len(TOTAL_137), 3)


def _body_error(xyz: np.ndarray, gt: np.ndarray) -> float:
    """Mean distance over frames, persons and triangulated body keypoints, metres."""
    d = np.linalg.norm(xyz[..., BODY, :] - gt[..., BODY, :], axis=-1)
    return float(np.nanmean(d))


def test_every_person_found_with_a_stable_slot_and_oracle_accuracy(crowd, tracked):
    root, seq = crowd
    tracked, _ = tracked
    assert "track" in tracked.plan.stage_names
    kp = _array(tracked, "triangulate", "keypoints3d")[..., :3].astype(np.float64)  # (frame, slot, 137, 3)
    assert kp.shape == (FRAMES, PEOPLE, len(TOTAL_137), 3)
    gt = seq.keypoints_world
    visible = seq.views_detected >= 3
    assert visible.all()  # the fixture's crowd: everyone is in >= 3 views throughout

    def dist(f):  # (slot, true person) mean body distance, metres
        d = np.linalg.norm(kp[f, :, None, BODY] - gt[f, None, :, BODY], axis=-1)
        return np.nanmean(d, axis=-1)

    slot_of = dict(zip(*linear_sum_assignment(np.nan_to_num(dist(0), nan=1e3))[::-1]))  # true person -> slot
    for f in range(FRAMES):
        d = dist(f)
        for k in range(PEOPLE):
            s = slot_of[k]
            assert d[s, k] < 0.1, f"frame {f}: person {k} not in slot {s} ({d[s, k]:.3f} m)"
            assert np.nanargmin(d[:, k]) == s, f"frame {f}: person {k} switched slots"
    ids = _array(tracked, "track", "track_id")
    assert ids.shape == (FRAMES, PEOPLE) and (ids >= 0).all()
    assert all(len(set(ids[:, s])) == 1 for s in range(PEOPLE))  # one identity per slot throughout

    cameras = discover_sequence(root).rig
    oracle = _oracle(seq, cameras.arrays(cameras.fit_cameras))
    ours = kp[:, [slot_of[k] for k in range(PEOPLE)]]
    err, err_oracle = _body_error(ours, gt), _body_error(oracle, gt)
    assert err <= 1.2 * err_oracle, f"body error {err * 1000:.1f} mm vs oracle {err_oracle * 1000:.1f} mm"
    found = _array(tracked, "ingest", "persons_found")
    assert (found == PEOPLE).all()
    assert (_array(tracked, "ingest", "detections_unassigned") >= 0).all()


def test_fit_keypoints_fits_every_person(crowd, tracked, tmp_path):
    root, _ = crowd
    _, work = tracked
    res = run_pipeline(
        root, work, _config(), scheduler="synchronous", until="fit_keypoints", frames="0:2", progress=False
    )
    assert res.ok, res.summary.failed
    assert res.summary.cached["triangulate"] == 2  # the slots of the first run are reused
    model_kp = _array(res, "fit_keypoints", "keypoints")[:2].astype(np.float64)
    tri = _array(res, "triangulate", "keypoints3d")[:2, ..., :3].astype(np.float64)
    d = np.linalg.norm(model_kp[..., BODY, :] - tri[..., BODY, :], axis=-1)
    assert np.nanmedian(d, axis=-1).max() < 0.05  # every person's model sits on their own keypoints


def test_max_people_one_is_the_single_person_pipeline(sample_seq, tmp_path):
    res = run_pipeline(
        sample_seq, str(tmp_path / "w"), PipelineConfig(), scheduler="synchronous", until="triangulate", progress=False
    )
    assert res.ok
    assert "track" not in res.plan.stage_names and res.plan.inactive == {"track"}
    manifest = discover_sequence(sample_seq)
    cams = manifest.rig.fit_cameras
    det = _array(res, "ingest", "detections2d")
    expected = np.stack([[read_openpose(openpose_path(sample_seq, c, f))[0] for c in cams] for f in manifest.frames])
    np.testing.assert_array_equal(det, expected[:, None])  # the most confident person of each view, as before
    rig = manifest.rig.arrays(cams)
    tri = np.stack(
        [triangulate_frame(e[None], rig, TriangulateConfig(), f)["keypoints3d"] for f, e in enumerate(expected)]
    )
    kp = _array(res, "triangulate", "keypoints3d")
    np.testing.assert_array_equal(kp, tri)  # the one-person triangulation, its face gates included
    assert (_array(res, "ingest", "persons_found") == -1).all()  # no association was run


def test_more_people_than_the_maximum_keeps_the_best_supported(crowd, tmp_path, caplog):
    root, seq = crowd
    with caplog.at_level(logging.WARNING):
        res = run_pipeline(
            root,
            str(tmp_path / "w"),
            PipelineConfig.model_validate({"ingest": {"max_people": 2}}),
            scheduler="synchronous",
            until="ingest",
            progress=False,
        )
    assert res.ok
    det = _array(res, "ingest", "detections2d")
    assert det.shape[1] == 2
    views = _array(res, "ingest", "person_views")
    assert (views[:, 0] >= views[:, 1]).all() and (views[:, 1] > 0).all()  # best supported first
    assert (_array(res, "ingest", "persons_found") == 3).all()
    assert (_array(res, "ingest", "persons_dropped") == 1).all()
    assert sum("more than max_people = 2" in r.getMessage() for r in caplog.records) == FRAMES


def test_views_with_people_but_no_body_are_ignored_and_counted(crowd, tracked, tmp_path, caplog):
    src, _ = crowd
    root = tmp_path / "seq"
    shutil.copytree(src, root)
    cam = discover_sequence(root).rig.fit_cameras[2]
    path = openpose_path(root, cam, 3)
    people = json.loads(path.read_text())["people"]
    faces = [np.full((len(TOTAL_137), 3), np.nan) for _ in range(2)]
    for i, kp in enumerate(faces):  # two detections with a face only
        kp[TOTAL_137.slices["face70"]] = (100.0 + 50 * i, 100.0, 0.8)
    write_openpose(path, faces)
    path.write_text(json.dumps({"version": 1.3, "people": people + json.loads(path.read_text())["people"]}))
    with caplog.at_level(logging.WARNING):  # a cap of one more than the view's people: one face-only is cut
        res = run_pipeline(
            root,
            str(tmp_path / "w"),
            _config(max_detections_per_view=len(people) + 1),
            scheduler="synchronous",
            until="ingest",
            progress=False,
        )
    assert res.ok
    ignored = _array(res, "ingest", "detections_ignored")
    before = _array(tracked[0], "ingest", "detections_ignored")
    assert ignored[3] == before[3] + 1 and (np.delete(ignored, 3) == np.delete(before, 3)).all()
    assert any("more than max_detections_per_view" in r.getMessage() and cam in r.getMessage() for r in caplog.records)
    assert (_array(res, "ingest", "persons_found") == PEOPLE).all()  # the people of that view are still found


def test_fit_icp_gives_each_person_the_points_of_their_own_surface():
    from totalcapture.pipeline.stages.fit import fit_model, person_clouds
    from totalcapture.tasks.models.lbs import forward

    fm = fit_model("body_only", 2000)
    x = np.zeros((3, fm.model.num_params))
    tr = fm.model.param_slices["translation"]
    x[1, tr] = (0.8, 0.0, 0.0)  # two people side by side, an empty slot (NaN params) last
    x[2] = np.nan
    surf = [forward(fm.model, x[p]).verts[fm.icp_vertices] for p in range(2)]
    rng = np.random.default_rng(1)
    pts = np.concatenate([s[rng.choice(len(s), 300)] for s in surf]) + rng.normal(scale=0.003, size=(600, 3))
    shares = person_clouds(fm, x, (pts, np.ones_like(pts)), min_matches=50)
    assert len(shares) == 3 and shares[2] is None
    np.testing.assert_array_equal(shares[0][0], pts[:300])
    np.testing.assert_array_equal(shares[1][0], pts[300:])
    assert person_clouds(fm, x[:1], (pts, np.ones_like(pts)), 50) is None  # one person: the whole cloud


def test_simulate_crowd_writes_a_sequence_run_accepts(tmp_path, capsys):
    from totalcapture.pipeline.cli import main

    out = tmp_path / "crowd"
    assert (
        main(
            [
                "simulate-crowd",
                str(out),
                "--people",
                "2",
                "--frames",
                "2",
                "--views",
                "4",
                "--width",
                "640",
                "--height",
                "360",
                "--seed",
                "3",
            ]
        )
        == 0
    )
    assert "run it: totalcapture run" in capsys.readouterr().out
    manifest = discover_sequence(out)
    assert manifest.units == "cm" and manifest.frames == (0, 1) and len(manifest.rig.fit_cameras) == 4
    gt = np.load(layout.gt_keypoints_file(out))
    assert gt["body25"].shape == (2, 2, 25, 3) and gt["present"].all()
    labels = np.load(out / "gt" / "detections.npz")
    cam = str(labels["cameras"][1])
    people = json.loads(openpose_path(out, cam, 1).read_text())["people"]
    assert len(people) == int((labels["person"][1, 1] >= 0).sum() + labels["false_detection"][1, 1].sum())
    config = PipelineConfig.from_yaml(out / "crowd_config.yaml")
    assert config.max_people == 2 and config.track.max_people == 2


def test_a_reused_slot_gets_the_identity_of_the_person_it_held_longest():
    from totalcapture.pipeline.engine.graph import FrameSeries
    from totalcapture.pipeline.stages.fit import fit_model, identity_here
    from totalcapture.pipeline.stages.identity import identity_reduce
    from totalcapture.schemas.config import IdentityConfig
    from totalcapture.tasks.capture.identity import identity_columns

    config = IdentityConfig(model="body_only", mode="per_frame", key_frames=4)
    fm = fit_model("body_only", config.max_vertices)
    cols = identity_columns(fm)
    n_f = 6
    params = np.zeros((n_f, 2, fm.model.num_params))
    params[:4, 0, cols] = 1.0  # slot 0: track 0 in frames 0-3, then track 5 (another person) in frames 4-5
    params[4:, 0, cols] = 2.0
    params[:, 1] = np.nan  # slot 1: never used
    track = np.array([[0, -1]] * 4 + [[5, -1]] * 2, np.int32)
    kp = np.zeros((n_f, 2, len(TOTAL_137), 4))
    done = np.ones(n_f, bool)
    frames = tuple(range(10, 10 + n_f))
    series = lambda v: FrameSeries(v, done, frames)  # noqa: E731
    out = identity_reduce(
        series(params), series(kp), series(None), series(None), series(np.zeros(n_f)), config, track_id=track
    )
    np.testing.assert_array_equal(out["params"][0, cols], 1.0)  # track 0's shape, not a blend with track 5's
    assert out["track_id"].tolist() == [0, -1]
    assert set(out["key_frames"][0][out["key_frames"][0] >= 0]) <= {10, 11, 12, 13}
    single = identity_reduce(
        series(params[:, :1]), series(kp[:, :1]), series(None), series(None), series(np.zeros(n_f)), config
    )
    assert single["track_id"].tolist() == [-1]
    # later stages hold it only while the slot holds track 0
    fixed = np.array([1, 0], np.int8)
    tf = np.asarray(frames)
    assert identity_here(fixed, out["track_id"], track, tf, 11).tolist() == [1, 0]
    assert identity_here(fixed, out["track_id"], track, tf, 14).tolist() == [0, 0]
    assert identity_here(fixed, None, None, None, 14) is fixed  # single person: unchanged
