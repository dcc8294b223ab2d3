"""Toy stages on top of ingest + triangulate for the engine's wiring tests: per-frame, stencils, reductions with
dims of their own, broadcasts and a dataset reduction. Shared by the engine tests (tests/ is on the test path)."""

from __future__ import annotations

import numpy as np
from totalcapture.pipeline.engine.graph import FrameSeries, Input, Stage, output
from totalcapture.pipeline.stages import STAGES


def _sizes(ctx, config):
    return {}


def centroid(keypoints3d, config):
    """(person, keypoint, xyzc) -> (person, xyz) mean of triangulated keypoints."""
    return {"centroid": np.nanmean(keypoints3d[..., :3], axis=1)}


def smooth(centroid, config):
    """3-frame stencil: mean of the centroid at t-1, t, t+1 (those inside the sequence)."""
    present = [c for c in centroid if c is not None]
    return {"smoothed": np.mean(present, axis=0), "stencil_size": np.asarray([len(present)], dtype=np.int16)}


def smooth_again(smoothed, config):
    """A stencil on a stencil: the halo of a frame range grows by one frame per level."""
    present = [c for c in smoothed if c is not None]
    return {"smoothed2": np.mean(present, axis=0)}


def mean_over_frames(centroid: FrameSeries, config):
    """A reduction with dims of its own: (person, xyz) mean over finished frames, and how many there were."""
    return {
        "mean_centroid": centroid.values[centroid.done].mean(axis=0),
        "frames_used": np.asarray([centroid.done.sum()], np.int32),
    }


def centred(centroid, mean_centroid, config):
    """A per-frame stage reading a broadcast (the reduction's value, the same for every frame)."""
    return {"centred": centroid - mean_centroid}


def dataset_mean(centroid: dict[str, FrameSeries], config):
    """A dataset reduction: one mean per sequence (dataset order) and the mean over all finished frames."""
    per = np.stack([c.values[c.done].mean(axis=0) for c in centroid.values()])
    pooled = np.concatenate([c.values[c.done] for c in centroid.values()]).mean(axis=0)
    return {"per_sequence": per, "pooled": pooled}


def relative_to_dataset(centroid, pooled, config):
    """Per-frame stage reading a dataset-wide reduction."""
    return {"relative": centroid - pooled}


def gap_fill(centroid, config):
    """An optional stencil: absent neighbours (failed upstream) arrive as None; the frame's own value, if absent,
    is filled with the mean of the neighbours present."""
    own = centroid[1]
    present = [c for c in (centroid[0], centroid[2]) if c is not None]
    if own is None and not present:
        raise ValueError("nothing to fill from")
    value = own if own is not None else np.mean(present, axis=0)
    return {
        "filled_centroid": value,
        "was_filled": np.asarray([own is None], np.int8),
        "neighbours": np.asarray([len(present)], np.int16),
    }


def _stage(name, func, inputs, outputs, **kw):
    return Stage(name, func, inputs, outputs, "triangulate", "1", _sizes, **kw)


def decl(dims: tuple[str, ...], dtype: str = "float32"):
    """A toy array declaration (one frame per chunk along `frame`)."""
    return output(" ".join(dims), dtype)


PER_FRAME = decl(("frame", "person", "xyz"))
TOY = [
    _stage("centroid", centroid, {"keypoints3d": Input("triangulate.keypoints3d")}, {"centroid": PER_FRAME}),
    _stage(
        "smooth",
        smooth,
        {"centroid": Input("centroid.centroid", offsets=(-1, 0, 1))},
        {"smoothed": PER_FRAME, "stencil_size": decl(("frame", "person"), "int16")},
    ),
    _stage(
        "smooth2", smooth_again, {"smoothed": Input("smooth.smoothed", offsets=(-1, 0, 1))}, {"smoothed2": PER_FRAME}
    ),
    _stage(
        "reduce",
        mean_over_frames,
        {"centroid": Input("centroid.centroid")},
        {"mean_centroid": decl(("person", "xyz")), "frames_used": decl(("person",), "int32")},
        kind="reduction",
    ),
    _stage(
        "centred",
        centred,
        {"centroid": Input("centroid.centroid"), "mean_centroid": Input("reduce.mean_centroid")},
        {"centred": PER_FRAME},
    ),
    _stage(
        "dataset_mean",
        dataset_mean,
        {"centroid": Input("centroid.centroid")},
        {"per_sequence": decl(("sequence", "person", "xyz")), "pooled": decl(("person", "xyz"))},
        kind="reduction",
        over="dataset",
    ),
    _stage(
        "relative",
        relative_to_dataset,
        {"centroid": Input("centroid.centroid"), "pooled": Input("dataset_mean.pooled")},
        {"relative": PER_FRAME},
    ),
]
PIPELINE = STAGES[:4] + TOY
GAP_PIPELINE = (
    STAGES[:4]
    + TOY[:1]
    + [
        _stage(
            "gap_fill",
            gap_fill,
            {"centroid": Input("centroid.centroid", (-1, 0, 1), optional=True)},
            {
                "filled_centroid": PER_FRAME,
                "was_filled": decl(("frame", "person"), "int8"),
                "neighbours": decl(("frame", "person"), "int16"),
            },
        ),
    ]
)
