"""The catalog `data_manifest.yaml`: every artifact array and every bundled asset, declared once."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import yaml
from pydantic import Field, ValidationError, model_validator
from totalcapture.schemas.base import StrictModel

DIM_NAMES = (
    "frame",
    "person",
    "view",
    "keypoint",
    "joint",
    "vertex",
    "point",
    "param",
    "term",
    "group",
    "component",
    "sequence",
    "subject",
    "task",
    "key_frame",
    "candidate",
    "flow_vertex",
    "seq_frame",
    "support",
    "mask_y",
    "mask_x",
)
"""Named dims; `frame` leads every per-frame stage's arrays (the chunk axis); reductions use the others
(`seq_frame`: every frame of the sequence in a reduction's array, e.g. the track slots per frame; `support`: the
non-zero entries of a sparse row padded to a fixed count, e.g. the vertices of a learned keypoint regressor;
`mask_y`, `mask_x`: the rows and columns of a reduced-resolution image mask)."""
TRAILING_DIMS = {"xyz": 3, "uv": 2, "xyc": 3, "xyzc": 4}


class ArrayDecl(StrictModel):
    """One zarr array a stage writes."""

    dims: tuple[str, ...] = Field(min_length=1)
    """Named dims: a per-frame stage's arrays start with `frame` (the chunk axis); a reduction's have no frame axis."""
    dtype: Literal["float32", "float64", "int8", "int16", "int32", "int64", "uint8", "bool"]
    chunks: tuple[int, ...]
    """Chunk length per dim; -1 = the whole dim."""
    compressor: Literal["zstd", "blosc", "none"] = "zstd"
    description: str = ""

    @model_validator(mode="after")
    def _check(self) -> ArrayDecl:
        if "frame" in self.dims[1:]:
            raise ValueError(f"'frame' can only be the first dim (the chunk axis), got {self.dims}")
        if len(self.chunks) != len(self.dims):
            raise ValueError(f"chunks {self.chunks} must have one entry per dim {self.dims}")
        for d in self.dims:
            if d not in DIM_NAMES and d not in TRAILING_DIMS:
                raise ValueError(f"unknown dim name {d!r}; use one of {DIM_NAMES + tuple(TRAILING_DIMS)}")
        return self


class AssetDecl(StrictModel):
    """A bundled model file in `assets/`."""

    path: str
    source: str
    license: str
    sha256: str = Field(pattern=r"^[0-9a-f]{64}$")
    description: str = ""


class DataManifest(StrictModel):
    artifacts: dict[str, dict[str, ArrayDecl]]
    """stage name -> artifact name -> declaration."""
    assets: dict[str, AssetDecl] = {}

    @classmethod
    def load(cls, path: str | Path) -> DataManifest:
        path = Path(path)
        try:
            data = yaml.safe_load(path.read_text())
        except OSError as exc:
            raise ValueError(f"{path}: cannot read data manifest ({exc})") from exc
        except yaml.YAMLError as exc:
            raise ValueError(f"{path}: not valid YAML: {exc}") from exc
        try:
            return cls.model_validate(data)
        except ValidationError as exc:
            raise ValueError(f"{path}: invalid data manifest:\n{exc}") from exc

    def array(self, stage: str, artifact: str) -> ArrayDecl:
        try:
            return self.artifacts[stage][artifact]
        except KeyError:
            raise KeyError(f"artifact {stage}.{artifact} is not declared in data_manifest.yaml") from None
