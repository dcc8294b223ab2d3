"""Capture in time end to end on a short simulated sequence with a frame whose detections are all missing: the
sequence identity, the three flow passes, and the gap filled from the propagated neighbours."""

import numpy as np
import pytest
from totalcapture.pipeline.engine.errors import InputError
from totalcapture.pipeline.engine.runner import run_pipeline
from totalcapture.pipeline.engine.store import DONE, FAILED, ArtifactStore
from totalcapture.pipeline.report.evaluate import evaluate
from totalcapture.pipeline.sim.simulate import simulate
from totalcapture.schemas.config import PipelineConfig
from totalcapture.schemas.simulation import SimulationConfig
from totalcapture.tasks.capture.metrics import BODY_LIMBS, bone_index, bone_length_cv

SIM = SimulationConfig(frames=6, views=10, eval_views=0, width=640, height=360, seed=11, drop_frames=(3, 1))


FRANKENSTEIN = PipelineConfig().with_model("frankenstein")
"""The gap sequence's mechanism tests (filled frames, the identity held, the flow stop) fit the Frankenstein, whose
keypoints sit at its joints (the default Adam regresses them from a surface that deforms with the pose); the
suite (`docs/accuracy.md`) measures both models."""


@pytest.fixture(scope="module")
def gap_run(tmp_path_factory):
    seq = simulate(tmp_path_factory.mktemp("gap") / "seq", SIM, scheduler="threads", workers=2, progress=False)
    work = tmp_path_factory.mktemp("gap_work") / "work"
    result = run_pipeline(seq, str(work), FRANKENSTEIN, scheduler="threads", workers=2, progress=False)
    return seq, work, result


def _inst(work, stage):
    (inst,) = ArtifactStore(str(work) + "/store.zarr", create=False).instances(stage)
    return inst


def test_missing_detections_are_filled_and_reported(gap_run):
    seq, work, result = gap_run
    failed = {(r.stage, r.frame) for r in result.summary.records if r.status == FAILED}
    assert ("fit_torso", 3) in failed and all(f == 3 for _, f in failed)
    for stage in ("flow_1", "flow_2", "flow_3"):
        assert (_inst(work, stage).status() == DONE).all(), stage
        assert _inst(work, stage).read_all("filled")[:, 0].tolist() == [0, 0, 0, 1, 0, 0]
    assert result.metrics["flow_3"]["filled_frames"] == "3"
    ev = evaluate(str(work), seq / "gt")
    per_frame = np.asarray(ev["flow_3"]["per_frame"]["body_mm"])
    assert per_frame[3] <= 2 * per_frame.mean(), per_frame  # the filled frame is as good as the others, nearly
    # the propagated vertices of the filled frame come from both neighbours, through several views each
    sup = _inst(work, "flow_1").read_all("support")[3, 0]  # (candidate, flow_vertex)
    assert (sup[0] >= 2).mean() > 0.4 and (sup[1] >= 2).mean() > 0.4


def test_sequence_identity_is_held_by_the_later_stages(gap_run):
    """fit_icp and the flow passes keep the identity's columns; their limb lengths vary far less than the per-frame
    fit_keypoints'."""
    _, work, _ = gap_run
    ident = _inst(work, "identity")
    assert ident.read_reduction("fixed").tolist() == [1]
    key_frames = ident.read_reduction("key_frames")[0]
    assert 3 not in key_frames and (key_frames >= 0).sum() >= 4
    from totalcapture.pipeline.stages.fit import fit_model
    from totalcapture.tasks.capture.identity import identity_columns

    cols = identity_columns(fit_model("frankenstein", 1, None))
    ref = ident.read_reduction("params")[0, cols]
    for stage in ("fit_icp_1", "fit_icp_2", "flow_3"):
        inst = _inst(work, stage)
        done = inst.status() == DONE
        np.testing.assert_array_equal(inst.read_all("params")[done][:, 0][:, cols], np.tile(ref, (done.sum(), 1)))
    limbs = bone_index(list(BODY_LIMBS.values()))
    kp_fit = _inst(work, "fit_keypoints")
    done = kp_fit.status() == DONE
    per_frame_cv = bone_length_cv(kp_fit.read_all("keypoints")[done][:, 0], limbs)
    flow_cv = bone_length_cv(_inst(work, "flow_3").read_all("keypoints")[:, 0], limbs)
    assert np.nanmax(flow_cv) < 0.005 and np.nanmean(flow_cv) < 0.5 * np.nanmean(per_frame_cv)


