"""benchmarks/bench_face_views.py: a face found exactly in the views within 30 degrees of its front, and nowhere
else, gives a found fraction of 1 and a 0 px error in the bins up to 30 degrees and 0 beyond."""

import numpy as np
from benchmark_modules import BENCHMARKS, load_benchmark


def test_face_views_bins_the_views_by_the_faces_front(monkeypatch):
    from totalcapture.schemas.keypoints import TOTAL_137
    from totalcapture.tasks.capture.triangulation import face_view_angles
    from totalcapture.tasks.geometry.camera import project_points
    from totalcapture.tasks.sim.render import dome_cameras

    monkeypatch.syspath_prepend(str(BENCHMARKS))
    for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
        monkeypatch.setenv(name, "1")
    bench = load_benchmark("bench_face_views")
    cams, _ = dome_cameras(24, 0, 960, 540, np.random.default_rng(3))
    names = list(TOTAL_137.names)
    rng = np.random.default_rng(0)
    head = np.array([0.0, -1.6, 0.0])
    truth = np.repeat((head + rng.normal(scale=0.04, size=(137, 3)))[None], 2, axis=0)  # (2 frames, 137, 3)
    truth[:, names.index("body25.Nose")] = head + [0.0, 0.0, 0.1]  # facing +z
    truth[:, names.index("body25.LEar")] = head + [0.08, 0.0, 0.0]
    truth[:, names.index("body25.REar")] = head - [0.08, 0.0, 0.0]
    angles = face_view_angles(truth, names, cams.centres_world)  # (2, 24)
    uv = project_points(truth, cams.K, cams.dist, cams.R, cams.t).uv.transpose(1, 0, 2, 3)  # (2, 24, 137, 2)
    det = np.concatenate([uv, np.ones(uv.shape[:-1] + (1,))], axis=-1)
    assert 2 <= (angles[0] <= 30.0).sum() < 24  # the rig has views on both sides of the bin edge
    det[angles > 30.0] = np.nan
    rows = bench.view_rows(det, truth, cams)
    assert rows.shape == (48, 4)
    np.testing.assert_array_equal(rows[:, 1], (angles <= 30.0).ravel())
    np.testing.assert_allclose(rows[rows[:, 1] == 1, 2], 0.0, atol=1e-6)
    for b in bench.table(rows):
        assert b["found"] == (1.0 if b["angle_deg"][1] <= 30.0 else 0.0), b
    assert sum(b["camera_frames"] for b in bench.table(rows)) == 48
    assert rows[:, 3].tolist() == [float((angles[0] <= 30).sum() >= 2)] * 48
