"""Identities over time: link the 3D persons of successive frames into tracks with stable ids.

Per frame, in order:

1. persons with fewer than `min_body_keypoints` triangulated body keypoints are not tracked; if more than
   `max_people` remain, the best supported are kept (support: number of views, then number of body keypoints) and
   the others are reported (`Tracks.dropped`, and logged);
2. every live track predicts its body by constant velocity: the last body (keypoints missing there carried over
   from before) moved by the smoothed velocity times the frames since it was last seen (speed clipped to
   `max_speed_m_s`);
3. cost = mean distance between predicted and observed body keypoints (over keypoints known in both), metres;
   Hungarian matching (`scipy.optimize.linear_sum_assignment`); a match needs a cost below the track's gate,
   `gate_m` + `gate_growth_m` per frame missed (the uncertainty of a prediction grows while the person is hidden);
4. an unmatched track coasts; after `max_missed_frames` missed frames it ends; an unmatched person starts a new
   track with a new id in a free slot (one no track held yet, else the one free the longest: a person who enters
   after another left gets a slot of their own while there are slots); if none is free the coasting track missed
   longest is ended to make room (its identity could not be kept: logged);
5. a **merge**: an unmatched track whose prediction lies within its gate of a person matched to another track
   (two tracked people seen as one, e.g. so close that they overlap in every view) is marked merged into that
   track's slot (`Tracks.merged_with`) — when it was observed the frame before or was merged then already, so a
   track coasting for other reasons is not marked when someone passes its last position;
6. a **split** (with `split`, a function of the frame, the person and the two predictions): a merge is undone
   where the views allow it — the views of the person both were seen as are shared between the two tracks by
   their predicted bodies (`tasks.capture.association.split_person`); both tracks are then observed, at the bodies
   triangulated from their views, and share the person (`Tracks.split_with`, `Tracks.split_views`).

A track keeps its slot of the person axis (size `max_people`) for its whole life, so `(frame, slot)` arrays hold
the same person in a slot while that person is tracked.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable

import numpy as np
from scipy.optimize import linear_sum_assignment
from totalcapture.schemas.multiperson import TrackingConfig

log = logging.getLogger(__name__)

_N_BODY = 25
_NO_MATCH = 1e9  # cost of a forbidden pair for the assignment


@dataclasses.dataclass(frozen=True)
class Tracks:
    """Stable identities of the persons of a sequence (F frames, P input persons per frame, S = max_people)."""

    person_id: np.ndarray
    """(frame, slot) int64: id of the track in each slot where it is observed that frame; -1 otherwise (free slot,
    or the track is coasting through a miss)."""
    source: np.ndarray
    """(frame, slot) int64: index of the input person that is the slot's track that frame; -1 where none."""
    id_of_person: np.ndarray
    """(frame, person) int64: id given to each input person; -1 for persons not tracked."""
    dropped: np.ndarray
    """(frame, person) bool: persons left out because the frame had more than `max_people`."""
    n_ids: int
    """Number of distinct ids given (ids are 0 .. n_ids - 1, in order of first appearance)."""
    ended_early: np.ndarray
    """(frame,) int64: tracks ended that frame to make room for a new person (identities not kept)."""
    merged_with: np.ndarray
    """(frame, slot) int64: the slot whose observed person this (unmatched) slot's track merged into that frame
    (module docstring, step 5) and that could not be split; -1 otherwise."""
    split_with: np.ndarray
    """(frame, slot) int64: the slot whose input person this slot's track shares that frame (step 6, a merge undone:
    each takes some of the person's views); -1 otherwise."""
    split_views: dict
    """(frame, slot) -> (view,) bool: the views of its source person each slot of a split takes (step 6)."""


