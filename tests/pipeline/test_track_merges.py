"""Merged tracks (issue 25, Bad input): two people so close that they overlap in every view are associated as one
person; the `track` stage reports it — the `merged_with` output, a warning naming the frames and slots, and
`merged_frames` in its summary."""

from __future__ import annotations

import logging
from types import SimpleNamespace

import numpy as np
from totalcapture.pipeline.engine.graph import FrameSeries
from totalcapture.pipeline.stages.people import merged_runs, summarize_track, track_reduce
from totalcapture.schemas.keypoints import TOTAL_137
from totalcapture.schemas.multiperson import TrackingConfig

N_F, FIRST = 30, 100  # frames, the first frame number


def _merged_sequence():
    """body3d (frame, person, 137, 3) of two people 0.6 m apart walking side by side, seen as one (at their mean,
    person 1 absent) in rows 10-14 and 20; person_views."""
    rng = np.random.default_rng(1)
    body = rng.uniform([-0.25, -0.9, -0.15], [0.25, 0.8, 0.15], size=(25, 3))
    t = np.arange(N_F)[:, None, None] / 30.0
    a = body[None] + np.array([-0.3, 0.0, 0.0]) + t * np.array([0.0, 0.0, 1.0])
    b = a + np.array([0.6, 0.0, 0.0])
    merged = np.zeros(N_F, bool)
    merged[10:15] = merged[20] = True
    a[merged] = 0.5 * (a[merged] + b[merged])
    b[merged] = np.nan
    xyz = np.full((N_F, 2, len(TOTAL_137), 3), np.nan, np.float32)
    xyz[:, 0, :25], xyz[:, 1, :25] = a, b
    views = np.where(np.isfinite(xyz[:, :, 0, 0]), 6, 0).astype(np.int16)
    frames = tuple(range(FIRST, FIRST + N_F))
    done = np.ones(N_F, bool)
    return FrameSeries(xyz, done, frames), FrameSeries(views, done, frames), merged


def test_the_track_stage_reports_merged_tracks_with_their_frames_and_slots(caplog):
    body3d, views, merged = _merged_sequence()
    manifest = SimpleNamespace(fps=30.0, rig=SimpleNamespace(fit_cameras=["a", "b"]))
    with caplog.at_level(logging.WARNING, logger="totalcapture.pipeline.stages.people"):
        out = track_reduce(body3d, views, manifest, TrackingConfig(max_people=2))
    m = out["merged_with"]
    assert m.dtype == np.int16 and m.shape == (N_F, 2)
    assert (m[~merged] == -1).all()
    # each merged frame: one slot holds the one person seen, the other is unobserved and merged into it
    for r in np.flatnonzero(merged):
        (lost,) = np.flatnonzero(m[r] >= 0)
        assert m[r, lost] == 1 - lost and out["source"][r, lost] == -1 and out["source"][r, 1 - lost] == 0
    # both keep their identities through the merges (each gap is shorter than max_missed_frames)
    assert sorted(set(out["track_id"][~merged].ravel().tolist())) == [0, 1]
    runs = {}
    for r in np.flatnonzero(merged):
        lost = int(np.flatnonzero(m[r] >= 0)[0])
        runs.setdefault(lost, []).append(FIRST + r)
    warnings = [r.getMessage() for r in caplog.records if "merged" in r.getMessage()]
    assert len(warnings) == len(runs)
    for lost, frames in runs.items():
        line = next(w for w in warnings if w.startswith(f"track: slot {lost} merged into slot {1 - lost} in frames"))
        assert f"({len(frames)} frames)" in line and str(frames[0]) in line and "two people seen as one" in line
    # the summary `totalcapture run` prints
    inst = SimpleNamespace(read_reduction=lambda name: out[name])
    summary = summarize_track(inst, np.ones(1, bool))
    assert summary["merged_frames"] == 6 and summary["identities"] == 2


def test_no_merge_no_warning_and_runs_of_frames_are_named():
    assert merged_runs(np.full((5, 3), -1), np.arange(5)) == []
    m = np.full((6, 3), -1)
    m[[0, 1, 2, 5], 2] = 0
    m[3, 1] = 2
    lines = merged_runs(m, np.arange(10, 16))
    assert [line.split(":")[0] for line in lines] == [
        "slot 1 merged into slot 2 in frames 13 (1 frames)",
        "slot 2 merged into slot 0 in frames 10-12, 15 (4 frames)",
    ]


