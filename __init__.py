"""totalcapture: markerless capture of body, hands and face from a calibrated multiview rig (Total Capture, CVPR 2018).

The distribution installs this folder as the package `totalcapture` (`pyproject.toml` maps it): `schemas/`, `tasks/`
and `pipeline/` become `totalcapture.schemas`, `totalcapture.tasks` and `totalcapture.pipeline`, and the catalog
`data_manifest.yaml` and `assets/` are package data, found through `importlib.resources` (`resource_path`).
"""

from __future__ import annotations

from importlib import metadata as _metadata
from importlib import resources as _resources
from pathlib import Path

try:
    __version__ = _metadata.version("totalcapture")
except _metadata.PackageNotFoundError:  # imported from a source tree that was never installed
    __version__ = "0+unknown"


def resource_path(*parts: str) -> Path:
    """Path of a file shipped with the package, e.g. `resource_path("assets", "anny_body.npz")`.

    Works for wheels and editable installs alike (both install the package as plain files on disk).
    """
    return Path(str(_resources.files(__name__).joinpath(*parts)))


ASSETS_DIR = "assets"
DATA_MANIFEST = "data_manifest.yaml"
