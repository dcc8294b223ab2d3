"""The zarr v3 artifact store: one group per stage instance, the frame axis as chunk axis, frames in blocks.

This is the only module that opens zarr. Layout: `<root>/<stage>/<key>/<artifact>` plus bookkeeping arrays per
instance: `_status` (0 missing, 1 done, 2 failed) int8, `_error` str and `_stamp` str (a hash of exactly what the
frame was computed from: the upstream frames' stamps or the input files' fingerprints), each over `frame` for a
per-frame stage or over `task` (length 1) for a reduction, and for per-frame stages the coordinate `frame` (the frame
numbers). A frame's status is set to done only after all of its outputs and its stamp are written, so a killed run
never leaves a frame that looks finished. Every group opens with `xarray.open_zarr(store, group="<stage>/<key>")`.

Blocks: a per-frame instance is created with `block` frames per block (its attribute `block`). Each artifact has
one file per block: one chunk of the block's frames, or, for frames of `SHARD_MIN_FRAME_BYTES` or more, a zarr v3
shard of one inner chunk per frame (so such a frame reads alone); the bookkeeping arrays are chunked by block. A
block is written by one task at a time (the engine schedules one task per block), so no two writers ever share a
file. Instances written before blocks existed have `block` 1 (one chunk file per frame) and keep working.

Integrity: zarr writes every chunk file atomically (a temporary file renamed into place), and every array carries a
CRC-32C checksum codec, so a truncated or garbled chunk fails to decode (`CorruptChunkError`) instead of reading as
wrong numbers; `verify_instance` finds such frames and `invalidate` makes the next run recompute them. A run holds a
lock per stage instance it writes (`InstanceLocks`, files beside the store: `<store>.locks/<stage>/<key>.json` naming
the holder); a lock whose process died is detected and cleared.
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime as _dt
import errno
import hashlib
import json
import logging
import os
import socket
import sys
import threading
import time
import uuid
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zarr
import zarr.codecs
import zarr.storage
from totalcapture.pipeline.engine.errors import CorruptChunkError, LockError, StoreError, StoreFullError
from totalcapture.schemas.data_manifest import ArrayDecl

MISSING, DONE, FAILED = 0, 1, 2
STATUS, ERROR, STAMP, FRAME_COORD = "_status", "_error", "_stamp", "frame"
BOOKKEEPING = (STATUS, ERROR, STAMP, FRAME_COORD)
COMPLETE = "complete"
"""Group attribute written last when an instance is created."""
# An all-NaN frame is still a written frame. The array config is not persisted in the store, so every handle that
# writes applies it again (`_writable`); nothing is set process-wide.
_ARRAY_CONFIG = {"write_empty_chunks": True}
_local = threading.local()
log = logging.getLogger(__name__)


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
    """The bytes-to-bytes codecs of a declared compressor, each followed by a CRC-32C checksum of the chunk."""
    checksum = zarr.codecs.Crc32cCodec()
    return {
        "zstd": (zarr.codecs.ZstdCodec(level=3), checksum),
        "blosc": (zarr.codecs.BloscCodec(cname="zstd", clevel=5), checksum),
        "none": (checksum,),
    }[name]


def _full_disk(exc: OSError) -> bool:
    return exc.errno in (errno.ENOSPC, errno.EDQUOT)


def _store_write_error(where: str, exc: OSError) -> StoreError:
    """A `StoreError` for an OSError raised while writing (full disk, read-only file system, permissions)."""
    if _full_disk(exc):
        return StoreFullError(
            f"{where}: no space left on the store's file system ({exc.strerror}); finished frames are kept: free "
            "space and rerun the same command to resume"
        )
    if exc.errno in (errno.EROFS, errno.EACCES, errno.EPERM):
        return StoreError(f"{where}: work store is not writable ({exc.strerror}); finished frames are kept")
    return StoreError(f"{where}: writing the store failed ({exc.strerror or exc})")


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
        """Every fully created stage instance (one whose creation a kill interrupted is left out until a run
        recreates it)."""
        out = []
        with warnings.catch_warnings():  # leftovers of killed writes (`*.partial`, half-created arrays) are skipped
            warnings.filterwarnings("ignore", message="Object at .* is not recognized", category=UserWarning)
            stages = [stage] if stage else sorted(k for k, _ in self.root.groups())
            for s in stages:
                if s not in self.root:
                    continue
                for key, _ in sorted(self.root[s].groups()):
                    if not self._incomplete(f"{s}/{key}", []):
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
        self,
        stage: str,
        key: str,
        attrs: dict,
        frames: tuple[int, ...] | None,
        arrays: list[ArraySpec],
        block: int = 1,
        optional: tuple[str, ...] = (),
    ) -> Instance:
        """Create the instance's group and arrays, or check that an existing one matches.

        frames: the frame numbers of a per-frame stage's sequence, or None for a reduction (one task, own dims).
        block: frames per block of a new per-frame instance (an existing instance keeps its own). optional: arrays
        an existing instance may lack (outputs that are only stored on request and otherwise recomputed).
        """
        path = f"{stage}/{key}"
        n = 1 if frames is None else len(frames)
        block = 1 if frames is None else max(1, min(int(block), n))
        task_dim = ["task"] if frames is None else ["frame"]
        if path in self.root and self._incomplete(path, arrays):
            # a run killed while creating the instance: nothing in it can be finished, so it is created again
            log.warning(
                "%s/%s: incomplete stage instance (a run was killed creating it); recreating it", self.location, path
            )
            del self.root[path]
            self.__dict__.get("_instances", {}).pop(path, None)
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
                if spec.name in optional and spec.name not in inst.group:
                    continue
                self._check_array(inst, spec)
            return inst
        group = self.root.require_group(path)
        # one write of the group's metadata (attrs.update writes it once per key: slow with 100k frame numbers)
        group.update_attributes(
            {
                **attrs,
                "frames": list(frames or ()),
                "kind": "frame" if frames else "reduction",
                "created": _now(),
                "block": block,
            }
        )
        book = _compressors("zstd")
        group.create_array(
            STATUS,
            shape=(n,),
            chunks=(block,),
            dtype="int8",
            fill_value=0,
            dimension_names=task_dim,
            config=_ARRAY_CONFIG,
            compressors=book,
        )
        group.create_array(
            ERROR, shape=(n,), chunks=(block,), dtype=str, fill_value="", dimension_names=task_dim, compressors=book
        )
        group.create_array(
            STAMP, shape=(n,), chunks=(block,), dtype=str, fill_value="", dimension_names=task_dim, compressors=book
        )
        if frames is not None:
            coord = group.create_array(
                FRAME_COORD, shape=(n,), chunks=(n,), dtype="int64", fill_value=-1, dimension_names=["frame"]
            )
            coord[:] = np.asarray(frames, dtype=np.int64)
        for spec in arrays:
            chunks, shards = _block_layout(spec, block if frames is not None else 1)
            group.create_array(
                spec.name,
                shape=spec.shape,
                chunks=chunks,
                shards=shards,
                dtype=spec.decl.dtype,
                fill_value=_fill_value(spec.decl.dtype),
                compressors=_compressors(spec.decl.compressor),
                dimension_names=list(spec.decl.dims),
                attributes={"description": spec.decl.description},
                config=_ARRAY_CONFIG,
            )
        group.attrs.update({COMPLETE: True})  # last: an instance without it was never fully created
        return Instance(self, stage, key)

    def _incomplete(self, path: str, arrays: list[ArraySpec]) -> bool:
        group = self.root[path]
        attrs = group.attrs
        if attrs.get(COMPLETE):
            return False
        # stores written before the marker existed are complete when their bookkeeping and arrays are all there
        names = {k for k, _ in group.arrays()}
        needed = {STATUS, ERROR} | {a.name for a in arrays}
        if attrs.get("kind") == "frame":
            needed.add(FRAME_COORD)
        return "kind" not in attrs or not needed <= names

    def _check_array(self, inst: Instance, spec: ArraySpec) -> None:
        arr = inst.group.get(spec.name)
        where = f"{self.location}/{inst.path}/{spec.name}"
        if arr is None:
            raise StoreError(f"{where}: declared array missing from the cached instance")
        if tuple(arr.shape) != spec.shape or str(arr.dtype) != spec.decl.dtype:
            raise StoreError(
                f"{where}: cached array is {arr.dtype}{tuple(arr.shape)}, declaration wants {spec.decl.dtype}{spec.shape}"
            )

    def chunk_names(self, prefix: str) -> set[str]:
        """Chunk keys under `prefix` (an array's `.../c`), relative to it ('3/0/0'); one listing per array."""
        if hasattr(self._store, "root"):
            base = Path(self._store.root) / prefix
            if not base.is_dir():
                return set()
            return {
                str(Path(dirpath, f).relative_to(base).as_posix())
                for dirpath, _, files in os.walk(base)
                for f in files
                if not f.endswith(".partial")
            }

        async def _list():
            return [k async for k in self._store.list_prefix(prefix + "/")]

        return {k[len(prefix) + 1 :] for k in asyncio.run(_list())}

    def chunk_exists(self, key: str) -> bool:
        return (
            asyncio.run(self._store.exists(key))
            if not hasattr(self._store, "root")
            else (Path(self._store.root) / key).exists()
        )

    def read_bytes(self, key: str) -> bytes | None:
        """The raw bytes of one stored file (a chunk or shard, as encoded: nothing is decoded); None if absent."""
        if hasattr(self._store, "root"):
            try:
                return (Path(self._store.root) / key).read_bytes()
            except FileNotFoundError:
                return None
        from zarr.core.buffer import default_buffer_prototype

        buf = asyncio.run(self._store.get(key, prototype=default_buffer_prototype()))
        return None if buf is None else buf.to_bytes()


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
        if "_is_reduction" not in self.__dict__:
            self._is_reduction = self.group.attrs.get("kind") == "reduction" or self.frames in ([], [-1])
        return self._is_reduction

    @property
    def block(self) -> int:
        """Frames per block (1 for a reduction and for instances written before blocks existed)."""
        if "_block" not in self.__dict__:
            self._block = int(self.group.attrs.get("block", 1))
        return self._block

    def frame_index(self, frame: int) -> int:
        index = self.__dict__.get("_index")
        if index is None:
            index = self._index = {f: i for i, f in enumerate(self.frames)}
        try:
            return index[frame]
        except KeyError:
            raise StoreError(f"{self.path}: frame {frame} is not in this instance") from None

    def status_span(self, lo: int, hi: int) -> np.ndarray:
        """(hi - lo,) int8 status of frames lo..hi-1 (indices)."""
        try:
            return np.asarray(self._array(STATUS)[lo:hi])
        except Exception as exc:
            raise self._status_error(exc) from exc

    def _status_error(self, exc: Exception) -> CorruptChunkError:
        return CorruptChunkError(
            f"{self.store.location}/{self.path}/{STATUS}: cannot decode the frame status ({type(exc).__name__}: "
            f"{exc}); run `totalcapture verify WORK --repair`"
        )

    def stamp_span(self, lo: int, hi: int) -> np.ndarray:
        """(hi - lo,) stamps of frames lo..hi-1 (indices) as str objects."""
        if not self.has_stamps:
            return np.full(hi - lo, "", dtype=object)
        return np.asarray([str(v) for v in self._array(STAMP)[lo:hi]], dtype=object)

    def status(self) -> np.ndarray:
        """(frame,) int8 (or (task,) for a reduction): MISSING, DONE or FAILED."""
        try:
            arr = self._array(STATUS)
            if arr.nchunks_initialized == 0:  # nothing written yet (one listing instead of a read per block)
                return np.full(arr.shape, MISSING, np.int8)
            return np.asarray(arr[:])
        except Exception as exc:  # a garbled status chunk: name it; `verify --repair` resets it
            raise self._status_error(exc) from exc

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
        """Write one frame of every output (the whole arrays for a reduction), its stamp, then mark it done.

        A full disk or read-only file system raises `StoreFullError` / `StoreError`; the frame stays not done."""
        self.write_frames([index], [self.check_frame(outputs)], [stamp])

    def check_frame(self, outputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """One frame's outputs (a reduction's whole arrays) as stored (the arrays' dtypes); a wrong shape raises
        `StoreError` naming the array. Outputs the instance does not store (`optional` at creation) are dropped."""
        out = {}
        for name, value in outputs.items():
            spec = self._frame_spec(name)
            if spec is None:
                continue
            expected, dtype = spec
            value = np.asarray(value)
            if value.shape != expected:
                raise StoreError(
                    f"{self.path}/{name}: task returned shape {value.shape}"
                    f"{'' if self.is_reduction else ' for one frame'}, expected {expected}"
                )
            out[name] = value.astype(dtype, copy=False)
        return out

    def _frame_spec(self, name: str) -> tuple[tuple[int, ...], np.dtype] | None:
        """(shape of one frame (a reduction's whole shape), dtype) of a stored array, None if not stored; kept,
        since zarr's shape and dtype properties cost more than the check itself."""
        specs = self.__dict__.setdefault("_frame_specs", {})
        if name not in specs:
            if name not in self.stored_names:
                specs[name] = None
            else:
                arr = self._array(name)
                specs[name] = (tuple(arr.shape) if self.is_reduction else tuple(arr.shape[1:]), np.dtype(arr.dtype))
        return specs[name]

    @property
    def stored_names(self) -> frozenset[str]:
        if "_stored_names" not in self.__dict__:
            self._stored_names = frozenset(self.array_names())
        return self._stored_names

    def write_frames(self, indices: list[int], outputs: list[dict[str, np.ndarray]], stamps: list[str]) -> None:
        """Write several frames of one block (outputs as `check_frame` returns them), their stamps, then mark them
        done: one write per array (its block file rewritten once), status last."""
        try:
            self._write_frames(indices, outputs, stamps)
        except OSError as exc:
            what = (
                self._where(indices[0])
                if len(indices) == 1
                else f"frames {self.frames[min(indices)]}..{self.frames[max(indices)]}"
            )
            raise _store_write_error(f"{self.store.location}/{self.path}, {what}", exc) from exc

    def _where(self, index: int) -> str:
        return "reduction" if self.is_reduction else f"frame {self.frames[index]}"

    def _write_frames(self, indices: list[int], outputs: list[dict[str, np.ndarray]], stamps: list[str]) -> None:
        if self.is_reduction:
            for name, value in outputs[0].items():
                self._array(name, writable=True)[...] = value
            self._array(ERROR)[0] = ""
            if self.has_stamps:
                self._array(STAMP)[0] = stamps[0]
            self._array(STATUS, writable=True)[0] = DONE
            return
        idx = np.asarray(indices, dtype=np.int64)
        lo, hi = int(idx.min()), int(idx.max()) + 1
        rel = idx - lo
        whole = len(idx) == hi - lo
        if whole:  # every array of the block at once (zarr's IO and codecs overlap: one event-loop round trip)
            jobs = [
                (self._array(n, writable=True), slice(lo, hi), np.stack([o[n] for o in outputs])) for n in outputs[0]
            ]
            jobs.append((self._array(ERROR), slice(lo, hi), np.full(hi - lo, "", dtype=object)))
            if self.has_stamps:
                jobs.append((self._array(STAMP), slice(lo, hi), np.asarray(stamps, dtype=object)))
            _write_together(jobs)
            self._set_span(STATUS, lo, hi, rel, DONE)  # last: the frames are done once everything is written
            return
        for name in outputs[0]:
            arr = self._array(name, writable=True)
            stacked = np.stack([o[name] for o in outputs])
            try:  # frames between the written ones keep what they hold (a block file is rewritten as a whole)
                span = np.asarray(arr[lo:hi])
            except Exception:  # a corrupt neighbour: write frame by frame instead
                for k, i in enumerate(idx):
                    arr[int(i)] = stacked[k]
                continue
            span[rel] = stacked
            arr[lo:hi] = span
        self._set_span(ERROR, lo, hi, rel, "")
        if self.has_stamps:
            self._set_span(STAMP, lo, hi, rel, np.asarray(stamps, dtype=object))
        self._set_span(STATUS, lo, hi, rel, DONE)

    def _set_span(self, name: str, lo: int, hi: int, rel: np.ndarray, value) -> None:
        """Set entries lo + rel of a bookkeeping array, writing its span once."""
        arr = self._array(name, writable=name == STATUS)
        if len(rel) == hi - lo:
            span = np.empty(hi - lo, dtype=object if name != STATUS else np.int8)
        else:
            span = np.asarray(arr[lo:hi]).astype(object if name != STATUS else np.int8)
        span[rel] = value
        arr[lo:hi] = span

    def mark_failed(self, index: int, message: str) -> None:
        """Record a failed frame (best effort: on a full or read-only store the failure is only logged)."""
        self.mark_failed_many([index], [message])

    def mark_failed_many(self, indices: list[int], messages: list[str]) -> None:
        """Record failed frames of one block, one write per bookkeeping array (best effort, as `mark_failed`)."""
        if not indices:
            return
        idx = np.asarray(indices, dtype=np.int64)
        lo, hi = int(idx.min()), int(idx.max()) + 1
        try:
            self._set_span(ERROR, lo, hi, idx - lo, np.asarray([m[:4000] for m in messages], dtype=object))
            self._set_span(STATUS, lo, hi, idx - lo, FAILED)
        except OSError as exc:
            log.warning(
                "%s/%s: cannot record the failure of %s (%s)",
                self.store.location,
                self.path,
                self._where(int(idx[0])),
                exc.strerror or exc,
            )

    def invalidate(self, index: int, reason: str) -> None:
        """Mark a frame not done (its chunks will be rewritten by the next run), logging why."""
        log.warning("%s/%s: %s: %s; it will be recomputed", self.store.location, self.path, self._where(index), reason)
        self._array(STATUS, writable=True)[index] = MISSING
        if self.has_stamps:
            self._array(STAMP)[index] = ""

    def read_frame(self, name: str, index: int) -> np.ndarray:
        """Strict read of one finished frame: a frame not marked done, or a missing chunk, is an error (a missing or
        damaged chunk: `CorruptChunkError` naming the stage, instance, frame and array, with `.damage`)."""
        if not self.frame_done(index):
            raise StoreError(f"{self.path}: frame {self.frames[index]} of {name!r} is not finished")
        arr = self._array(name)
        if _frame_chunked(arr):
            key = self._chunk_key(name, arr, index)
            if not self.store.chunk_exists(key):
                raise self.damaged(
                    name,
                    {index: f"the chunk file {_relative(key)} is missing on disk"},
                    f"chunk for frame {self.frames[index]} is missing on disk",
                )
        return self._decode(name, arr, index)

    def read_span(self, name: str, lo: int, hi: int, done: np.ndarray) -> np.ndarray:
        """Frames lo..hi-1 (indices) of one array in one read; `done` (hi - lo,) bool: frames that must exist (a
        missing file of a done frame is an error, not fill values). A corrupt chunk raises `CorruptChunkError`
        (read the frames one by one to find it)."""
        arr = self._array(name)
        if _frame_chunked(arr):
            per = _frames_per_file(arr)
            for b in np.unique((lo + np.flatnonzero(done)) // per):
                i = int(b) * per
                if not self.store.chunk_exists(self._chunk_key(name, arr, i)):
                    first = lo + int(np.flatnonzero(done & ((lo + np.arange(hi - lo)) // per == b))[0])
                    raise StoreError(f"{self.path}/{name}: chunk for frame {self.frames[first]} is missing on disk")
        return self._decode(name, arr, slice(lo, hi), find=False)

    def _chunk_key(self, name: str, arr, index: int) -> str:
        """The file holding frame `index` (its shard, for a sharded array)."""
        return f"{self.path}/{name}/c/" + "/".join([str(index // _frames_per_file(arr))] + ["0"] * (arr.ndim - 1))

    def _decode(self, name: str, arr, index, find: bool = True) -> np.ndarray:
        """arr[index]; a chunk that does not decode raises `CorruptChunkError` naming the damaged frames (found by
        `check_chunks` on the frames read, unless `find` is False: the engine reads spans and retries per frame)."""
        try:
            return np.asarray(arr[index])
        except Exception as exc:  # checksum mismatch, truncated or garbled compressed data, ...
            what = f"{type(exc).__name__}: {str(exc)[:200]}"
            if isinstance(index, int):
                raise self.damaged(name, {index: f"its chunk does not decode ({what})"}) from exc
            if not find:
                raise CorruptChunkError(
                    f"{self.store.location}/{self.path}/{name}: a chunk of the frames read is corrupt ({what}); "
                    f"{_REPAIR_HINT}"
                ) from exc
            raise self.damaged(name, self._find_damage(name, index), fallback=what) from exc

    def _find_damage(self, name: str, index) -> dict[int, str]:
        """The damaged finished frames among those `index` (a slice or `...`) selects, for one array."""
        n = 1 if self.is_reduction else len(self.frames)
        sel = np.arange(n)[index if isinstance(index, slice) else slice(None)]
        bad = self.check_chunks(sel, [name])
        return bad or self.verify(sel, [name])

    def damaged(self, name: str, bad: dict[int, str], note: str = "", fallback: str = "") -> CorruptChunkError:
        """A `CorruptChunkError` for damaged frames `bad` (index -> what is wrong) of array `name`: its message
        names the stage, instance, frames and array and gives the repair; `.damage` holds the same as `Damage`."""
        attrs = self.attrs
        seq = attrs.get("sequence")
        damage = Damage(
            self.store.location,
            self.stage,
            self.key,
            name,
            dict(sorted(bad.items())),
            tuple(() if self.is_reduction else (int(self.frames[i]) for i in sorted(bad))),
            seq if isinstance(seq, str) else None,
            attrs.get("sequence_name"),
        )
        err = CorruptChunkError(damage.message(note=note, fallback=fallback))
        err.damage = damage  # type: ignore[attr-defined]
        return err

    def verify(self, indices=None, names: list[str] | None = None) -> dict[int, str]:
        """Decode every chunk of the finished frames (or of `indices`, if done): index -> what is wrong.

        A chunk that fails its checksum or cannot be decoded, or a missing chunk of a whole-frame chunked array,
        makes its frame corrupt. Reductions are checked as one task (index 0). `names`: these arrays only (default:
        every array and the stamps)."""
        status = self.status()
        done = np.flatnonzero(status == DONE)
        if indices is not None:
            done = np.intersect1d(done, np.asarray(sorted(indices), dtype=np.int64))
        bad: dict[int, str] = {}
        if len(done) == 0:
            return bad
        if names is None:
            names = self.array_names() + ([STAMP] if self.has_stamps else [])
        for name in names:
            arr = self._array(name)
            if self.is_reduction:
                try:
                    np.asarray(arr[...])
                except Exception as exc:
                    bad.setdefault(0, f"{name}: cannot decode ({type(exc).__name__})")
                continue
            present = self.store.chunk_names(f"{self.path}/{name}/c") if _frame_chunked(arr) else None
            per = _frames_per_file(arr)
            for b in np.unique(done // per):  # one read per file; frame by frame only where it fails
                group = [int(i) for i in done[done // per == b] if int(i) not in bad]
                if not group:
                    continue
                if present is not None and self._chunk_key(name, arr, group[0]).rsplit("/c/", 1)[1] not in present:
                    bad.update({i: f"{name}: chunk missing" for i in group})
                    continue
                try:
                    np.asarray(arr[group[0] : group[-1] + 1])
                    continue
                except Exception:
                    pass
                for i in group:
                    try:
                        np.asarray(arr[i])
                    except Exception as exc:
                        bad[i] = f"{name}: cannot decode ({type(exc).__name__}: {str(exc)[:120]})"
        return bad

    def check_chunks(self, indices=None, names: list[str] | None = None) -> dict[int, str]:
        """The cheap integrity check of finished frames (or of `indices`, if done): index -> what is wrong.

        Nothing is decompressed: every file holding those frames of the arrays `names` (default: every stored
        array) must exist, be long enough for its checksum, and match its CRC-32C (the last codec of every array:
        `_compressors`); for a shard, its index's checksum and then each inner chunk's (so a damaged frame is named
        alone). A damaged chunk of a block makes every finished frame of the block damaged (they are recomputed
        together). Arrays without a trailing checksum codec (none written by this engine) are decoded instead
        (`verify`). Reductions are checked as one task (index 0)."""
        status = self.status()
        done = np.flatnonzero(status == DONE)
        if indices is not None:
            done = np.intersect1d(done, np.asarray(sorted(np.asarray(indices).tolist()), dtype=np.int64))
        bad: dict[int, str] = {}
        if len(done) == 0:
            return bad
        for name in names if names is not None else self.array_names():
            arr = self._array(name)
            layout = _crc_layout(arr)
            if layout is None or (not self.is_reduction and not _frame_chunked(arr)):
                for i, reason in self.verify(done, [name]).items():
                    bad.setdefault(i, reason)
                continue
            prefix = f"{self.path}/{name}/c"
            present = self.store.chunk_names(prefix)
            if self.is_reduction:
                reason = self._check_reduction_files(name, arr, prefix, present, layout)
                if reason:
                    bad.setdefault(0, reason)
                continue
            per = _frames_per_file(arr)
            for b in np.unique(done // per):
                group = [int(i) for i in done[done // per == b]]
                key = self._chunk_key(name, arr, group[0])
                rel = key.rsplit("/c/", 1)[1]
                data = self.store.read_bytes(key) if rel in present else None
                if data is None:
                    found = {i: f"{name}: the chunk file c/{rel} is missing" for i in group}
                elif layout == "shard":
                    found = _check_shard(name, arr, rel, data, [i - int(b) * per for i in group], int(b) * per)
                else:
                    why = _crc_problem(data)
                    found = {i: f"{name}: the chunk file c/{rel} {why}" for i in group} if why else {}
                for i, reason in found.items():
                    bad.setdefault(i, reason)
        return bad

    def _check_reduction_files(self, name: str, arr, prefix: str, present: set[str], layout: str) -> str | None:
        """What is wrong with a reduction's array files (every chunk of its grid must exist), or None."""
        grid = [-(-n // c) if n else 1 for n, c in zip(arr.shape, arr.shards or arr.chunks)]
        expected = int(np.prod(grid)) if arr.ndim else 1
        if len(present) < expected:
            return f"{name}: {expected - len(present)} of its {expected} chunk files are missing"
        for rel in sorted(present):
            data = self.store.read_bytes(f"{prefix}/{rel}")
            if data is None:
                return f"{name}: the chunk file c/{rel} is missing"
            if layout == "shard":
                inner = int(np.prod([s // c for s, c in zip(arr.shards, arr.chunks)]))
                found = _check_shard(name, arr, rel, data, list(range(inner)), 0)
                if found:
                    return next(iter(found.values()))
            else:
                why = _crc_problem(data)
                if why:
                    return f"{name}: the chunk file c/{rel} {why}"
        return None

    def read_all(self, name: str) -> np.ndarray:
        """All frames of one array (unfinished frames are left as the fill value), or a reduction's whole array.

        A missing file of a finished frame, or a chunk that does not decode, raises `CorruptChunkError` naming the
        stage, instance, damaged frames and array (found with `check_chunks`), with the repair (`Damage`)."""
        arr = self._array(name)
        if not self.is_reduction and _frame_chunked(arr):
            done = np.flatnonzero(self.status() == DONE)
            if len(done):
                per = _frames_per_file(arr)
                present = self.store.chunk_names(f"{self.path}/{name}/c")
                missing = {}
                for b in np.unique(done // per):
                    rel = self._chunk_key(name, arr, int(b) * per).rsplit("/c/", 1)[1]
                    if rel not in present:
                        missing.update(
                            {int(i): f"{name}: the chunk file c/{rel} is missing" for i in done[done // per == b]}
                        )
                if missing:
                    raise self.damaged(name, missing)
        return self._decode(name, arr, ...)

    def read_reduction(self, name: str) -> np.ndarray:
        """Strict read of a finished reduction's array."""
        if not self.frame_done(0):
            raise StoreError(f"{self.path}: reduction {self.stage!r} is not finished")
        return self._decode(name, self._array(name), ...)

    def set_attrs(self, **values) -> None:
        self.group.attrs.update(values)


def _write_together(jobs: list[tuple]) -> None:
    """(array, selection, value) writes run concurrently on zarr's event loop."""
    from zarr.core.sync import sync

    async def _all():
        await asyncio.gather(*(arr.async_array.setitem(sel, value) for arr, sel, value in jobs))

    sync(_all())


def _frame_chunked(arr) -> bool:
    """Chunks (inner chunks of a shard, or chunks of a block of frames) that hold whole frames: the layout of every
    per-frame artifact, where a file holds frames `_frames_per_file` at a time."""
    return all(c == n for c, n in zip(arr.chunks[1:], arr.shape[1:]))


SHARD_MIN_FRAME_BYTES = 64 * 1024
"""A per-frame array with frames at least this large is sharded (one file per block, one inner chunk per frame,
so that one frame reads alone); a smaller one is one chunk per block: zarr encodes every inner chunk of a shard
separately, which costs ~0.4 ms per chunk, 26 ms to write a block of 64 frames of 13 KB against 3.4 ms as one chunk
(`benchmarks/bench_store_layout.py`), while reading one frame of a small block-sized chunk costs well under a
millisecond."""


def _block_layout(spec: ArraySpec, block: int) -> tuple[tuple[int, ...], tuple[int, ...] | None]:
    """(chunks, shards) of an array in an instance with `block` frames per block: one file per block either way."""
    if block <= 1 or spec.chunks[0] != 1:
        return spec.chunks, None
    frame_bytes = int(np.prod(spec.shape[1:], dtype=np.int64)) * np.dtype(spec.decl.dtype).itemsize
    if frame_bytes >= SHARD_MIN_FRAME_BYTES:
        return spec.chunks, (block, *spec.chunks[1:])
    return (block, *spec.chunks[1:]), None


def _frames_per_file(arr) -> int:
    """Frames stored in one file: the shard's length along the frame axis, else the chunk's."""
    shards = getattr(arr, "shards", None)
    return int(shards[0]) if shards else int(arr.chunks[0])


_REPAIR_HINT = "run `totalcapture verify WORK --repair`, then rerun to recompute it"
_NO_CHUNK = 2**64 - 1
"""A shard index's offset and length of an inner chunk that was never written."""


def _crc_layout(arr) -> str | None:
    """'chunk' when every chunk file ends with a CRC-32C of the rest (the last codec is `Crc32cCodec`), 'shard' for
    a shard whose index and inner chunks end with one each, else None."""
    codecs = arr.metadata.codecs
    if len(codecs) == 1 and isinstance(codecs[0], zarr.codecs.ShardingCodec):
        shard = codecs[0]
        inner_ok = shard.codecs and isinstance(shard.codecs[-1], zarr.codecs.Crc32cCodec)
        index_ok = shard.index_codecs and isinstance(shard.index_codecs[-1], zarr.codecs.Crc32cCodec)
        return "shard" if inner_ok and index_ok else None
    return "chunk" if codecs and isinstance(codecs[-1], zarr.codecs.Crc32cCodec) else None


def _crc_problem(data: bytes | memoryview) -> str | None:
    """What is wrong with an encoded chunk whose last 4 bytes are the CRC-32C of the rest (little-endian), or None."""
    import google_crc32c  # zarr's own checksum codec uses it

    if len(data) < 5:
        return f"is truncated ({len(data)} bytes)"
    if google_crc32c.value(bytes(data[:-4])) != int.from_bytes(bytes(data[-4:]), "little"):
        return f"fails its CRC-32C checksum (truncated or garbled; {len(data)} bytes)"
    return None


def _check_shard(name: str, arr, rel: str, data: bytes, inner: list[int], first: int) -> dict[int, str]:
    """Damaged inner chunks `inner` (positions in the shard; frame index `first` + position) of one shard file."""
    shard = arr.metadata.codecs[0]
    n_inner = int(np.prod([s // c for s, c in zip(arr.shards, arr.chunks)]))
    size = 16 * n_inner + 4
    where = f"{name}: the shard file c/{rel}"
    if len(data) < size:
        return {first + k: f"{where} is truncated ({len(data)} bytes, its index alone is {size})" for k in inner}
    at_end = str(getattr(shard.index_location, "value", shard.index_location)) == "end"
    index = data[-size:] if at_end else data[:size]
    why = _crc_problem(index)
    if why:
        return {first + k: f"{where}'s index {why}" for k in inner}
    table = np.frombuffer(index[:-4], dtype="<u8").reshape(n_inner, 2)
    out = {}
    for k in inner:
        offset, length = (int(v) for v in table[k])
        if offset == _NO_CHUNK and length == _NO_CHUNK:
            out[first + k] = f"{where} has no chunk for this frame"
        elif offset + length > len(data):
            out[first + k] = f"{where} is truncated (the frame's chunk ends at byte {offset + length} of {len(data)})"
        else:
            why = _crc_problem(memoryview(data)[offset : offset + length])
            if why:
                out[first + k] = f"{where}: the frame's chunk {why}"
    return out


def _relative(key: str) -> str:
    """'stage/key/array/c/3/0' -> 'c/3/0' (the chunk file, relative to its array)."""
    return "c/" + key.rsplit("/c/", 1)[1] if "/c/" in key else key


@dataclass(frozen=True)
class Damage:
    """Damaged finished frames of one array of one stage instance, as a reader found them."""

    location: str
    """The store (`WORK/store.zarr`)."""
    stage: str
    key: str
    array: str
    bad: dict[int, str]
    """Frame index (0 for a reduction) -> what is wrong."""
    frames: tuple[int, ...]
    """The damaged frame numbers (() for a reduction)."""
    sequence: str | None = None
    """The sequence folder the instance was computed from (None for a dataset's reduction)."""
    sequence_name: str | None = None

    @property
    def work(self) -> str:
        return self.location.removesuffix("/").removesuffix("/store.zarr")

    @property
    def what(self) -> str:
        if not self.frames:
            return "the reduction's result"
        shown = ", ".join(map(str, self.frames[:10])) + (
            f" (+{len(self.frames) - 10} more)" if len(self.frames) > 10 else ""
        )
        return f"frame {shown}" if len(self.frames) == 1 else f"frames {shown}"

    def repair_commands(self) -> list[str]:
        """The commands that recompute the damaged frames: mark them for recomputation, then the run."""
        seq = self.sequence if self.sequence else "SEQ"
        return [
            f"totalcapture verify {self.work} --repair",
            f"totalcapture run {seq} --work {self.work} --until {self.stage}",
        ]

    def message(self, note: str = "", fallback: str = "") -> str:
        first = next(iter(self.bad.values()), fallback or "it does not decode").removeprefix(f"{self.array}: ")
        why = first if len(set(self.bad.values())) <= 1 else f"{first}; and {len(self.bad) - 1} more"
        verify, rerun = self.repair_commands()
        return (
            f"{self.location}/{self.stage}/{self.key}/{self.array}: {self.what} of stage {self.stage} (instance "
            f"{self.key}, array {self.array}) {'is' if len(self.frames) <= 1 else 'are'} damaged on disk ({why})"
            f"{'; ' + note if note else ''}. To recompute "
            f"{'it' if len(self.frames) <= 1 else 'them'}: `{verify}`, then `{rerun}` (with the --config / --model "
            "of the run that computed it)"
        )


class _PendingZarrReads(logging.Filter):
    """asyncio's "Task was destroyed but it is pending!" (and "Task exception was never retrieved") for zarr's
    sibling chunk reads of a read that failed: the failure itself is reported (`CorruptChunkError`, naming the
    damaged frames); zarr's internals are not the user's business."""

    def filter(self, record: logging.LogRecord) -> bool:
        text = record.getMessage()
        noise = "Task was destroyed but it is pending" in text or "Task exception was never retrieved" in text
        return not (noise and "zarr" in text)


if not any(isinstance(f, _PendingZarrReads) for f in logging.getLogger("asyncio").filters):
    logging.getLogger("asyncio").addFilter(_PendingZarrReads())


def _now() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")


# ------------------------------------------------------------------------------------------------ locks
LOCK_HEARTBEAT_S = 20.0
"""A held lock's heartbeat is rewritten this often."""
LOCK_STALE_S = 120.0
"""A lock held from another host whose heartbeat is older than this belongs to a dead run (on this host a dead
holder is recognised at once from its process id and start time)."""


def _process_start(pid: int) -> float | None:
    """The start time of a running process (None when it is gone or a zombie)."""
    try:
        import psutil

        proc = psutil.Process(pid)
        return None if proc.status() == psutil.STATUS_ZOMBIE else proc.create_time()
    except Exception:  # no such process, or psutil unavailable
        return None


def _holder_alive(info: dict) -> bool:
    """Whether the run that wrote lock `info` may still be running."""
    if info.get("host") == socket.gethostname():
        start = _process_start(int(info.get("pid", -1)))
        return start is not None and abs(start - float(info.get("process_start") or start)) < 1.0
    return time.time() - float(info.get("heartbeat", 0)) < LOCK_STALE_S


def describe_holder(info: dict) -> str:
    return (
        f"run pid {info.get('pid')} on host {info.get('host')}, started {info.get('started')}, last heartbeat "
        f"{time.time() - float(info.get('heartbeat', 0)):.0f} s ago ({info.get('command', '?')})"
    )


class _LockFiles:
    """Lock files at `<store location>.locks/<name>.json`: a local folder, or any fsspec URL."""

    def __init__(self, location: str):
        self.base = location.rstrip("/") + ".locks"
        self.local = not _is_url(self.base) or self.base.startswith("file://")
        if self.local:
            self.base = self.base.removeprefix("file://")
        else:
            import fsspec

            self.fs, self.root = fsspec.core.url_to_fs(self.base)

    def path(self, name: str) -> str:
        return f"{self.base}/{name}.json"

    def create(self, name: str, text: str) -> bool:
        """Write the file if it does not exist (atomically on a local file system); False if it exists."""
        if self.local:
            p = Path(self.path(name))
            p.parent.mkdir(parents=True, exist_ok=True)
            try:
                fd = os.open(p, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                return False
            with os.fdopen(fd, "w") as fh:
                fh.write(text)
            return True
        p = f"{self.root}/{name}.json"
        if self.fs.exists(p):
            return False
        self.fs.pipe_file(p, text.encode())
        return json.loads(self.fs.cat_file(p)).get("id") == json.loads(text)["id"]  # best effort on object stores

    def read(self, name: str) -> dict | None:
        try:
            text = Path(self.path(name)).read_text() if self.local else self.fs.cat_file(f"{self.root}/{name}.json")
            return json.loads(text)
        except (FileNotFoundError, json.JSONDecodeError, ValueError):
            return None  # gone, or being written: read again

    def write(self, name: str, text: str) -> None:
        if self.local:
            p = Path(self.path(name))
            tmp = p.with_suffix(f".{uuid.uuid4().hex}.tmp")
            tmp.write_text(text)
            os.replace(tmp, p)
        else:
            self.fs.pipe_file(f"{self.root}/{name}.json", text.encode())

    def remove(self, name: str) -> None:
        try:
            if self.local:
                os.unlink(self.path(name))
            else:
                self.fs.rm_file(f"{self.root}/{name}.json")
        except FileNotFoundError:
            pass

    def names(self) -> list[str]:
        if self.local:
            base = Path(self.base)
            return (
                sorted(str(p.relative_to(base).with_suffix("")) for p in base.rglob("*.json")) if base.is_dir() else []
            )
        if not self.fs.exists(self.root):
            return []
        return sorted(p[len(self.root) + 1 : -5] for p in self.fs.find(self.root) if p.endswith(".json"))


class InstanceLocks:
    """Locks on stage instances (`stage/key`) held by this run, with a heartbeat thread while held.

    `acquire` takes all or none: a lock held by a live run raises `LockError` naming the holder (or, with `wait_s`,
    waits that long for it); a lock whose holder died (SIGKILL, a lost machine) is cleared with a warning."""

    def __init__(self, location: str):
        self.files = _LockFiles(location)
        self.location = location
        self.held: dict[str, dict] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def _info(self) -> dict:
        now = time.time()
        return {
            "id": uuid.uuid4().hex,
            "host": socket.gethostname(),
            "pid": os.getpid(),
            "process_start": _process_start(os.getpid()),
            "started": _now(),
            "heartbeat": now,
            "command": " ".join(sys.argv)[:300],
        }

    def acquire(self, names: list[str], wait_s: float = 0.0) -> None:
        deadline = time.monotonic() + wait_s
        for name in sorted(set(names) - set(self.held)):
            while True:
                info = self._info()
                try:
                    created = self.files.create(name, json.dumps(info))
                except OSError as exc:
                    self.release()
                    raise _store_write_error(f"{self.files.path(name)}: taking the lock", exc) from exc
                if created:
                    self.held[name] = info
                    break
                other = self.files.read(name)
                if other is None:
                    time.sleep(0.01)
                    continue
                if not _holder_alive(other):
                    log.warning(
                        "%s: cleared the stale lock of a run that died (%s)",
                        self.files.path(name),
                        describe_holder(other),
                    )
                    if self.files.read(name) == other:
                        self.files.remove(name)
                    continue
                if time.monotonic() < deadline:
                    time.sleep(0.1)
                    continue
                self.release()
                raise LockError(
                    f"{self.location}/{name}: stage instance is being written by another {describe_holder(other)}; "
                    "wait for it to finish or use another --work (a dead run's lock is cleared automatically)"
                )
        if self.held and self._thread is None:
            self._thread = threading.Thread(target=self._beat, name="totalcapture-lock-heartbeat", daemon=True)
            self._thread.start()

    def _beat(self) -> None:
        while not self._stop.wait(LOCK_HEARTBEAT_S):
            for name, info in list(self.held.items()):
                info["heartbeat"] = time.time()
                with contextlib.suppress(OSError):
                    self.files.write(name, json.dumps(info))

    def release(self, names: list[str] | None = None) -> None:
        for name in list(self.held) if names is None else names:
            info = self.held.pop(name, None)
            if info is not None and (self.files.read(name) or {}).get("id") == info["id"]:
                with contextlib.suppress(OSError):
                    self.files.remove(name)
        if not self.held and self._thread is not None:
            self._stop.set()
            self._thread.join(timeout=5)
            self._thread, self._stop = None, threading.Event()

    def __enter__(self) -> InstanceLocks:
        return self

    def __exit__(self, *exc) -> None:
        self.release()


def lock_table(location: str) -> list[tuple[str, dict, bool]]:
    """Every lock file beside a store: (name, holder info, holder alive)."""
    files = _LockFiles(location)
    out = []
    for name in files.names():
        info = files.read(name)
        if info is not None:
            out.append((name, info, _holder_alive(info)))
    return out
