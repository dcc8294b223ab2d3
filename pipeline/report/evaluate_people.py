"""`totalcapture evaluate` with several people (issue 15): ground-truth persons matched to the run's person slots
once per sequence, every metric per person, their mean, and identity switches.

The match: cost[g, s] = mean over the frames where ground-truth person g and slot s both have body keypoints of
their mean body keypoint distance (metres); `scipy.optimize.linear_sum_assignment` on it (pairs that never meet
are not matched). An identity switch of matched pair (g, s) is a frame where the ground-truth person nearest to
slot s (mean body distance) is not g; `identity_switches` counts the frames with at least one.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np
from scipy.optimize import linear_sum_assignment
from totalcapture.schemas.keypoints import TOTAL_137

log = logging.getLogger(__name__)
BODY = TOTAL_137.slices["body25"]
NO_MATCH_M = 1e6
"""Cost of a pair that never meets (no frame where both have body keypoints); such pairs stay unmatched."""


def load_gt_people(gt_dir: Path) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth `frames` (F,) and keypoints (F, person, 137, 3) metres from `gt_dir/keypoints3d.npz`, with a
    person axis (`simulate-crowd`: parts (F, person, n, 3), NaN where absent) or without (one person). Parts not
    in the file are NaN."""
    path = gt_dir / "keypoints3d.npz"
    if not path.exists():
        raise FileNotFoundError(f"{path}: ground-truth keypoints not found (is {gt_dir} a simulator gt/ folder?)")
    data = np.load(path)
    parts = [k for k in TOTAL_137.slices if k in data]
    if "frames" not in data or not parts:
        raise ValueError(f"{path}: expected 'frames' and at least one of {list(TOTAL_137.slices)}, got {list(data)}")
    frames = np.asarray(data["frames"])
    first = np.asarray(data[parts[0]])
    n_people = first.shape[1] if first.ndim == 4 else 1
    kp = np.full((len(frames), n_people, len(TOTAL_137), 3), np.nan)
    for k in parts:
        sl = TOTAL_137.slices[k]
        a = np.asarray(data[k], dtype=np.float64)
        n = sl.stop - sl.start
        if a.shape == (len(frames), n, 3) and n_people == 1:
            a = a[:, None]
        if a.shape != (len(frames), n_people, n, 3):
            want = f"({len(frames)}, {n_people}, {n}, 3)" if n_people > 1 else f"({len(frames)}, {n}, 3)"
            raise ValueError(f"{path}: {k} has shape {a.shape}, expected {want} (frame, [person,] keypoint, xyz)")
        kp[:, :, sl] = a
    return frames, kp


def body_distances(est: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """(frame, slot, gt person) mean distance over the body keypoints both have, metres (NaN: none in common).

    est: (frame, slot, 137, 3); gt: (frame, gt person, 137, 3), metres, the same frames."""
    d = np.linalg.norm(est[:, :, None, BODY] - gt[:, None, :, BODY], axis=-1)  # (F, S, G, 25)
    ok = np.isfinite(d)
    n = ok.sum(axis=-1)
    return np.where(n > 0, np.where(ok, d, 0.0).sum(axis=-1) / np.maximum(n, 1), np.nan)


def match_people(est: np.ndarray, gt: np.ndarray) -> dict:
    """Match ground-truth persons to slots once over the sequence (module docstring).

    Returns {"slot_of": {g: s}, "cost_m": (G, S) list (NaN: never met), "switches": {g: frames switched},
    "identity_switches": frames with any switch}.
    """
    d = body_distances(est, gt)  # (F, S, G)
    met = np.isfinite(d)
    cost = np.where(met.any(axis=0), np.where(met, d, 0.0).sum(axis=0) / np.maximum(met.sum(axis=0), 1), np.nan).T
    rows, cols = linear_sum_assignment(np.nan_to_num(cost, nan=NO_MATCH_M))
    slot_of = {int(g): int(s) for g, s in zip(rows, cols) if np.isfinite(cost[g, s])}
    nearest = np.argmin(np.where(met, d, np.inf), axis=2)  # (F, S) the gt person nearest to each slot
    switched = np.zeros(len(d), bool)
    switches = {}
    for g, s in slot_of.items():
        sw = met[:, s, g] & (nearest[:, s] != g)  # frames where both have a body and another gt person is nearer
        switches[g] = int(sw.sum())
        switched |= sw
    return {"slot_of": slot_of, "cost_m": cost.tolist(), "switches": switches, "identity_switches": int(switched.sum())}


def mean_entry(entries: list[dict]) -> dict:
    """The mean of per-person metric entries: numbers and equal-length number lists averaged (NaN-aware),
    `*_missed` counts summed, strings and other values from the first."""
    out: dict = {}
    for key, first in entries[0].items():
        vals = [e[key] for e in entries if key in e]
        if isinstance(first, dict):
            out[key] = mean_entry([v for v in vals if isinstance(v, dict)])
        elif isinstance(first, bool) or first is None or isinstance(first, str):
            out[key] = first
        elif isinstance(first, int) and key.endswith("_missed"):
            out[key] = int(sum(vals))
        elif isinstance(first, int):
            out[key] = first
        elif isinstance(first, float):
            out[key] = _nanmean(vals)
        elif isinstance(first, list) and first and all(isinstance(x, (int, float)) for x in first):
            same = [v for v in vals if isinstance(v, list) and len(v) == len(first)]
            if key == "frame" or key == "surface_frame":
                out[key] = first
            else:
                out[key] = [_nanmean(col) for col in zip(*same)]
        else:
            out[key] = first
    return out


def _nanmean(values) -> float:
    x = [float(v) for v in values if v is not None and math.isfinite(float(v))]
    return float(np.mean(x)) if x else float("nan")


def people_entry(stage_entry: dict, persons: list[dict], match: dict | None) -> dict:
    """The multi-person row of a stage: `stage_entry` (frames, key, ...) updated with the mean of `persons`
    (the per-person entries, each with "person" and "slot"), the list itself under "persons" and the match."""
    entry = dict(stage_entry)
    entry.update(mean_entry([{k: v for k, v in p.items() if k not in ("person", "slot")} for p in persons]))
    entry["persons"] = persons
    if match is not None:
        entry["person_match"] = {str(g): s for g, s in match["slot_of"].items()}
        entry["identity_switches"] = match["identity_switches"]
    return entry


def expand_rows(results: dict[str, dict]) -> dict[str, dict]:
    """Table rows: each multi-person stage row (the mean over persons) followed by one row per person,
    '<stage>[person g, slot s]' ('<stage>[slot s]' without ground truth)."""
    rows: dict[str, dict] = {}
    for name, r in results.items():
        rows[name if "persons" not in r else f"{name} (mean)"] = r
        for p in r.get("persons", ()):
            slot = "no slot" if p.get("slot") is None else f"slot {p['slot']}"
            label = (
                slot
                if p.get("person") is None
                else f"person {p['person']}, {slot}"
                if name != "gt"
                else f"person {p['person']}"
            )
            rows[f"{name}[{label}]"] = {**p, "frames": p.get("frames", r["frames"])}
    return rows


def identity_lines(results: dict[str, dict]) -> list[str]:
    """'stage: gt person g -> slot s, n identity switches' lines of the matched multi-person rows."""
    lines = []
    for name, r in results.items():
        if "person_match" in r:
            pairs = ", ".join(f"person {g} -> slot {s}" for g, s in r["person_match"].items())
            lines.append(
                f"{name}: {pairs or 'no person matched'}; {r['identity_switches']} frames with an identity switch"
            )
    return lines
