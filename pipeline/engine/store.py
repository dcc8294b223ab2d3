"""The zarr v3 artifact store: one group per stage instance, the frame axis as chunk axis.

This is the only module that opens zarr. Layout: `<root>/<stage>/<key>/<artifact>` plus bookkeeping arrays per
instance: `_status` (0 missing, 1 done, 2 failed) int8, `_error` str and `_stamp` str (a hash of exactly what the
frame was computed from: the upstream frames' stamps or the input files' fingerprints), each over `frame` for a
per-frame stage or over `task` (length 1) for a reduction, and for per-frame stages the coordinate `frame` (the frame
numbers). A frame's status is set to done only after all of its outputs and its stamp are written, so a killed run
never leaves a frame that looks finished. Every group opens with `xarray.open_zarr(store, group="<stage>/<key>")`.
"""

from __future__ import annotations

import asyncio
import datetime as _dt
import hashlib
import json
import os
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zarr
import zarr.codecs
import zarr.storage
from totalcapture.pipeline.engine.errors import StoreError
from totalcapture.schemas.data_manifest import ArrayDecl

MISSING, DONE, FAILED = 0, 1, 2
STATUS, ERROR, STAMP, FRAME_COORD = "_status", "_error", "_stamp", "frame"
BOOKKEEPING = (STATUS, ERROR, STAMP, FRAME_COORD)
# An all-NaN frame is still a written frame. The array config is not persisted in the store, so every handle that
# writes applies it again (`_writable`); nothing is set process-wide.
_ARRAY_CONFIG = {"write_empty_chunks": True}
_local = threading.local()


def _writable(arr):
    return arr.with_config(_ARRAY_CONFIG)


def instance_key(stage: str, version: str, config_json: str, upstream: dict[str, str]) -> str:
    """Cache key: hash of (stage name, code version, canonical config JSON, upstream instance keys)."""
    payload = json.dumps(
        {"stage": stage, "version": version, "config": json.loads(config_json), "upstream": upstream},
        sort_keys=True,
        separators=(",", ":"),
    )
    return hashlib.sha256(payload.encode()).hexdigest()[:16]


def _is_url(location: str) -> bool:
    return "://" in location


def open_zarr_store(location: str):
    """A zarr store for a local path or any fsspec URL."""
    if _is_url(location) and not location.startswith("file://"):
        return zarr.storage.FsspecStore.from_url(location)
    path = Path(location.removeprefix("file://"))
    return zarr.storage.LocalStore(path)


def _compressors(name: str):
    return {
        "zstd": (zarr.codecs.ZstdCodec(level=3),),
        "blosc": (zarr.codecs.BloscCodec(cname="zstd", clevel=5),),
        "none": None,
    }[name]


def _fill_value(dtype: str):
    return np.nan if dtype.startswith("float") else (False if dtype == "bool" else 0)


@dataclass(frozen=True)
class ArraySpec:
    """A declared array with its sizes resolved."""

    name: str
    decl: ArrayDecl
    shape: tuple[int, ...]

    @property
    def chunks(self) -> tuple[int, ...]:
        return tuple(s if c == -1 else min(c, s) if s else 1 for c, s in zip(self.decl.chunks, self.shape))


