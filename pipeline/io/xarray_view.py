"""Any stage instance of a store as an `xarray.Dataset`: named dims (the zarr `dimension_names`), lazy dask
variables, and coordinates for the frames, keypoint names, camera names and coordinate axes.

    >>> from totalcapture.pipeline.io.xarray_view import stage_dataset
    >>> ds = stage_dataset("demo_work", "triangulate")
    >>> ds.keypoints3d.sel(keypoint="body25.Nose", xyzc="z").values   # (frame, person) metres
"""

from __future__ import annotations

import json
import logging

import numpy as np

log = logging.getLogger(__name__)

AXIS_COORDS = {"xyz": ["x", "y", "z"], "xyzc": ["x", "y", "z", "c"], "xyc": ["x", "y", "c"], "uv": ["u", "v"]}
"""Labels of the trailing coordinate dims."""


def instance_dataset(inst):
    """The arrays of one `pipeline.engine.store.Instance` as a Dataset (lazy; `.load()` reads them).

    Variables: every declared array of the stage, plus ``status`` (frame,) int8 (0 missing, 1 done, 2 failed).
    Coordinates: ``frame`` (frame numbers), ``keypoint`` (TOTAL_137 names), ``view`` (the sequence's fitting
    cameras, when the sequence can be read), ``joint`` (the fitted model's joint names) and the axis labels.
    Attrs: stage, key, config (JSON text), sequence."""
    import dask.array as da
    import xarray as xr
    from totalcapture.pipeline.engine.store import STATUS
    from totalcapture.schemas.keypoints import TOTAL_137

    attrs = inst.attrs
    variables = {}
    sizes: dict[str, int] = {}
    for name in [*inst.array_names(), STATUS]:
        arr = inst.group[name]
        dims = tuple(arr.metadata.dimension_names or [f"{name}_dim{i}" for i in range(arr.ndim)])
        if name == STATUS and inst.is_reduction:
            dims = ("task",)
        variables["status" if name == STATUS else name] = (dims, da.from_array(arr, chunks=arr.chunks))
        sizes.update(zip(dims, arr.shape))
    coords: dict[str, object] = {}
    if not inst.is_reduction and "frame" in sizes:
        coords["frame"] = np.asarray(inst.frames, dtype=np.int64)
    if sizes.get("keypoint") == len(TOTAL_137):
        coords["keypoint"] = list(TOTAL_137.names)
    for dim, labels in AXIS_COORDS.items():
        if sizes.get(dim) == len(labels):
            coords[dim] = labels
    if "view" in sizes and attrs.get("sequence"):
        try:
            from totalcapture.pipeline.io.panoptic import discover_sequence

            cams = list(discover_sequence(attrs["sequence"]).rig.fit_cameras)
            if len(cams) == sizes["view"]:
                coords["view"] = cams
        except Exception as exc:  # the sequence may have moved; the data is still readable
            log.warning("%s: camera names unavailable (%s)", attrs["sequence"], exc)
    if "joint" in sizes and isinstance(attrs.get("config"), dict) and "model" in attrs["config"]:
        from totalcapture.pipeline.io.models import model_of_config

        model, _ = model_of_config(attrs["config"])
        if model.num_joints == sizes["joint"]:
            coords["joint"] = [str(n) for n in model.joint_names]
    meta = {
        "stage": inst.stage,
        "key": inst.key,
        "config": json.dumps(attrs.get("config", {}), sort_keys=True),
        "sequence": str(attrs.get("sequence", "")),
    }
    return xr.Dataset(variables, coords=coords, attrs=meta)


def stage_dataset(work: str, stage: str, key: str | None = None, sequence: str | None = None):
    """The Dataset of the most recent instance of `stage` in `WORK/store.zarr` (or the instance `key`)."""
    from totalcapture.pipeline.engine.runner import (
        ArtifactStore,
        latest_instance,
        resolve_stage_name,
        store_location,
    )

    store = ArtifactStore(store_location(work), create=False)
    return instance_dataset(latest_instance(store, resolve_stage_name(stage), key, sequence))