def track_persons(
    keypoints_world: np.ndarray, support: np.ndarray, config: TrackingConfig, split: Callable | None = None
) -> Tracks:
    """Link the 3D persons of every frame into tracks (module docstring).

    Args:
        keypoints_world: (frame, person, keypoint, 3) metres, world; keypoint = 25 (BODY_25) or 137 (TOTAL_137,
            whose first 25 are BODY_25); NaN = missing, a person with no body keypoint = absent (padding).
        support: (frame, person) evidence of each person (e.g. its number of views); higher is better.
        config: gates, misses, maximum number of people.
        split: step 6, `split(frame, person, predicted)` with predicted (2, 25, 3) metres the bodies predicted for
            the merged track and for the track matched to input `person`: None, or a
            `tasks.capture.association.Split` of that person's views between the two (same order).
    """
    xyz = np.asarray(keypoints_world, dtype=np.float64)
    if xyz.ndim != 4 or xyz.shape[-1] != 3 or xyz.shape[2] not in (_N_BODY, 137):
        raise ValueError(f"keypoints_world: expected shape (frame, person, 25 or 137, 3), got {xyz.shape}")
    n_f, n_p = xyz.shape[:2]
    support = np.asarray(support, dtype=np.float64)
    if support.shape != (n_f, n_p):
        raise ValueError(f"support: expected shape (frame, person) = ({n_f}, {n_p}), got {support.shape}")
    if not isinstance(config, TrackingConfig):
        raise TypeError(f"config: expected TrackingConfig, got {type(config).__name__}")
    body = xyz[:, :, :_N_BODY]
    n_kp = np.isfinite(body[..., 0]).sum(axis=-1)  # (frame, person)
    trackable = n_kp >= config.min_body_keypoints
    n_s = config.max_people
    max_step = config.max_speed_m_s / config.fps  # metres per frame

    person_id = np.full((n_f, n_s), -1, dtype=np.int64)
    source = np.full((n_f, n_s), -1, dtype=np.int64)
    id_of_person = np.full((n_f, n_p), -1, dtype=np.int64)
    dropped = np.zeros((n_f, n_p), dtype=bool)
    ended_early = np.zeros(n_f, dtype=np.int64)
    merged_with = np.full((n_f, n_s), -1, dtype=np.int64)
    split_with = np.full((n_f, n_s), -1, dtype=np.int64)
    split_views: dict[tuple[int, int], np.ndarray] = {}
    # track state per slot
    alive = np.zeros(n_s, dtype=bool)
    ids = np.full(n_s, -1, dtype=np.int64)
    last = np.full((n_s, _N_BODY, 3), np.nan)  # last body, gaps filled from before
    vel = np.zeros((n_s, 3))  # metres per frame
    last_frame = np.zeros(n_s, dtype=np.int64)
    missed = np.zeros(n_s, dtype=np.int64)
    next_id = 0

    for f in range(n_f):
        cand = np.flatnonzero(trackable[f])
        if cand.size > n_s:
            order = np.lexsort((-n_kp[f, cand], -support[f, cand]))  # best supported first
            over = cand[order[n_s:]]
            dropped[f, over] = True
            log.warning(
                "frame %d: %d persons, more than max_people = %d; dropped the least supported: %s",
                f,
                cand.size,
                n_s,
                over.tolist(),
            )
            cand = np.sort(cand[order[:n_s]])
        live = np.flatnonzero(alive)
        obs = body[f, cand]  # (C, 25, 3)
        matched_slot = np.full(cand.size, -1, dtype=np.int64)
        cost = gate = None
        if live.size and cand.size:
            dt = (f - last_frame[live])[:, None, None]
            pred = last[live] + vel[live, None, :] * dt  # (T, 25, 3)
            d = np.linalg.norm(pred[:, None] - obs[None], axis=-1)  # (T, C, 25)
            n_common = np.sum(np.isfinite(d), axis=-1)
            cost = np.where(n_common > 0, np.nansum(d, axis=-1) / np.maximum(n_common, 1), np.inf)
            gate = config.gate_m + config.gate_growth_m * missed[live]  # (T,)
            allowed = cost < gate[:, None]
            r, c = linear_sum_assignment(np.where(allowed, cost, _NO_MATCH))
            ok = allowed[r, c]
            matched_slot[c[ok]] = live[r[ok]]
        # merges (step 5) and, where the views allow, splits (step 6)
        seen = {int(matched_slot[ci]): obs[ci] for ci in np.flatnonzero(matched_slot >= 0)}  # slot -> body
        unmatched_tracks = np.setdiff1d(live, matched_slot[matched_slot >= 0])
        if cost is not None and unmatched_tracks.size and (matched_slot >= 0).any():
            row = {s: i for i, s in enumerate(live)}
            taken = np.flatnonzero(matched_slot >= 0)
            for s in unmatched_tracks:
                if missed[s] > 0 and (f == 0 or merged_with[f - 1, s] < 0):
                    continue
                c = cost[row[s], taken]
                best = int(np.argmin(c))
                if c[best] >= gate[row[s]]:
                    continue
                into = int(matched_slot[taken[best]])
                res = None
                if split is not None and split_with[f, into] < 0:
                    res = split(f, int(cand[taken[best]]), np.stack([pred[row[s]], pred[row[into]]]))
                if res is None:
                    merged_with[f, s] = into
                    continue
                split_with[f, s], split_with[f, into] = into, s
                split_views[(f, int(s))], split_views[(f, into)] = res.views[0], res.views[1]
                seen[int(s)], seen[into] = res.body_world[0], res.body_world[1]
            unmatched_tracks = np.setdiff1d(unmatched_tracks, list(seen))
        # update the observed tracks
        for s, body_s in seen.items():
            dt = f - last_frame[s]
            diff = body_s - last[s]  # (25, 3)
            common = np.isfinite(diff[:, 0])
            step = diff[common].sum(axis=0) / max(int(common.sum()), 1) / dt  # mean displacement per frame
            speed = np.linalg.norm(step)
            if speed > max_step:
                step *= max_step / speed
            vel[s] = config.velocity_smoothing * vel[s] + (1.0 - config.velocity_smoothing) * step
            last[s] = np.where(np.isfinite(body_s), body_s, last[s] + vel[s] * dt)
            last_frame[s] = f
            missed[s] = 0
        missed[unmatched_tracks] += 1
        expired = unmatched_tracks[missed[unmatched_tracks] > config.max_missed_frames]
        alive[expired] = False
        # new tracks
        for ci in np.flatnonzero(matched_slot < 0):
            free = np.flatnonzero(~alive)
            never = free[ids[free] < 0]
            if never.size:  # a slot no one held yet: people who enter and leave keep a slot each
                s = never[0]
            elif free.size:  # else the slot free the longest
                s = free[np.argmin(last_frame[free])]
            else:
                coasting = np.flatnonzero(alive & (last_frame < f))
                s = coasting[np.argmax(missed[coasting])]
                ended_early[f] += 1
                log.warning(
                    "frame %d: no free slot for a new person; track %d (missed %d frames) ended, its identity lost",
                    f,
                    ids[s],
                    missed[s],
                )
            alive[s] = True
            ids[s] = next_id
            next_id += 1
            last[s] = obs[ci]
            vel[s] = 0.0
            last_frame[s] = f
            missed[s] = 0
            matched_slot[ci] = s
            if f > 0:
                log.info("frame %d: new person, id %d", f, ids[s])
        person_id[f, matched_slot] = ids[matched_slot]
        source[f, matched_slot] = cand
        id_of_person[f, cand] = ids[matched_slot]
        for s in np.flatnonzero(split_with[f] >= 0):  # the split's second track shares its partner's person
            if source[f, s] < 0:
                person_id[f, s] = ids[s]
                source[f, s] = source[f, split_with[f, s]]
    return Tracks(person_id, source, id_of_person, dropped, next_id, ended_early, merged_with, split_with, split_views)


