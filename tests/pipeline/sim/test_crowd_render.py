"""The rendered crowd (issue 25, `pipeline.sim.crowd_render`): images of every person with ground truth, bystanders
seen by one or two cameras only, people who enter and leave."""

import json

import numpy as np
from totalcapture.pipeline.io import layout
from totalcapture.pipeline.io.panoptic import discover_sequence, read_image
from totalcapture.pipeline.sim.crowd_render import views_seeing, write_crowd_images


def test_a_rendered_crowd_with_a_bystander_and_a_late_person(tmp_path):
    seq = write_crowd_images(
        tmp_path / "seq",
        people=2,
        frames=4,
        views=6,
        width=480,
        height=270,
        seed=3,
        bystanders=1,
        rig="arc",
        enter=(0, 2),
        leave=(4, 4),
    )
    man = discover_sequence(seq)
    assert man.frames == (0, 1, 2, 3) and len(man.rig.fit_cameras) == 6 and not man.modalities.openpose
    img = read_image(seq, man.rig.fit_cameras[0], 0)
    assert img.shape == (270, 480, 3) and img.dtype == np.uint8
    gt = np.load(layout.gt_keypoints_file(seq))
    assert gt["present"].tolist() == [[True, False], [True, False], [True, True], [True, True]]
    assert np.isnan(gt["body25"][0, 1]).all() and np.isfinite(gt["body25"][2, 1]).all()
    by = np.load(seq / "gt" / "bystanders.npz")
    assert by["keypoints"].shape == (4, 1, 137, 3) and 1 <= by["views"].sum() <= 2
    cams = man.rig.arrays(man.rig.fit_cameras)
    seen = views_seeing(by["keypoints"][:, 0], cams)
    assert (seen[by["views"][0]] == 4).all() and (seen[~by["views"][0]] == 0).all()
    info = json.loads((layout.gt_simulation_file(seq)).read_text())
    assert info["bystanders"] == 1 and info["bystander_views"] == [int(by["views"].sum())]
    # the bystander is drawn where it stands, and nothing else changes (same people, paths and noise)
    without = write_crowd_images(
        tmp_path / "none",
        people=2,
        frames=4,
        views=6,
        width=480,
        height=270,
        seed=3,
        rig="arc",
        enter=(0, 2),
        leave=(4, 4),
    )
    from totalcapture.tasks.geometry.camera import project_points

    v = int(np.flatnonzero(by["views"][0])[0])
    cam = man.rig.fit_cameras[v]
    uv = project_points(by["keypoints"][0, 0], cams.K, cams.dist, cams.R, cams.t).uv[v]
    lo, hi = np.floor(np.nanmin(uv, 0)).astype(int) - 25, np.ceil(np.nanmax(uv, 0)).astype(int) + 25
    diff = np.abs(read_image(seq, cam, 0).astype(int) - read_image(without, cam, 0).astype(int)).max(axis=-1) > 40
    box = np.zeros_like(diff)
    box[max(lo[1], 0) : hi[1], max(lo[0], 0) : hi[0]] = True
    assert diff[box].mean() > 0.05 and not diff[~box].any()
