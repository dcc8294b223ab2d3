"""A per-process cache of read-only arrays (least recently used dropped first), for inputs that several stages or
passes read again: decoded images, dense flows, visibility tests (`stages.temporal`), prepared point clouds
(`stages.sources`). Results never depend on it: a hit is the same bits as the computation it replaces."""

from __future__ import annotations

import collections
import os
import threading

import numpy as np


class ArrayCache:
    """Arrays by key, least recently used dropped first beyond `max_bytes`; read-only once in; thread-safe."""

    def __init__(self, max_bytes: int):
        self.max_bytes = max_bytes
        self._items: collections.OrderedDict = collections.OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()
        self.hits = self.misses = 0

    def get(self, key) -> np.ndarray | None:
        with self._lock:
            value = self._items.get(key)
            if value is None:
                self.misses += 1
                return None
            self._items.move_to_end(key)
            self.hits += 1
            return value

    def put(self, key, value: np.ndarray) -> None:
        value.setflags(write=False)  # shared by every reader of the process
        with self._lock:
            if key in self._items or value.nbytes > self.max_bytes:
                return
            self._items[key] = value
            self._bytes += value.nbytes
            while self._bytes > self.max_bytes:
                _, old = self._items.popitem(last=False)
                self._bytes -= old.nbytes

    def clear(self) -> None:
        with self._lock:
            self._items.clear()
            self._bytes = 0
            self.hits = self.misses = 0


def file_key(path) -> tuple:
    """A file's identity for a cache key: its path, size, modification and change times and inode (a rewritten
    file gets a new key)."""
    st = os.stat(path)
    return (str(path), st.st_size, st.st_mtime_ns, st.st_ctime_ns, st.st_ino)