@dataclasses.dataclass(frozen=True)
class PeopleCount:
    """How many people a sequence holds (`count_people`): its tracks, classified."""

    people: int
    """Participants kept (at most `max_people`; 0 when nobody was found)."""
    participants: np.ndarray
    """(people,) int64 ids of the participants kept, most supported first."""
    over: np.ndarray
    """ids of participants beyond `max_people`, left out."""
    bystanders: np.ndarray
    """ids of tracks seen in enough frames but never by enough views (at the edge of one or two cameras)."""
    frames_supported: np.ndarray
    """(track,) int64 frames in which each track has at least `min_views` views."""
    frames_seen: np.ndarray
    """(track,) int64 frames in which each track is seen at all."""
    max_views: np.ndarray
    """(track,) int64 the most views each track had in a frame."""
    n_frames: int
    """Frames counted."""


def count_people(
    keypoints_world: np.ndarray,
    n_views: np.ndarray,
    config: TrackingConfig,
    min_views: int = 3,
    min_frame_fraction: float = 0.1,
    max_people: int = 8,
) -> PeopleCount:
    """Count the participants of a sequence: the 3D persons of its frames are tracked (`track_persons`, with room
    for every person of every frame), and a track is a participant when it has at least `min_views` views in at
    least `min_frame_fraction` of the frames; at most `max_people` are kept, those with most such frames first.
    A track seen in that many frames but never by `min_views` views is a bystander.

    Args:
        keypoints_world: (frame, person, 25 or 137, 3) the persons of every frame, metres (NaN = missing / absent).
        n_views: (frame, person) views of each person (0 = absent).
        config: tracking gates (its `max_people` is replaced by the most persons of a frame).
    """
    xyz = np.asarray(keypoints_world, np.float64)
    views = np.asarray(n_views, np.int64)
    n_f = xyz.shape[0]
    slots = max(1, int((views > 0).sum(axis=1).max()) if n_f else 1)
    tracks = track_persons(xyz, views.astype(np.float64), config.model_copy(update={"max_people": slots}))
    n_ids = tracks.n_ids
    ids = tracks.id_of_person  # (frame, person)
    seen = np.zeros(n_ids, np.int64)
    supported = np.zeros(n_ids, np.int64)
    most = np.zeros(n_ids, np.int64)
    f_i, p_i = np.nonzero(ids >= 0)
    for f, p in zip(f_i, p_i):
        k = ids[f, p]
        seen[k] += 1
        supported[k] += views[f, p] >= min_views
        most[k] = max(most[k], views[f, p])
    need = min_frame_fraction * n_f
    part = np.flatnonzero(supported >= need)
    part = part[np.argsort(-supported[part], kind="stable")]
    bystanders = np.flatnonzero((supported < need) & (seen >= need) & (most < min_views))
    return PeopleCount(
        int(min(part.size, max_people)), part[:max_people], part[max_people:], bystanders, supported, seen, most, n_f
    )


def to_slots(values: np.ndarray, tracks: Tracks, fill: float = np.nan) -> np.ndarray:
    """(frame, slot, ...) the per-person `values` (frame, person, ...) moved to their track's slot.

    Slots without an observed track that frame get `fill`.
    """
    values = np.asarray(values)
    n_f, n_s = tracks.source.shape
    if values.shape[0] != n_f:
        raise ValueError(f"values: expected {n_f} frames as the tracks, got shape {values.shape}")
    out = values[np.arange(n_f)[:, None], np.maximum(tracks.source, 0)]
    out = np.array(out, dtype=np.result_type(values.dtype, np.asarray(fill).dtype))
    out[tracks.source < 0] = fill
    return out


__all__ = ["PeopleCount", "Tracks", "count_people", "to_slots", "track_persons"]
