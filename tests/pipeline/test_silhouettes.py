"""The silhouettes stage through the graph on a short simulated sequence whose point clouds are removed: masks by
background subtraction against the empty studio, used by fit_icp (and identity), and left out where clouds exist."""

import numpy as np
import pytest
from totalcapture.pipeline.engine.runner import ArtifactStore, latest_instance, run_pipeline, store_location
from totalcapture.pipeline.engine.store import DONE
from totalcapture.pipeline.report.silhouettes import evaluate_silhouettes
from totalcapture.pipeline.sim.simulate import simulate
from totalcapture.pipeline.stages.silhouettes import SOURCE_BACKGROUND
from totalcapture.schemas.config import PipelineConfig
from totalcapture.schemas.simulation import preset_config

SIM = preset_config(
    "realistic",
    frames=2,
    views=6,
    eval_views=2,
    width=480,
    height=270,
    seed=21,
    background_fit_views=True,
    background_frames=4,
)


@pytest.fixture(scope="module")
def sequences(tmp_path_factory):
    seq = simulate(tmp_path_factory.mktemp("sil") / "seq", SIM, scheduler="synchronous", progress=False)
    bare = tmp_path_factory.mktemp("sil_bare") / "seq"
    bare.mkdir()
    for entry in seq.iterdir():
        if entry.name != "ptclouds":
            (bare / entry.name).symlink_to(entry)
    return seq, bare, tmp_path_factory.mktemp("sil_work")


def _instance(work, stage):
    return latest_instance(ArtifactStore(store_location(str(work)), create=False), stage, None, None)


def test_silhouettes_replace_the_missing_clouds(sequences):
    seq, bare, tmp = sequences
    runs = {}
    for name, mode in (("keypoints", "off"), ("silhouettes", "auto")):
        work = tmp / name
        config = PipelineConfig.model_validate({"silhouettes": {"mode": mode}})
        result = run_pipeline(bare, str(work), config, "synchronous", 1, None, "fit_icp_2", progress=False)
        assert result.ok, [r.error for r in result.summary.failed]
        runs[name] = work
    inst = _instance(runs["silhouettes"], "silhouettes")
    assert (inst.status() == DONE).all()
    masks, source = inst.read_all("masks"), inst.read_all("source")
    assert masks.shape == (2, 6, 135, 240) and (source == SOURCE_BACKGROUND).all()
    area = (masks == 1).mean(axis=(2, 3))
    assert (area > 0.01).all() and (area < 0.5).all()
    fit = _instance(runs["silhouettes"], "fit_icp_2")
    assert (fit.read_all("icp_matches") == 0).all()  # no cloud
    assert (fit.read_all("costs")[:, 0, 1] > 0).all()  # the surface cost: the silhouette term
    ious = {n: evaluate_silhouettes(seq, str(w), "fit_icp_2")["fit_vs_true_iou"] for n, w in runs.items()}
    assert ious["silhouettes"] > ious["keypoints"] + 0.01, ious


def test_sequences_with_clouds_have_no_silhouettes_stage(sequences):
    seq, _, tmp = sequences
    work = tmp / "clouds"
    result = run_pipeline(seq, str(work), PipelineConfig(), "synchronous", 1, None, "fit_icp_1", progress=False)
    assert result.ok
    with pytest.raises(Exception):  # noqa: B017 (whatever the store says about a stage that never ran)
        _instance(work, "silhouettes")
    assert (_instance(work, "fit_icp_1").read_all("icp_matches") > 0).all()
    assert np.isfinite(_instance(work, "fit_icp_1").read_all("params")).all()
