"""Bundled assets: declared in data_manifest.yaml with the right checksum, loadable without torch."""

import hashlib
from pathlib import Path

import yaml

from pipeline.model_io import load_model
from pipeline.runner import REPO_ROOT, load_data_manifest


def test_every_asset_is_declared_with_its_sha256():
    manifest = load_data_manifest()
    declared = {Path(a.path).name: a for a in manifest.assets.values()}
    on_disk = {p.name for p in (REPO_ROOT / "assets").glob("*.npz")}
    assert on_disk == set(declared), "assets/*.npz and data_manifest.yaml disagree"
    for name, decl in declared.items():
        digest = hashlib.sha256((REPO_ROOT / decl.path).read_bytes()).hexdigest()
        assert digest == decl.sha256, f"{name}: sha256 {digest} != declared {decl.sha256}"
        assert decl.source == "anny==0.6.2" and "Apache-2.0" in decl.license and "CC0" in decl.license
    generated = yaml.safe_load((REPO_ROOT / "assets" / "assets_manifest.yaml").read_text())["assets"]
    assert {Path(a["path"]).name: a["sha256"] for a in generated} == {n: d.sha256 for n, d in declared.items()}
    assert (REPO_ROOT / "assets" / "NOTICE").read_text().count("CC0") >= 1


def test_assets_load_without_torch():
    import subprocess
    import sys

    for p in sorted((REPO_ROOT / "assets").glob("anny_[bfgh]*.npz")):
        assert load_model(p).num_verts > 1000
    code = (
        "import sys; from pipeline.models import get_model; from tasks import lbs\n"
        "for n in ('frankenstein', 'body_only', 'groundtruth'):\n"
        "    m, _ = get_model(n); lbs.forward(m, m.default_params())\n"
        "assert 'torch' not in sys.modules and 'anny' not in sys.modules, 'runtime imported torch'\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=REPO_ROOT)