class ArtifactStore:
    """The store at `WORK/store.zarr` (a path or an fsspec URL)."""

    def __init__(self, location: str, *, create: bool = True, check_writable: bool = True):
        self.location = str(location)
        if create and check_writable and not _is_url(self.location):
            path = Path(self.location)
            try:
                path.mkdir(parents=True, exist_ok=True)
                probe = path / f".write_test.{os.getpid()}.{threading.get_ident()}"
                probe.write_text("ok")
                probe.unlink()
            except OSError as exc:
                raise StoreError(f"{path}: work store is not writable ({exc.strerror or exc})") from exc
        self._store = open_zarr_store(self.location)
        try:
            self.root = zarr.open_group(self._store, mode="a" if create else "r")
        except Exception as exc:  # zarr raises several types for unreadable stores
            raise StoreError(f"{self.location}: cannot open zarr store ({exc})") from exc

    @classmethod
    def cached(cls, location: str) -> ArtifactStore:
        """One open store per thread and location (workers reuse it across tasks)."""
        stores = getattr(_local, "stores", None)
        if stores is None:
            stores = _local.stores = {}
        if location not in stores:
            stores[location] = cls(location, check_writable=False)
        return stores[location]

    # ------------------------------------------------------------------ instances
    def instances(self, stage: str | None = None) -> list[Instance]:
        out = []
        stages = [stage] if stage else sorted(k for k, _ in self.root.groups())
        for s in stages:
            if s not in self.root:
                continue
            for key, _ in sorted(self.root[s].groups()):
                out.append(Instance(self, s, key))
        return out

    def has_instance(self, stage: str, key: str) -> bool:
        return f"{stage}/{key}" in self.root

    def instance(self, stage: str, key: str) -> Instance:
        """An existing instance (handles are kept: opening zarr metadata costs milliseconds per array)."""
        cache = self.__dict__.setdefault("_instances", {})
        path = f"{stage}/{key}"
        if path not in cache:
            if not self.has_instance(stage, key):
                raise StoreError(f"{self.location}: no instance {stage}/{key}")
            cache[path] = Instance(self, stage, key)
        return cache[path]

    def ensure_instance(
        self, stage: str, key: str, attrs: dict, frames: tuple[int, ...] | None, arrays: list[ArraySpec]
    ) -> Instance:
        """Create the instance's group and arrays, or check that an existing one matches.

        frames: the frame numbers of a per-frame stage's sequence, or None for a reduction (one task, own dims).
        """
        path = f"{stage}/{key}"
        n = 1 if frames is None else len(frames)
        task_dim = ["task"] if frames is None else ["frame"]
        if path in self.root:
            inst = Instance(self, stage, key)
            if frames is not None and tuple(inst.frames) != tuple(frames):
                raise StoreError(
                    f"{self.location}/{path}: cached instance covers frames {inst.frames[0]}..{inst.frames[-1]} "
                    f"({len(inst.frames)}), the sequence now has {len(frames)}; use a new --work directory"
                )
            if STAMP not in inst.group:  # written before stamps existed: every frame counts as out of date
                inst.group.create_array(
                    STAMP, shape=(n,), chunks=(1,), dtype=str, fill_value="", dimension_names=task_dim
                )
            for spec in arrays:
                self._check_array(inst, spec)
            return inst
        group = self.root.require_group(path)
        group.attrs.update({**attrs, "frames": list(frames or ()), "kind": "frame" if frames else "reduction",
                            "created": _now()})  # fmt: skip
        group.create_array(STATUS, shape=(n,), chunks=(1,), dtype="int8", fill_value=0, dimension_names=task_dim,
                           config=_ARRAY_CONFIG)  # fmt: skip
        group.create_array(ERROR, shape=(n,), chunks=(1,), dtype=str, fill_value="", dimension_names=task_dim)
        group.create_array(STAMP, shape=(n,), chunks=(1,), dtype=str, fill_value="", dimension_names=task_dim)
        if frames is not None:
            coord = group.create_array(FRAME_COORD, shape=(n,), chunks=(n,), dtype="int64", fill_value=-1,
                                       dimension_names=["frame"])  # fmt: skip
            coord[:] = np.asarray(frames, dtype=np.int64)
        for spec in arrays:
            group.create_array(
                spec.name,
                shape=spec.shape,
                chunks=spec.chunks,
                dtype=spec.decl.dtype,
                fill_value=_fill_value(spec.decl.dtype),
                compressors=_compressors(spec.decl.compressor),
                dimension_names=list(spec.decl.dims),
                attributes={"description": spec.decl.description},
                config=_ARRAY_CONFIG,
            )
        return Instance(self, stage, key)

    def _check_array(self, inst: Instance, spec: ArraySpec) -> None:
        arr = inst.group.get(spec.name)
        where = f"{self.location}/{inst.path}/{spec.name}"
        if arr is None:
            raise StoreError(f"{where}: declared array missing from the cached instance")
        if tuple(arr.shape) != spec.shape or str(arr.dtype) != spec.decl.dtype:
            raise StoreError(
                f"{where}: cached array is {arr.dtype}{tuple(arr.shape)}, declaration wants {spec.decl.dtype}{spec.shape}"
            )

    def chunk_exists(self, key: str) -> bool:
        return (
            asyncio.run(self._store.exists(key))
            if not hasattr(self._store, "root")
            else (Path(self._store.root) / key).exists()
        )