def test_per_frame_identity_mode_lets_icp_fit_identity(gap_run):
    """`identity: {mode: per_frame}` (today's behaviour, for comparison) is a new fit_icp instance whose identity
    columns differ from frame to frame; the upstream fits are reused."""
    seq, work, _ = gap_run
    before = {i.key for i in ArtifactStore(str(work) + "/store.zarr", create=False).instances("fit_icp_1")}
    cfg = FRANKENSTEIN.model_copy(update={"identity": FRANKENSTEIN.identity.model_copy(update={"mode": "per_frame"})})
    r = run_pipeline(seq, str(work), cfg, scheduler="synchronous", until="fit_icp_1", frames="0:2", progress=False)
    assert r.summary.cached["fit_keypoints"] == 5  # frame 3 has no fit_keypoints (its torso fit failed)
    (new,) = [
        i for i in ArtifactStore(str(work) + "/store.zarr", create=False).instances("fit_icp_1") if i.key not in before
    ]
    from totalcapture.pipeline.stages.fit import fit_model
    from totalcapture.tasks.capture.identity import identity_columns

    cols = identity_columns(fit_model("frankenstein", 1, None))
    params = new.read_all("params")[:2, 0]
    assert not np.allclose(params[0, cols], params[1, cols])


def test_a_one_frame_sequence_is_refused_by_the_flow_passes(tmp_path):
    from totalcapture.pipeline.sim.stick_sample import write_sample

    seq = write_sample(tmp_path / "one", n_frames=1, n_views=4, width=320, height=180)
    with pytest.raises(InputError, match="flow passes need at least 2 frames.*--until fit_icp_2"):
        run_pipeline(seq, str(tmp_path / "w"), scheduler="synchronous", progress=False)
    r = run_pipeline(seq, str(tmp_path / "w"), scheduler="synchronous", until="fit_icp_2", progress=False)
    assert r.summary.count("fit_icp_2", DONE) == 1


def test_flow_images_missing_views_are_skipped_and_wrong_sizes_named(tmp_path, caplog):
    import logging

    import cv2
    from totalcapture.pipeline.engine.errors import FrameError
    from totalcapture.pipeline.io.panoptic import discover_sequence
    from totalcapture.pipeline.sim.stick_sample import write_sample
    from totalcapture.pipeline.stages.temporal import _neighbours, read_grey_images

    caplog.set_level(logging.INFO)
    seq = write_sample(tmp_path / "seq", n_frames=3, n_views=3, width=320, height=180)
    manifest = discover_sequence(seq)
    cams = manifest.rig.arrays(manifest.rig.fit_cameras)
    names = manifest.rig.fit_cameras
    for name in names[:2]:
        (seq / "hdImgs" / name).mkdir(parents=True)
        cv2.imwrite(str(seq / "hdImgs" / name / f"{name}_00000001.jpg"), np.zeros((180, 320, 3), np.uint8))
    (seq / "hdImgs" / names[1] / f"{names[1]}_00000002.jpg").write_bytes(b"not a jpeg")
    from totalcapture.pipeline.stages import temporal

    temporal.clear_caches()
    lazy = temporal.FrameImages(manifest, 1, cams)
    assert lazy.keys[2] is None and lazy.keys[0] is not None and temporal._IMAGES.misses == 0  # nothing decoded yet
    assert "no image; view skipped" in caplog.text  # a view without a source is said at once, decoded or not
    assert lazy.image(1).shape == (180, 320) and temporal._IMAGES.misses == 1
    got = read_grey_images(manifest, 1, cams)
    assert [g is None for g in got] == [False, False, True] and got[0].shape == (180, 320)
    assert "no image; view skipped" in caplog.text
    assert read_grey_images(manifest, 2, cams)[1] is None and "cannot decode" in caplog.text
    cv2.imwrite(str(seq / "hdImgs" / names[0] / f"{names[0]}_00000000.jpg"), np.zeros((188, 320, 3), np.uint8))
    assert read_grey_images(manifest, 0, cams)[0].shape == (180, 320)  # encoder padding: cropped to the calibration
    cv2.imwrite(str(seq / "hdImgs" / names[0] / f"{names[0]}_00000000.jpg"), np.full((172, 320, 3), 90, np.uint8))
    padded = read_grey_images(manifest, 0, cams)[0]  # a decoder that drops the padding: padded back, edge rows
    assert padded.shape == (180, 320) and (padded[172:] == padded[171]).all()
    cv2.imwrite(str(seq / "hdImgs" / names[0] / f"{names[0]}_00000000.jpg"), np.zeros((200, 320, 3), np.uint8))
    with pytest.raises(
        FrameError, match=f"{names[0]}_00000000.jpg: image is 320x200 but camera {names[0]} is calibrated for 320x180"
    ):
        read_grey_images(manifest, 0, cams)
    # frames 0, 1, 2, 5, 6: frame 2's next neighbour (5) is beyond max_frame_gap 1 and is not used, never silently
    gappy = manifest.model_copy(update={"frames": (0, 1, 2, 5, 6)})
    assert _neighbours(gappy, 2, 1) == (True, False) and _neighbours(gappy, 5, 1) == (False, True)
    assert _neighbours(gappy, 5, 3) == (True, True)
    assert "neighbour 5 is beyond max_frame_gap 1" in caplog.text


