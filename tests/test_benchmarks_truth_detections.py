"""benchmarks/bench_truth_detections.py: the per-subject anatomical offset no image shows, measured by rebuilding
the subject without it (known scale: 6 mm per axis on the body, so about 9.6 mm mean distance)."""

import numpy as np
from benchmark_modules import BENCHMARKS, load_benchmark


def test_the_invisible_offset_is_the_simulators_per_subject_variation(monkeypatch):
    import totalcapture.tasks.sim.keypoints as sim_keypoints
    from totalcapture.pipeline.report.benchmark_suite import _simulation

    monkeypatch.syspath_prepend(str(BENCHMARKS))  # its `_prologue`, which sets one BLAS thread...
    for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
        monkeypatch.setenv(name, "1")  # ...undone after the test
    bench = load_benchmark("bench_truth_detections")
    before = sim_keypoints.SUBJECT_SIGMA_M.copy()
    offsets = bench.invisible_offsets(_simulation("realistic", 101, {"frames": 2}))
    np.testing.assert_array_equal(sim_keypoints.SUBJECT_SIGMA_M, before)  # put back
    # 25 body keypoints, each |N(0, (6 mm)^2 I3)|: mean 9.6 mm, the mean of 25 within a few mm of it
    assert 5.0 < offsets["body"] < 15.0, offsets
    assert 1.0 < offsets["hands"] < 4.0 and 0.5 < offsets["face"] < 3.0, offsets
