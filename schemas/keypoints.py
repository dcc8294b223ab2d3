"""Keypoint layouts (OpenPose order): names, skeleton edges and left/right mirror maps.

The pipeline's full layout `TOTAL_137` concatenates BODY_25, HAND_21 (left), HAND_21 (right) and FACE_70, in that
order; `GROUP_BODY`, `GROUP_HAND`, `GROUP_FACE` label its entries.
"""

from __future__ import annotations

from functools import cached_property

import numpy as np
from pydantic import model_validator
from totalcapture.schemas.base import StrictModel

GROUP_BODY, GROUP_HAND, GROUP_FACE = 0, 1, 2


class KeypointLayout(StrictModel):
    """A named, ordered keypoint set with its skeleton and left/right mirror map."""

    name: str
    names: tuple[str, ...]
    edges: tuple[tuple[int, int], ...]
    """Skeleton edges as index pairs, for drawing."""
    mirror: tuple[int, ...]
    """mirror[i] = index of the keypoint on the other side (i itself on the midline)."""

    @model_validator(mode="after")
    def _check(self) -> KeypointLayout:
        n = len(self.names)
        if len(set(self.names)) != n:
            raise ValueError(f"layout {self.name}: keypoint names are not unique")
        if len(self.mirror) != n:
            raise ValueError(f"layout {self.name}: mirror has {len(self.mirror)} entries, expected {n}")
        m = np.asarray(self.mirror)
        if m.min() < 0 or m.max() >= n or not np.array_equal(m[m], np.arange(n)):
            raise ValueError(f"layout {self.name}: mirror map must be an involution over 0..{n - 1}")
        for a, b in self.edges:
            if not (0 <= a < n and 0 <= b < n):
                raise ValueError(f"layout {self.name}: edge ({a}, {b}) out of range 0..{n - 1}")
        return self

    def __len__(self) -> int:
        return len(self.names)

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"layout {self.name} has no keypoint {name!r}") from None


def _pairs_to_mirror(n: int, pairs: list[tuple[int, int]]) -> tuple[int, ...]:
    m = list(range(n))
    for a, b in pairs:
        m[a], m[b] = b, a
    return tuple(m)


BODY_25 = KeypointLayout(
    name="BODY_25",
    names=(
        "Nose",
        "Neck",
        "RShoulder",
        "RElbow",
        "RWrist",
        "LShoulder",
        "LElbow",
        "LWrist",
        "MidHip",
        "RHip",
        "RKnee",
        "RAnkle",
        "LHip",
        "LKnee",
        "LAnkle",
        "REye",
        "LEye",
        "REar",
        "LEar",
        "LBigToe",
        "LSmallToe",
        "LHeel",
        "RBigToe",
        "RSmallToe",
        "RHeel",
    ),
    edges=(
        (1, 8),
        (1, 2),
        (1, 5),
        (2, 3),
        (3, 4),
        (5, 6),
        (6, 7),
        (8, 9),
        (9, 10),
        (10, 11),
        (8, 12),
        (12, 13),
        (13, 14),
        (1, 0),
        (0, 15),
        (15, 17),
        (0, 16),
        (16, 18),
        (14, 19),
        (19, 20),
        (14, 21),
        (11, 22),
        (22, 23),
        (11, 24),
    ),
    mirror=_pairs_to_mirror(
        25, [(2, 5), (3, 6), (4, 7), (9, 12), (10, 13), (11, 14), (15, 16), (17, 18), (19, 22), (20, 23), (21, 24)]
    ),
)

_FINGERS = ("Thumb", "Index", "Middle", "Ring", "Little")
HAND_21 = KeypointLayout(
    name="HAND_21",
    names=("Wrist",) + tuple(f"{f}{i}" for f in _FINGERS for i in range(1, 5)),
    edges=tuple((0 if i == 0 else 1 + 4 * f + i - 1, 1 + 4 * f + i) for f in range(5) for i in range(4)),
    mirror=tuple(range(21)),  # one hand; left <-> right is the mirror between the two hand layouts
)


def _face_names() -> tuple[str, ...]:
    groups = [
        ("Jaw", 17),
        ("RBrow", 5),
        ("LBrow", 5),
        ("NoseBridge", 4),
        ("Nostril", 5),
        ("REye", 6),
        ("LEye", 6),
        ("OuterLip", 12),
        ("InnerLip", 8),
    ]
    names = [f"{g}{i}" for g, n in groups for i in range(n)]
    return tuple(names + ["RPupil", "LPupil"])