def test_an_encoder_padded_video_is_read_at_the_calibrated_size_by_every_reader(tmp_path, caplog):
    """A video written 8 rows taller than its calibration (an encoder padding 1080 to 1088), and one 8 rows shorter
    (a decoder showing 1080 of a 1088 calibration): the same crop / pad and one warning per camera, and the same
    pixels where both exist."""
    import logging

    from totalcapture.pipeline.io.video import VideoReader, match_calibration_size, write_video

    caplog.set_level(logging.WARNING)
    rng = np.random.default_rng(2)
    frames = [rng.integers(0, 255, (72, 96, 3), dtype=np.uint8) for _ in range(3)]
    path = write_video(tmp_path / "padded.mp4", frames)
    with VideoReader(path) as video:
        decoded = [video.read(i) for i in range(3)]
    assert decoded[0].shape == (72, 96, 3)
    cropped = [match_calibration_size(d, (96, 64), "cam01", str(path)) for d in decoded]
    padded = [match_calibration_size(d[:64], (96, 72), "cam02", str(path)) for d in decoded]
    assert cropped[0].shape == (64, 96, 3) and padded[0].shape == (72, 96, 3)
    np.testing.assert_array_equal(cropped[1], decoded[1][:64])
    np.testing.assert_array_equal(padded[2][:64], decoded[2][:64])
    assert (padded[2][64:] == padded[2][63]).all()
    assert caplog.text.count("camera cam01: images are 96x72, the calibration 96x64") == 1
    assert caplog.text.count("camera cam02: images are 96x64, the calibration 96x72") == 1
    with pytest.raises(Exception, match="image is 96x72 but camera cam03 is calibrated for 96x40"):
        match_calibration_size(decoded[0], (96, 40), "cam03", str(path))


def test_flow_images_are_decoded_once_per_process_and_again_when_rewritten(tmp_path):
    """The image cache of the flow passes: a second read of a frame gives the same (read-only) arrays without
    decoding, pixel for pixel what a fresh decode gives; a rewritten file is decoded again."""
    import cv2
    from totalcapture.pipeline.io.panoptic import discover_sequence
    from totalcapture.pipeline.sim.stick_sample import write_sample
    from totalcapture.pipeline.stages import temporal

    seq = write_sample(tmp_path / "seq", n_frames=3, n_views=3, width=160, height=90)
    manifest = discover_sequence(seq)
    cams = manifest.rig.arrays(manifest.rig.fit_cameras)
    rng = np.random.default_rng(0)
    for name in manifest.rig.fit_cameras:
        (seq / "hdImgs" / name).mkdir(parents=True)
        for f in range(3):
            cv2.imwrite(
                str(seq / "hdImgs" / name / f"{name}_{f:08d}.png"), rng.integers(0, 255, (90, 160, 3), np.uint8)
            )
    temporal.clear_caches()
    first = temporal.read_grey_images(manifest, 1, cams)
    assert (temporal._IMAGES.hits, temporal._IMAGES.misses) == (0, 3)
    again = temporal.read_grey_images(manifest, 1, cams)
    assert temporal._IMAGES.hits == 3 and all(a is b for a, b in zip(first, again))
    name = manifest.rig.fit_cameras[0]
    path = seq / "hdImgs" / name / f"{name}_00000001.png"
    np.testing.assert_array_equal(first[0], cv2.imread(str(path), cv2.IMREAD_GRAYSCALE))
    assert not first[0].flags.writeable
    cv2.imwrite(str(path), np.zeros((90, 160, 3), np.uint8))  # a new file (other size, other inode)
    assert (temporal.read_grey_images(manifest, 1, cams)[0] == 0).all()
    small = temporal._ArrayCache(3 * 160 * 90)  # the budget: the least recently used go first
    for i in range(4):
        small.put(i, np.zeros((90, 160), np.uint8))
    assert small.get(0) is None and small.get(3) is not None


