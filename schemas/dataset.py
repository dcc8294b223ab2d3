"""A dataset: several sequences run in one graph (`totalcapture run DATASET.yaml`)."""

from __future__ import annotations

from pathlib import Path

import yaml
from pydantic import Field, ValidationError, field_validator, model_validator
from totalcapture.schemas.base import StrictModel


class DatasetSequence(StrictModel):
    """One sequence of a dataset."""

    path: str
    """Sequence directory; relative paths are relative to the dataset file."""
    name: str | None = None
    """Name used in the store and in messages (default: the directory's name); unique within the dataset."""

    @field_validator("path")
    @classmethod
    def _local(cls, v: str) -> str:
        if "://" in v and not v.startswith("file://"):
            raise ValueError(
                f"{v!r}: sequences are read from local paths (or file:// URLs); the work store may be remote"
            )
        return v.removeprefix("file://")

    @property
    def display_name(self) -> str:
        return self.name or Path(self.path).name


class DatasetManifest(StrictModel):
    """`dataset.yaml`: `sequences:` a list of paths, or of {path, name} mappings."""

    name: str = "dataset"
    sequences: tuple[DatasetSequence, ...] = Field(min_length=1)

    @field_validator("sequences", mode="before")
    @classmethod
    def _entries(cls, v):
        if isinstance(v, list | tuple):
            return [{"path": e} if isinstance(e, str) else e for e in v]
        return v

    @model_validator(mode="after")
    def _unique(self) -> DatasetManifest:
        seen: dict[str, str] = {}
        for s in self.sequences:
            if s.display_name in seen:
                raise ValueError(
                    f"sequences {seen[s.display_name]!r} and {s.path!r} are both named {s.display_name!r}; "
                    "give one of them a `name:`"
                )
            seen[s.display_name] = s.path
        return self

    @classmethod
    def load(cls, path: str | Path) -> DatasetManifest:
        """Read a dataset file; relative sequence paths become relative to its folder. Errors name the file."""
        path = Path(path)
        try:
            data = yaml.safe_load(path.read_text(encoding="utf-8-sig"))
        except OSError as exc:
            raise ValueError(f"{path}: cannot read dataset file ({exc.strerror or exc})") from exc
        except (yaml.YAMLError, UnicodeDecodeError) as exc:
            raise ValueError(f"{path}: not valid YAML: {exc}") from exc
        if isinstance(data, list):
            data = {"sequences": data}
        if not isinstance(data, dict):
            raise ValueError(f"{path}: expected a mapping with `sequences:` (a list of paths)")
        try:
            ds = cls.model_validate(data)
        except ValidationError as exc:
            problems = "; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in exc.errors())
            raise ValueError(f"{path}: invalid dataset file: {problems}") from exc
        base = path.resolve().parent
        seqs = tuple(s.model_copy(update={"path": str((base / s.path).resolve())}) for s in ds.sequences)
        return ds.model_copy(update={"sequences": seqs})


def is_dataset_file(path: str | Path) -> bool:
    """A dataset is given as a .yaml/.yml file; a sequence as a directory."""
    return Path(path).suffix in (".yaml", ".yml") and Path(path).is_file()