def _face_edges() -> tuple[tuple[int, int], ...]:
    edges: list[tuple[int, int]] = []
    for start, stop, closed in [
        (0, 17, False),
        (17, 22, False),
        (22, 27, False),
        (27, 31, False),
        (31, 36, False),
        (36, 42, True),
        (42, 48, True),
        (48, 60, True),
        (60, 68, True),
    ]:
        idx = list(range(start, stop))
        edges += list(zip(idx[:-1], idx[1:]))
        if closed:
            edges.append((idx[-1], idx[0]))
    return tuple(edges)


FACE_70 = KeypointLayout(
    name="FACE_70",
    names=_face_names(),
    edges=_face_edges(),
    mirror=_pairs_to_mirror(
        70,
        [(i, 16 - i) for i in range(8)]
        + [(17 + i, 26 - i) for i in range(5)]
        + [(31, 35), (32, 34), (36, 45), (37, 44), (38, 43), (39, 42), (40, 47), (41, 46)]
        + [(48, 54), (49, 53), (50, 52), (55, 59), (56, 58), (60, 64), (61, 63), (65, 67), (68, 69)],
    ),
)

COCO19 = KeypointLayout(
    name="COCO19",
    names=(
        "Neck",
        "Nose",
        "BodyCenter",
        "LShoulder",
        "LElbow",
        "LWrist",
        "LHip",
        "LKnee",
        "LAnkle",
        "RShoulder",
        "RElbow",
        "RWrist",
        "RHip",
        "RKnee",
        "RAnkle",
        "LEye",
        "LEar",
        "REye",
        "REar",
    ),
    edges=(
        (0, 1),
        (0, 3),
        (3, 4),
        (4, 5),
        (0, 2),
        (2, 6),
        (6, 7),
        (7, 8),
        (2, 12),
        (12, 13),
        (13, 14),
        (0, 9),
        (9, 10),
        (10, 11),
        (1, 15),
        (15, 16),
        (1, 17),
        (17, 18),
    ),
    mirror=_pairs_to_mirror(19, [(3, 9), (4, 10), (5, 11), (6, 12), (7, 13), (8, 14), (15, 17), (16, 18)]),
)

COCO19_TO_BODY25 = tuple(BODY_25.index(n if n != "BodyCenter" else "MidHip") for n in COCO19.names)
"""COCO19_TO_BODY25[i] = BODY_25 index of Panoptic coco19 keypoint i."""


class TotalLayout:
    """The 137-keypoint layout of the pipeline: BODY_25 + left HAND_21 + right HAND_21 + FACE_70."""

    parts = (("body25", BODY_25), ("hand_left", HAND_21), ("hand_right", HAND_21), ("face70", FACE_70))

    @cached_property
    def slices(self) -> dict[str, slice]:
        out, start = {}, 0
        for name, layout in self.parts:
            out[name] = slice(start, start + len(layout))
            start += len(layout)
        return out

    def __len__(self) -> int:
        return sum(len(layout) for _, layout in self.parts)

    @cached_property
    def names(self) -> tuple[str, ...]:
        return tuple(f"{part}.{n}" for part, layout in self.parts for n in layout.names)

    @cached_property
    def group(self) -> np.ndarray:
        """(keypoint,) int8: GROUP_BODY, GROUP_HAND or GROUP_FACE."""
        g = np.empty(len(self), dtype=np.int8)
        g[self.slices["body25"]] = GROUP_BODY
        g[self.slices["hand_left"]] = GROUP_HAND
        g[self.slices["hand_right"]] = GROUP_HAND
        g[self.slices["face70"]] = GROUP_FACE
        return g

    @cached_property
    def mirror(self) -> np.ndarray:
        """(keypoint,) int: index of the mirrored keypoint in the full layout (hands swap sides)."""
        s = self.slices
        m = np.empty(len(self), dtype=np.int64)
        m[s["body25"]] = np.asarray(BODY_25.mirror) + s["body25"].start
        m[s["hand_left"]] = np.arange(21) + s["hand_right"].start
        m[s["hand_right"]] = np.arange(21) + s["hand_left"].start
        m[s["face70"]] = np.asarray(FACE_70.mirror) + s["face70"].start
        return m


TOTAL_137 = TotalLayout()

FACE_CONTOUR_NAMES = tuple(f"face70.Jaw{i}" for i in range(17))
"""TOTAL_137 names of the face's jaw line (FACE_70 Jaw0..Jaw16). Detectors report the face's silhouette contour
there: a different surface point in each view, which no fixed model landmark or vertex combination follows."""
FACE_CONTOUR = np.isin(np.asarray(TOTAL_137.names), FACE_CONTOUR_NAMES)
"""(137,) bool: the jaw line in TOTAL_137 order."""
