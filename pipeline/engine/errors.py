"""Exception types of the pipeline. Messages always name the file (and frame / camera) and the problem."""


class InputError(ValueError):
    """Bad input on disk that concerns the whole sequence (checked at ingest, before any compute)."""


class FrameError(ValueError):
    """Bad input for one frame: the frame is recorded as failed and the run goes on."""


class FrameSkipped(Exception):
    """A frame has nothing to be computed from yet (e.g. a flow pass inside a gap whose neighbours are filled by a
    later pass): reported as skipped, nothing is stored, the next run tries again."""


class StoreError(RuntimeError):
    """The artifact store is unusable or inconsistent (unwritable, missing chunk, mismatched declaration)."""


class CorruptChunkError(StoreError):
    """A stored chunk of a finished frame cannot be decoded (checksum mismatch, truncated or garbled file)."""


class LockError(StoreError):
    """A stage instance is being written by another live run (the message names the holder)."""


class StoreFullError(StoreError):
    """The store's file system is full (or out of quota): nothing more can be written; finished frames are kept."""
