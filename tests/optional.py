"""The optional pieces some tests need, and why each may be missing: a test skips with the piece's reason (listed in
the suite's summary by `-ra`), never a bare "could not import"."""

from __future__ import annotations

import pytest

WHY = {
    "mediapipe": "the built-in detector's mediapipe is not installed (`make test` installs it: "
    "pip install --no-deps mediapipe==0.10.14, plus the [detect] extra)",
    "anny": "the [anny] extra (anny + torch 2.13.0 CPU) is opt-in: make test EXTRAS=test,detect,anny",
    "torch": "the [anny] extra (anny + torch 2.13.0 CPU) is opt-in: make test EXTRAS=test,detect,anny",
    "open3d": "open3d is a core dependency but did not import (it needs Debian's libusb-1.0-0)",
}


def need(module: str):
    """Import an optional third-party module or skip the calling test with the reason it is missing."""
    return pytest.importorskip(module, reason=WHY[module])