def test_flow_images_of_a_video_are_read_forward_as_a_fresh_decode_reads_them(tmp_path):
    """Frames of a camera's video read through the flow passes' open reader (forward, with the video's offset, in
    any order) are the pixels `read_image` decodes for each frame alone."""
    import cv2
    from totalcapture.pipeline.io.calibration_formats import write_cameras
    from totalcapture.pipeline.io.panoptic import discover_sequence, read_image
    from totalcapture.pipeline.io.video import write_video
    from totalcapture.pipeline.stages import temporal
    from totalcapture.schemas.camera import Camera

    rng = np.random.default_rng(1)
    seq = tmp_path / "seq"
    cams = []
    for i, n in enumerate("abc"):  # around the origin, 3 m away
        a = 2 * np.pi * i / 3
        R = [[np.cos(a), 0, -np.sin(a)], [0, 1, 0], [np.sin(a), 0, np.cos(a)]]
        cams.append(
            Camera(name=n, K=[[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]], R=R, t=(0.0, 0.0, 3.0), resolution=(64, 48))
        )
    write_cameras(seq / "calibration" / "Calib.toml", cams, "toml")
    for n in "abc":
        write_video(seq / "videos" / f"{n}.mp4", [rng.integers(0, 255, (48, 64, 3), np.uint8) for _ in range(14)])
    (seq / "sequence.yaml").write_text("video_offsets: {b: 2}\n")
    manifest = discover_sequence(seq)
    arrays = manifest.rig.arrays(manifest.rig.fit_cameras)
    temporal.clear_caches()
    for frame in (3, 2, 4, 5, 9, 6, None, 1, 11):  # None: the cache emptied, so frame 1 is sought backwards
        if frame is None:
            assert temporal._IMAGES.hits > 0  # the frames decoded on the way forward were kept
            temporal.clear_caches()
            continue
        got = temporal.read_grey_images(manifest, frame, arrays)
        for name, img in zip(manifest.rig.fit_cameras, got):
            np.testing.assert_array_equal(img, cv2.cvtColor(read_image(seq, name, frame), cv2.COLOR_RGB2GRAY))


def test_a_mesh_is_tested_for_visibility_once_per_process():
    """The flow passes' visibility cache: the same mesh (a frame's fit, propagated to both of its neighbours) gives
    the same array, tested once; a mesh that moved by a micrometre is tested again."""
    from totalcapture.pipeline.stages import temporal
    from totalcapture.pipeline.stages.fit import fit_model
    from totalcapture.schemas.camera import CameraArrays
    from totalcapture.tasks.capture.flow import even_vertex_subset, visible_vertices
    from totalcapture.tasks.models import lbs

    fm = fit_model("frankenstein", 1, None)
    verts = lbs.forward(fm.model, fm.model.default_params()).verts
    ids = even_vertex_subset(fm.model.num_verts_out, 300)
    cams = CameraArrays(
        K=np.tile(np.eye(3), (2, 1, 1)),
        dist=np.zeros((2, 5)),
        R=np.tile(np.eye(3), (2, 1, 1)),
        t=np.array([[0.0, 0.0, 3.0], [0.5, 0.0, -3.0]]),
    )
    temporal.clear_caches()
    first = temporal._visible(verts, fm.model.faces, cams, ids, 0.01)
    assert temporal._visible(verts.copy(), fm.model.faces, cams, ids, 0.01) is first
    assert (temporal._VISIBLE.hits, temporal._VISIBLE.misses) == (1, 1)
    np.testing.assert_array_equal(first, visible_vertices(verts, fm.model.faces, cams.centres_world, ids, 0.01))
    temporal._visible(verts + 1e-6, fm.model.faces, cams, ids, 0.01)
    assert temporal._VISIBLE.misses == 2 and not first.flags.writeable