class Instance:
    """One stage instance (a group): its arrays, per-frame status and attrs."""

    def __init__(self, store: ArtifactStore, stage: str, key: str):
        self.store, self.stage, self.key = store, stage, key
        self.path = f"{stage}/{key}"
        self.group = store.root[self.path]
        self._handles: dict[str, object] = {}
        self._attrs: dict | None = None

    def _array(self, name: str, writable: bool = False):
        """A kept handle of one array of the group (shapes and codecs never change after creation)."""
        k = (name, writable)
        if k not in self._handles:
            arr = self.group[name]
            self._handles[k] = _writable(arr) if writable else arr
        return self._handles[k]

    @property
    def attrs(self) -> dict:
        return dict(self.group.attrs)

    @property
    def frames(self) -> list[int]:
        """Frame numbers of a per-frame instance ([] for a reduction)."""
        return list(self.group.attrs.get("frames", []))

    @property
    def is_reduction(self) -> bool:
        return self.group.attrs.get("kind") == "reduction" or self.frames in ([], [-1])

    def frame_index(self, frame: int) -> int:
        try:
            return self.frames.index(frame)
        except ValueError:
            raise StoreError(f"{self.path}: frame {frame} is not in this instance") from None

    def status(self) -> np.ndarray:
        """(frame,) int8 (or (task,) for a reduction): MISSING, DONE or FAILED."""
        return np.asarray(self._array(STATUS)[:])

    def stamps(self) -> np.ndarray:
        """(frame,) str: what each finished frame was computed from ('' = unknown)."""
        if not self.has_stamps:
            return np.full(len(self.status()), "", dtype=object)
        return np.asarray([str(v) for v in self._array(STAMP)[:]], dtype=object)

    def stamp_at(self, index: int) -> str:
        return str(self._array(STAMP)[index]) if self.has_stamps else ""

    @property
    def has_stamps(self) -> bool:
        """Written by this version of the engine (earlier stores have no `_stamp`: their frames rerun once)."""
        if "_has_stamps" not in self.__dict__:
            self._has_stamps = STAMP in self.group
        return self._has_stamps

    def frame_done(self, index: int) -> bool:
        return int(self._array(STATUS)[index]) == DONE

    def errors(self) -> dict[int, str]:
        """Frame number (or -1 for a reduction) -> error text of failed tasks."""
        st = self.status()
        errs = self._array(ERROR)
        frames = self.frames or [-1]
        return {frames[i]: str(errs[i]) for i in np.flatnonzero(st == FAILED)}

    def array_names(self) -> list[str]:
        return sorted(k for k, _ in self.group.arrays() if k not in BOOKKEEPING)

    def write_frame(self, index: int, outputs: dict[str, np.ndarray], stamp: str = "") -> None:
        """Write one frame of every output (the whole arrays for a reduction), its stamp, then mark it done."""
        for name, value in outputs.items():
            arr = self._array(name, writable=True)
            value = np.asarray(value)
            expected = tuple(arr.shape) if self.is_reduction else tuple(arr.shape[1:])
            if value.shape != expected:
                raise StoreError(
                    f"{self.path}/{name}: task returned shape {value.shape}"
                    f"{'' if self.is_reduction else ' for one frame'}, expected {expected}"
                )
            if self.is_reduction:
                arr[...] = value.astype(arr.dtype, copy=False)
            else:
                arr[index] = value.astype(arr.dtype, copy=False)
        self._array(ERROR)[index] = ""
        if self.has_stamps:
            self._array(STAMP)[index] = stamp
        self._array(STATUS, writable=True)[index] = DONE

    def mark_failed(self, index: int, message: str) -> None:
        self._array(ERROR)[index] = message[:4000]
        self._array(STATUS, writable=True)[index] = FAILED

    def read_frame(self, name: str, index: int) -> np.ndarray:
        """Strict read of one finished frame: a frame not marked done, or a missing chunk, is an error."""
        if not self.frame_done(index):
            raise StoreError(f"{self.path}: frame {self.frames[index]} of {name!r} is not finished")
        arr = self._array(name)
        chunk_key = f"{self.path}/{name}/c/" + "/".join([str(index)] + ["0"] * (arr.ndim - 1))
        if arr.chunks[0] == 1 and all(c == s for c, s in zip(arr.chunks[1:], arr.shape[1:])):
            if not self.store.chunk_exists(chunk_key):
                raise StoreError(f"{self.path}/{name}: chunk for frame {self.frames[index]} is missing on disk")
        return np.asarray(arr[index])

    def read_all(self, name: str) -> np.ndarray:
        """All frames of one array (unfinished frames are left as the fill value), or a reduction's whole array."""
        return np.asarray(self._array(name)[...])

    def read_reduction(self, name: str) -> np.ndarray:
        """Strict read of a finished reduction's array."""
        if not self.frame_done(0):
            raise StoreError(f"{self.path}: reduction {self.stage!r} is not finished")
        return np.asarray(self._array(name)[...])

    def set_attrs(self, **values) -> None:
        self.group.attrs.update(values)


def _now() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
