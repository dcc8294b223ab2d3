"""Which persons of a multi-person stage instance an export writes (`totalcapture export --person`).

With one slot (`ingest.max_people` = 1) nothing here changes the export. With several, the persons exported are
the slots that hold a person in at least one exported frame (`--person all`, the default) or the one slot asked for
(`--person K`); every other file goes into `person_<k>/` of the output directory.
"""

from __future__ import annotations

import logging

import numpy as np
from totalcapture.pipeline.io.params import ExportError

log = logging.getLogger(__name__)
ALL = "all"


def person_dir_name(slot: int) -> str:
    """'person_<k>': the subfolder of the export directory holding slot k's files."""
    return f"person_{slot}"


def occupied_slots(keypoints: np.ndarray) -> np.ndarray:
    """(person,) bool: slots with a finite keypoint in some frame; keypoints (frame, person, keypoint, >=3)."""
    return np.isfinite(keypoints[..., :3]).all(axis=-1).any(axis=(0, 2))


def select_persons(keypoints: np.ndarray, person: str | int | None, where: str) -> list[int]:
    """The slots to export: all occupied ones (`person` None or 'all'; the empty ones logged) or `person` alone.

    keypoints: (frame, person, keypoint, >=3) of the exported frames; where: the instance path (for messages).
    """
    n_slots = keypoints.shape[1]
    occupied = occupied_slots(keypoints)
    if person is None or str(person).strip().lower() == ALL:
        if n_slots == 1:
            return [0]  # the single-person export, as ever (NaN where nothing was found)
        empty = np.flatnonzero(~occupied)
        if empty.size:
            log.info("export: %s: slots %s hold no person in any exported frame; skipped", where, empty.tolist())
        chosen = np.flatnonzero(occupied).tolist()
        if not chosen:
            raise ExportError(f"{where}: no person has any keypoint in the exported frames")
        return chosen
    try:
        k = int(str(person).strip())
    except ValueError:
        raise ExportError(f"--person {person!r}: expected a slot number (0..{n_slots - 1}) or 'all'") from None
    held = np.flatnonzero(occupied).tolist()
    if not 0 <= k < n_slots:
        raise ExportError(
            f"--person {k}: {where} has {n_slots} person slot(s) (0..{n_slots - 1}); those holding a person: {held}"
        )
    if not occupied[k] and n_slots > 1:
        raise ExportError(
            f"--person {k}: slot {k} of {where} holds no person in the exported frames; those holding a person: {held}"
        )
    return [k]
