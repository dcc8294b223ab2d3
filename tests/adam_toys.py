"""A small Adam build's inputs for tests: the synthetic Frankenstein and a shape space of 8 random identities."""

from __future__ import annotations

import numpy as np
from totalcapture.tasks.adam.shape_space import fit_shape_space
from totalcapture.tasks.models import lbs
from totalcapture.tasks.models.frankenstein import PartSpec, build_frankenstein
from totalcapture.tasks.models.synthetic import body_region_masks, make_body, make_face, make_hand


def synthetic_frankenstein():
    """`build_frankenstein`'s result for the synthetic body, face and two hands."""
    masks = body_region_masks()
    return build_frankenstein(
        make_body(),
        PartSpec(make_face(), masks["face"], "head"),
        PartSpec(make_hand("left"), masks["hand_left"], "left_wrist"),
        PartSpec(make_hand("right"), masks["hand_right"], "right_wrist"),
    )


def synthetic_build_inputs(rng: np.random.Generator, subjects: int = 8, components: int = 4):
    """(the synthetic Frankenstein (`synthetic_frankenstein`), its shape space of `subjects` random body and face
    identities with `components` components)."""
    fm = synthetic_frankenstein()
    m = fm.model
    cols = np.arange(m.param_slices["body_identity"].start, m.param_slices["face_identity"].stop)
    verts = []
    for _ in range(subjects):
        p = m.default_params()
        p[cols] = rng.standard_normal(cols.size)
        verts.append(lbs.forward(m, p).verts.copy())
    return fm, fit_shape_space(np.stack(verts), components)
