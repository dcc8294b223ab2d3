"""Exception types of the pipeline. Messages always name the file (and frame / camera) and the problem."""


class InputError(ValueError):
    """Bad input on disk that concerns the whole sequence (checked at ingest, before any compute)."""


class FrameError(ValueError):
    """Bad input for one frame: the frame is recorded as failed and the run goes on."""


class StoreError(RuntimeError):
    """The artifact store is unusable or inconsistent (unwritable, missing chunk, mismatched declaration)."""