def test_the_flows_between_two_frames_are_computed_once_for_both_directions():
    """`_cached_flows`: the propagation t-1 -> t asks for the flows of a view's crop; the propagation t -> t-1 (the
    other frame's pass) finds them, swapped, without computing; another crop is computed."""
    from totalcapture.pipeline.stages import temporal

    rng = np.random.default_rng(3)
    a = [rng.integers(0, 255, (60, 80), np.uint8) for _ in range(2)]
    b = [np.roll(x, 2, axis=1) for x in a]
    temporal.clear_caches()
    frame_a, frame_b = _Views(a, ["a0", "a1"]), _Views(b, ["b0", "b1"])
    forward = temporal._cached_flows(frame_a, frame_b, "dis", "ultrafast")
    backward = temporal._cached_flows(frame_b, frame_a, "dis", "ultrafast")
    box = (4, 4, 70, 50)
    f1, b1 = forward(1, box)
    assert temporal._FLOWS.misses == 2 and frame_a.decoded == [1] and frame_b.decoded == [1]
    b2, f2 = backward(1, box)
    assert f2 is f1 and b2 is b1 and temporal._FLOWS.hits == 2
    assert frame_a.decoded == [1] and frame_b.decoded == [1]  # a hit decodes nothing
    assert not f1.flags.writeable and f1.shape == (46, 66, 2) and f1.dtype == np.float16
    from totalcapture.tasks.capture.flow import crop_flows

    exact = crop_flows(a[1], b[1], box, "dis", "ultrafast")[0]
    np.testing.assert_allclose(f1, exact, rtol=1e-3, atol=1e-3)  # float16: a thousandth of the flow
    forward(1, (0, 0, 80, 60))
    assert temporal._FLOWS.misses == 4
    frame_b.keys[0] = None  # no image of view 0 at the second frame: no flows, the view is skipped
    assert forward(0, box) is None and 0 not in frame_a.decoded


class _Views:
    """A stand-in for `temporal.FrameImages`: images by view, their cache keys, which were asked for."""

    def __init__(self, images, keys):
        self._images, self.keys, self.decoded = images, list(keys), []

    def image(self, v):
        self.decoded.append(v)
        return self._images[v]


def test_the_flow_passes_stop_early_with_the_result_of_a_tight_stop(gap_run):
    """The flow passes stop at a relative cost decrease of 1e-3 (`flow.ftol`): against the same passes run to 1e-5,
    fewer LM iterations and flow_3's keypoints within 0.1 mm on average, 3 mm at most (the keypoint errors are
    ~10 mm)."""
    seq, work, result = gap_run
    assert PipelineConfig().flow.ftol == 1e-3
    tight = FRANKENSTEIN.model_copy(update={"flow": FRANKENSTEIN.flow.model_copy(update={"ftol": 1e-5})})
    again = run_pipeline(seq, str(work), tight, scheduler="threads", workers=2, progress=False)
    assert again.summary.keys["fit_icp_2"] == result.summary.keys["fit_icp_2"]  # only the flow passes ran again
    assert again.summary.count("flow_3", DONE) == 6
    store = ArtifactStore(str(work) + "/store.zarr", create=False)
    early, full = (store.instance("flow_3", r.summary.keys["flow_3"]) for r in (result, again))
    iters = {
        n: [store.instance(n, r.summary.keys[n]).read_all("iterations").sum() for r in (result, again)]
        for n in ("flow_1", "flow_2", "flow_3")
    }
    assert all(a < b for a, b in iters.values()), iters
    diff = np.linalg.norm(early.read_all("keypoints") - full.read_all("keypoints"), axis=-1)
    assert np.nanmax(diff) < 3e-3 and np.nanmean(diff) < 1e-4, (np.nanmax(diff), np.nanmean(diff))
