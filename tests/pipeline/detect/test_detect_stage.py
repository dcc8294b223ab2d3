"""The built-in detector as a graph stage (`detect`): runs on a sequence with images or videos and no OpenPose
files, feeds `ingest`, tracks per camera within its blocks (the same detections as `totalcapture detect` with the
same chunks), and is left out where OpenPose files exist."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from optional import need
from totalcapture.pipeline.engine import graph as G
from totalcapture.pipeline.engine.errors import InputError
from totalcapture.pipeline.engine.runner import load_sequences, run_pipeline
from totalcapture.pipeline.engine.store import DONE
from totalcapture.pipeline.stages import STAGES
from totalcapture.schemas.config import DetectConfig, EngineConfig, PipelineConfig
from totalcapture.schemas.simulation import SimulationConfig

SIM = SimulationConfig(views=4, eval_views=0, frames=5, width=640, height=360, clothing=False)
VIDEO_CAMERA = "00_01"


@pytest.fixture(scope="module")
def simulated(tmp_path_factory) -> Path:
    from totalcapture.pipeline.sim.simulate import simulate

    out = tmp_path_factory.mktemp("detect") / "sim"
    return simulate(out, SIM, scheduler="synchronous", progress=False)


@pytest.fixture(scope="module")
def undetected(simulated, tmp_path_factory) -> Path:
    """The simulated sequence without its OpenPose files; one camera as a video instead of images."""
    need("mediapipe")
    import cv2
    from totalcapture.pipeline.io.video import write_video

    seq = tmp_path_factory.mktemp("undetected") / "seq"
    shutil.copytree(simulated, seq, ignore=shutil.ignore_patterns("openpose", "ptclouds"))
    images = sorted((seq / "hdImgs" / VIDEO_CAMERA).iterdir())
    write_video(seq / "videos" / f"{VIDEO_CAMERA}.mp4", [cv2.imread(str(p))[:, :, ::-1] for p in images])
    shutil.rmtree(seq / "hdImgs" / VIDEO_CAMERA)
    return seq


def _plan(seq, config: PipelineConfig, until="ingest"):
    return G.plan(STAGES, config, load_sequences(str(seq), ""), until=until)


def test_detect_is_left_out_where_openpose_files_exist(simulated):
    need("mediapipe")  # mode "always" plans the detector, which checks that it is installed
    plan = _plan(simulated, PipelineConfig())
    name = next(iter(plan.contexts))
    assert ("detect", name) in plan.absent and "detect" not in plan.stage_names
    assert "detect" not in plan.lookup("ingest", name).upstream
    plan = _plan(simulated, PipelineConfig(detect=DetectConfig(mode="always")))
    assert "detect" in plan.lookup("ingest", name).upstream


def test_detect_block_is_its_own_setting(undetected):
    need("mediapipe")
    plan = _plan(undetected, PipelineConfig(detect=DetectConfig(track_frames=2), engine=EngineConfig(min_blocks=8)))
    assert plan.instances_of("detect")[0].block == 2  # not shrunk by min_blocks, not the engine's choice
    with pytest.raises(G.WiringError, match=r"block of \['detect'\] is a setting of the stage's own config"):
        _plan(undetected, PipelineConfig(engine=EngineConfig(block_frames={"detect": 4})))


def test_missing_extra_is_named_when_planning(undetected, monkeypatch):
    from totalcapture.pipeline.detect import holistic as H

    def missing():
        raise H.DetectorMissingError(f"the built-in detector needs the [detect] extra: {H.INSTALL_HINT}")

    monkeypatch.setattr(H, "require_mediapipe", missing)
    with pytest.raises(InputError, match=r"no OpenPose detections, and .*pip install 'totalcapture\[detect\]'"):
        _plan(undetected, PipelineConfig())


def test_the_graph_detects_and_ingest_reads_it(undetected, tmp_path):
    """detect -> ingest -> triangulate on images and one video; the stage's detections equal `totalcapture
    detect`'s with the same tracking chunks (JSON keeps 2 decimals), one entry per person with its track id."""
    need("mediapipe")
    from totalcapture.pipeline.detect.holistic import detect_sequence
    from totalcapture.pipeline.io.panoptic import discover_sequence, read_frame_people
    from totalcapture.pipeline.stages.sources import most_confident

    config = PipelineConfig(detect=DetectConfig(track_frames=3))
    result = run_pipeline(
        str(undetected), str(tmp_path / "work"), config, "synchronous", until="triangulate", progress=False
    )
    name = next(iter(result.plan.contexts))
    det, ing, tri = (result.instances[(s, name)] for s in ("detect", "ingest", "triangulate"))
    assert det.block == 3 and (det.status() == DONE).all() and (ing.status() == DONE).all()
    kp, count, ids = det.read_all("keypoints2d"), det.read_all("people_count"), det.read_all("person_id")
    assert kp.shape[2] == config.detect.max_people  # every view's people, padded
    np.testing.assert_array_equal(count, (ids >= 0).sum(axis=-1))
    np.testing.assert_array_equal(ing.read_all("detections2d")[:, 0], np.stack([most_confident(k) for k in kp]))
    np.testing.assert_array_equal(ing.read_all("people_count"), count)
    assert (count == 1).mean() >= 0.75, count  # the one person in most images, the video camera included
    video_view = discover_sequence(str(undetected)).rig.fit_cameras.index(VIDEO_CAMERA)
    assert (count[:, video_view] == 1).all()
    one = ids[count == 1][:, 0]
    assert (one >= 0).all()
    body = tri.read_all("keypoints3d")[:, 0, :25]
    assert np.isfinite(body[:, [1, 2, 5, 8]]).all()  # neck, shoulders, mid-hip triangulated in every frame

    cli_seq = tmp_path / "cli_seq"
    shutil.copytree(undetected, cli_seq)
    man = discover_sequence(str(cli_seq))
    detect_sequence(man, chunk_frames=3, progress=False)
    man = discover_sequence(str(cli_seq))
    for i, f in enumerate(man.frames):
        written, people = read_frame_people(man, f, man.rig.fit_cameras)
        np.testing.assert_array_equal(people, count[i])
        n = written.shape[1]
        np.testing.assert_allclose(written, kp[i, :, :n], atol=0.01, equal_nan=True)
    entry = json.loads(next((cli_seq / "openpose").rglob("*.json")).read_text())["people"][0]
    assert entry["person_id"][0] >= 0


def test_one_person_per_image_is_holistic_on_the_whole_image(undetected, tmp_path):
    """detect.max_people 1: MediaPipe Holistic, as before the multi-person detector (one entry per view)."""
    need("mediapipe")
    from totalcapture.pipeline.detect.holistic import DetectorSettings, detect_sequence
    from totalcapture.pipeline.io.panoptic import discover_sequence, read_frame_detections

    config = PipelineConfig(detect=DetectConfig(track_frames=5, max_people=1))
    result = run_pipeline(
        str(undetected), str(tmp_path / "work"), config, "synchronous", until="ingest", progress=False
    )
    name = next(iter(result.plan.contexts))
    det = result.instances[("detect", name)]
    kp, count = det.read_all("keypoints2d"), det.read_all("people_count")
    assert kp.shape[2] == 1 and set(np.unique(count)) <= {-1, 0, 1} and (count == 1).mean() >= 0.75
    cli_seq = tmp_path / "cli_seq"
    shutil.copytree(undetected, cli_seq)
    detect_sequence(
        discover_sequence(str(cli_seq)), settings=DetectorSettings(max_people=1), chunk_frames=5, progress=False
    )
    man = discover_sequence(str(cli_seq))
    for i, f in enumerate(man.frames):
        written, _ = read_frame_detections(man, f, man.rig.fit_cameras)
        np.testing.assert_allclose(written, kp[i, :, 0], atol=0.01, equal_nan=True)