def test_a_merge_the_views_can_undo_is_split_between_the_two_tracks():
    # Two people 0.22-0.27 m apart, tracked apart in rows 0-9; in rows 10-14 every view shows one of them (A in
    # views 0-5, B in 6-9) and the association made one person of all ten views (its body the mean of the two).
    # The track stage gives each track its own views back, and triangulation then finds both people there.
    from totalcapture.pipeline.stages.people import to_track_slots
    from totalcapture.pipeline.stages.triangulate import triangulate_frame
    from totalcapture.schemas.keypoints import TOTAL_137 as LAYOUT
    from totalcapture.schemas.multiperson import CrowdConfig
    from totalcapture.schemas.triangulation import TriangulateConfig
    from totalcapture.tasks.geometry.camera import project_points
    from totalcapture.tasks.sim.crowd import crowd_keypoints
    from totalcapture.tasks.sim.render import dome_cameras

    n_f, n_v = 15, 10
    cams = dome_cameras(n_v, 0, 1920, 1080, np.random.default_rng(3), radius_m=(3.0, 3.4))[0]
    kp, _, _ = crowd_keypoints(
        CrowdConfig(people=2, frames=n_f, arena_radius_m=0.12, min_separation_m=0.0), np.random.default_rng(5)
    )
    uv = project_points(kp, cams.K, cams.dist, cams.R, cams.t).uv.transpose(1, 2, 0, 3, 4)  # (f, 2, view, 137, 2)
    det = np.concatenate([uv, np.ones(uv.shape[:-1] + (1,))], axis=-1).astype(np.float32)
    body = np.full((n_f, 2, len(LAYOUT), 3), np.nan, np.float32)
    body[:, :, :25] = kp[:, :, :25]
    views = np.full((n_f, 2), n_v, np.int16)
    merged = np.arange(n_f) >= 10
    det[merged, 0, 6:] = det[merged, 1, 6:]  # person 0 of those rows: A's views 0-5, B's 6-9
    det[merged, 1] = (np.nan, np.nan, 0.0)
    body[merged, 0, :25] = kp[merged][:, :, :25].mean(axis=1)
    body[merged, 1] = np.nan
    views[merged] = (n_v, 0)
    frames = tuple(range(n_f))
    done = np.ones(n_f, bool)
    manifest = SimpleNamespace(fps=30.0)
    series = [FrameSeries(a, done, frames) for a in (body, views, det)]
    config = TrackingConfig(max_people=2)
    out = track_reduce(series[0], series[1], manifest, config, detections2d=series[2], cameras=cams)
    assert (out["merged_with"] == -1).all()
    a, b = out["source"][0].tolist().index(0), out["source"][0].tolist().index(1)  # the slots of A and B
    np.testing.assert_array_equal(out["split_with"][merged], [[1, 0]] * 5)  # each slot names the other
    np.testing.assert_array_equal(out["track_id"][merged], out["track_id"][:1].repeat(5, axis=0))
    np.testing.assert_array_equal(out["source_views"][merged, a], [[1] * 6 + [0] * 4] * 5)
    np.testing.assert_array_equal(out["source_views"][merged, b], [[0] * 6 + [1] * 4] * 5)
    np.testing.assert_array_equal(out["source_views"][~merged], 1)
    inst = SimpleNamespace(read_reduction=lambda name: out[name])
    assert summarize_track(inst, np.ones(1, bool))["split_frames"] == 5
    for f in np.flatnonzero(merged):
        slots = to_track_slots(det[f], out["source"], out["frames"], f, out["source_views"])
        np.testing.assert_array_equal(slots[a, :6], det[f, 0, :6])
        assert (slots[a, 6:, :, 2] == 0).all() and (slots[b, :6, :, 2] == 0).all()
        xyz = triangulate_frame(det[f], cams, TriangulateConfig(), f, out["source"], out["frames"], out["source_views"])
        for slot, person in ((a, 0), (b, 1)):
            err = np.linalg.norm(xyz["keypoints3d"][slot, :25, :3] - kp[f, person, :25], axis=-1)
            assert np.nanmax(err) < 1e-3
    # without the detections (or with config.split off) the merge is only reported, as before
    out = track_reduce(series[0], series[1], manifest, config.model_copy(update={"split": False}), series[2], cams)
    assert (out["split_with"] == -1).all() and (out["merged_with"][merged] >= 0).any(axis=1).all()
