"""Why small per-frame arrays are one chunk per block, not a shard of per-frame inner chunks (issue 16).

Run: `.venv/bin/python benchmarks/bench_store_layout.py`. Writes and reads 10 blocks of 64 frames of a (frame, 1,
8, 137, 3) float32 array (ingest's detections: 13 KB per frame) in four layouts, and 10 blocks of a per-frame
int16 scalar as a shard; prints milliseconds per block. zarr encodes every inner chunk of a shard on its own, so
the cost grows with the number of frames per block, not with their bytes.
"""

from __future__ import annotations

import tempfile
import time

import numpy as np
import zarr
from zarr.codecs import ZstdCodec


def _bench(root, name: str, shape: tuple, block_value: np.ndarray, **layout) -> tuple[float, float]:
    arr = root.create_array(name, shape=shape, dtype=block_value.dtype, **layout)
    n = len(block_value)
    t = time.perf_counter()
    for b in range(10):
        arr[b * n : (b + 1) * n] = block_value
    write = (time.perf_counter() - t) / 10
    t = time.perf_counter()
    for b in range(10):
        np.asarray(arr[b * n : (b + 1) * n])
    return 1000 * write, 1000 * (time.perf_counter() - t) / 10


def main() -> int:
    root = zarr.open_group(tempfile.mkdtemp(prefix="bench_store_layout_"), mode="w")
    frame = (1, 8, 137, 3)
    block = np.random.default_rng(0).random((64, *frame)).astype(np.float32)
    shape = (640, *frame)
    zstd = ZstdCodec(level=3)
    rows = {
        "shard of 64, inner chunk 1 frame, zstd": dict(chunks=(1, *frame), shards=(64, *frame), compressors=zstd),
        "shard of 64, inner chunk 1 frame, none": dict(chunks=(1, *frame), shards=(64, *frame), compressors=None),
        "one chunk of 64 frames, zstd": dict(chunks=(64, *frame), compressors=zstd),
        "one chunk per frame (64 files), zstd": dict(chunks=(1, *frame), compressors=zstd),
    }
    print(f"zarr {zarr.__version__}: ms per 64-frame block of a 13 KB/frame float32 array")
    for i, (label, layout) in enumerate(rows.items()):
        w, r = _bench(root, f"a{i}", shape, block, **layout)
        print(f"  {label:42s} write {w:7.2f}  read {r:7.2f}")
    small = np.arange(64, dtype=np.int16)
    w, r = _bench(root, "scalar", (640,), small, chunks=(1,), shards=(64,), compressors=zstd)
    print(f"  {'int16 scalar, shard of 64 inner chunks':42s} write {w:7.2f}  read {r:7.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
