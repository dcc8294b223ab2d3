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
    manifest = SimpleNamespace(fps=30.0)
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
