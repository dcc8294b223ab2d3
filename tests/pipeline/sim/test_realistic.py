"""The realism options of the simulator: preset, calibration error, population, clouds, empty-studio frames."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from totalcapture.pipeline.io import layout
from totalcapture.pipeline.io.meshes import read_point_cloud
from totalcapture.pipeline.io.panoptic import discover_sequence, read_calibration
from totalcapture.pipeline.sim.simulate import GROUNDTRUTH_MODEL, make_rig, simulate
from totalcapture.schemas.simulation import REALISTIC, SimulationConfig, preset_config

pytestmark = pytest.mark.skipif(not GROUNDTRUTH_MODEL.exists(), reason="assets/anny_groundtruth.npz missing")
SMALL = {"frames": 2, "views": 4, "eval_views": 2, "width": 320, "height": 180, "point_min_views": 2, "seed": 5}


def test_legacy_preset_is_the_default_and_realistic_turns_everything_on():
    assert preset_config("legacy") == SimulationConfig()  # the demo's cached sample keeps its bytes
    real = preset_config("realistic", frames=3)
    assert all(getattr(real, k) == v for k, v in REALISTIC.items()) and real.frames == 3
    with pytest.raises(ValueError, match="preset 'nope'"):
        preset_config("nope")


@pytest.fixture(scope="module")
def realistic(tmp_path_factory) -> Path:
    cfg = preset_config("realistic", **SMALL)
    return simulate(tmp_path_factory.mktemp("real") / "seq", cfg, scheduler="synchronous", progress=False)


def test_realistic_sample(realistic):
    cfg = SimulationConfig.model_validate(json.loads((layout.gt_simulation_file(realistic)).read_text())["config"])
    man = discover_sequence(realistic)
    # the written calibration differs from the rendering cameras by a small amount
    true = {c.name: c for c in make_rig(cfg)[0]}
    for cam in read_calibration(man.calibration_file, man.unit_scale):
        t = true[cam.name]
        dc = np.linalg.norm(-cam.R_array.T @ cam.t_array + t.R_array.T @ t.t_array)
        assert 0 < dc < 0.02
        assert 0 < abs(cam.K_array[0, 0] / t.K_array[0, 0] - 1) < 0.02
    # empty-studio frames of the held-out cameras only
    for cam in man.rig.eval_cameras:
        assert all(layout.empty_studio_file(realistic, cam, k, "jpg").exists() for k in range(cfg.background_frames))
    assert not (realistic / "background" / man.rig.fit_cameras[0]).exists()
    # regions, heights
    reg = np.load(layout.gt_regions_file(realistic))
    assert set(np.unique(reg["surface_region"])) == {0, 1, 2}
    assert 1.45 < float(reg["height_m"]) < 2.05
    # clouds: floor points (y = 0, normals up: -y) and estimated normals of unit length
    pts, nrm = read_point_cloud(realistic / "ptclouds" / "ptcloud_00000000.ply")
    floor = np.abs(pts[:, 1] * man.unit_scale) < 0.01
    assert floor.sum() > 1000
    assert np.median(nrm[floor, 1]) < -0.9
    np.testing.assert_allclose(np.linalg.norm(nrm, axis=1), 1.0, atol=1e-3)


def test_wide_population_spans_the_heights():
    from totalcapture.pipeline.sim.simulate import load_groundtruth_model
    from totalcapture.tasks.sim.subject import build_subject

    model = load_groundtruth_model()
    heights = [build_subject(model, preset_config("realistic", frames=1, seed=s)).height_m for s in range(4)]
    assert all(1.48 < h < 2.02 for h in heights)
    assert max(heights) - min(heights) > 0.1
    legacy = build_subject(model, SimulationConfig(frames=1, seed=0)).height_m
    assert 1.6 < legacy < 1.95
