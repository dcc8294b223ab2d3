"""Bundled assets: declared in data_manifest.yaml with the right checksum, loadable without torch."""

import hashlib
from pathlib import Path

import numpy as np
import yaml
from totalcapture import resource_path
from totalcapture.pipeline.engine.runner import load_data_manifest
from totalcapture.pipeline.io.model_files import load_model

PACKAGE_ROOT = resource_path()


def test_every_asset_is_declared_with_its_sha256():
    manifest = load_data_manifest()
    declared = {Path(a.path).name: a for a in manifest.assets.values()}
    on_disk = {p.name for p in (PACKAGE_ROOT / "assets").glob("*.npz")}
    assert on_disk == set(declared), "assets/*.npz and data_manifest.yaml disagree"
    for name, decl in declared.items():
        digest = hashlib.sha256((PACKAGE_ROOT / decl.path).read_bytes()).hexdigest()
        assert digest == decl.sha256, f"{name}: sha256 {digest} != declared {decl.sha256}"
        if name == "adam.npz":  # built by the project from its simulated population (the command is the source)
            assert "totalcapture adam build" in decl.source and "CC0" in decl.license
        elif name == "detector_offsets.npz":  # learned by the project from the built-in detector on its renders
            assert "totalcapture.pipeline.build.detector_offsets" in decl.source and "CC0" in decl.license
        else:
            assert decl.source == "anny==0.6.2" and "Apache-2.0" in decl.license and "CC0" in decl.license
    generated = yaml.safe_load((PACKAGE_ROOT / "assets" / "assets_manifest.yaml").read_text())["assets"]
    anny = {n: d.sha256 for n, d in declared.items() if d.source == "anny==0.6.2"}
    assert {Path(a["path"]).name: a["sha256"] for a in generated} == anny
    assert (PACKAGE_ROOT / "assets" / "NOTICE").read_text().count("CC0") >= 1


def test_assets_load_without_torch():
    import subprocess
    import sys

    for p in sorted((PACKAGE_ROOT / "assets").glob("anny_[bfgh]*.npz")):
        assert load_model(p).num_verts > 1000
    code = (
        "import sys; from totalcapture.pipeline.io.models import get_model; from totalcapture.tasks.models import lbs\n"
        "for n in ('frankenstein', 'body_only', 'groundtruth', 'adam'):\n"
        "    m, _ = get_model(n); lbs.forward(m, m.default_params())\n"
        "assert 'torch' not in sys.modules and 'anny' not in sys.modules, 'runtime imported torch'\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=PACKAGE_ROOT)


def test_bundled_adam_is_the_table1_build():
    from totalcapture.pipeline.io.model_files import load_adam
    from totalcapture.pipeline.io.models import bundled_adam_path, get_model

    adam = load_adam(bundled_adam_path())
    m = adam.model
    # 82 learned targets: those that beat the hand-made keypoints on held-out subjects (adam.targets.cv_folds),
    # the jaw line left out (adam.targets.learn_contour)
    assert m.name == "adam" and m.num_identity == 40 and m.metadata["keypoints_learned"] == 82
    assert m.metadata["subjects_used"] == 70 and m.metadata["meshes"] == 350
    # detection targets for the built-in detector on BODY_25, learned on fits of the truth; the hands, the face and
    # the reported keypoints are the build's
    names = [str(n) for n in m.keypoint_names]
    assert m.metadata["detector_targets_source"].startswith("builtin:mediapipe") and adam.detector_regressor is not None
    assert m.metadata["detector_targets_anchor"].startswith("truth")
    differs = np.flatnonzero(np.abs(adam.detector_regressor - m.keypoint_regressor).sum(axis=1) > 0)
    assert {names[k] for k in differs} <= {n for n in names if n.startswith("body25.")} and len(differs) >= 20
    model, extras = get_model("adam")
    assert extras is None and model.num_verts == m.num_verts and model.blend is None
    # the skeleton sits in the body (a joint regressor that extrapolates put the head joint 0.96 m off once) and a
    # moderate pose stretches no edge (it stretched the neck then)
    from scipy.spatial import cKDTree
    from totalcapture.pipeline.build.model_show import random_pose
    from totalcapture.tasks.models import lbs

    assert cKDTree(m.verts_template).query(m.joints_template)[0].max() < 0.15
    rest = lbs.forward(m, m.default_params()).verts
    posed = lbs.forward(m, random_pose(m, seed=0)).verts
    e = np.concatenate([m.faces[:, [0, 1]], m.faces[:, [1, 2]], m.faces[:, [2, 0]]])
    ratio = np.linalg.norm(posed[e[:, 0]] - posed[e[:, 1]], axis=1) / np.linalg.norm(
        rest[e[:, 0]] - rest[e[:, 1]], axis=1
    ).clip(1e-6)
    assert np.percentile(ratio, 99.9) < 2.0, np.percentile(ratio, 99.9)
