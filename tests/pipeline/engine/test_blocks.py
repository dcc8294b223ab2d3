"""Frame blocks (issue 16): one task and one file per array per block (a chunk of the block's frames, or a shard of
per-frame chunks for large frames), while status, stamps and failures stay
per frame. Every scenario is compared with the same run in per-frame tasks (`block_frames` 1), which must give
bit-identical arrays and statuses."""

from __future__ import annotations

import dataclasses
import math

import cloudpickle
import engine_toys
import numpy as np
import pytest
import xarray as xr
from engine_toys import PIPELINE
from totalcapture.pipeline.engine import graph as G
from totalcapture.pipeline.engine.runner import run_pipeline
from totalcapture.pipeline.engine.store import DONE, FAILED, MISSING, ArtifactStore
from totalcapture.pipeline.io.panoptic import discover_sequence, openpose_path
from totalcapture.pipeline.sim.stick_sample import write_sample
from totalcapture.schemas.config import ConfigError, PipelineConfig

cloudpickle.register_pickle_by_value(engine_toys)
PER_FRAME = [s.name for s in PIPELINE if s.kind == "frame" and s.block_of is None]


def _config(block: int) -> PipelineConfig:
    return PipelineConfig.model_validate({"engine": {"block_frames": {s: block for s in PER_FRAME}}})


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    return write_sample(
        tmp_path_factory.mktemp("blocks") / "seq", n_frames=11, n_views=5, width=480, height=270, seed=4
    )


def _run(seq, work, block, scheduler="synchronous", **kw):
    return run_pipeline(
        seq, str(work), _config(block), scheduler=scheduler, workers=2, stages=PIPELINE, progress=False, **kw
    )


def _arrays(work) -> dict[str, np.ndarray]:
    store = ArtifactStore(str(work) + "/store.zarr", create=False)
    out = {}
    for inst in store.instances():
        for name in inst.array_names():
            out[f"{inst.stage}/{name}"] = inst.read_all(name)
        out[f"{inst.stage}/_status"] = inst.status()
    return out


def _same(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


@pytest.fixture(scope="module")
def per_frame(seq, tmp_path_factory):
    work = tmp_path_factory.mktemp("per_frame") / "work"
    r = _run(seq, work, 1)
    assert r.ok
    return _arrays(work)


@pytest.mark.parametrize("scheduler", ["synchronous", "local"])
def test_blocks_are_bit_identical_to_per_frame_tasks(seq, per_frame, tmp_path, scheduler):
    r = _run(seq, tmp_path / "work", 4, scheduler)
    assert r.ok
    _same(_arrays(tmp_path / "work"), per_frame)
    # one record per frame, whatever the block
    assert r.summary.count("smooth", DONE) == 11 and r.summary.count("ingest", DONE) == 11


def test_the_store_holds_one_file_per_array_per_block(seq, tmp_path):
    work = tmp_path / "work"
    _run(seq, work, 4)
    root = work / "store.zarr"
    blocks = math.ceil(11 / 4)
    for stage in ("ingest", "triangulate", "smooth"):
        (inst_dir,) = [p for p in (root / stage).iterdir() if p.is_dir()]
        for array in [p for p in inst_dir.iterdir() if p.is_dir() and p.name != "frame"]:
            files = [p for p in (array / "c").rglob("*") if p.is_file()]
            expected = 0 if array.name == "_error" else blocks  # no error: the empty error chunks are not written
            assert len(files) == expected, f"{stage}/{array.name}: {len(files)} files"
    store = ArtifactStore(str(root), create=False)
    inst = store.instances("triangulate")[0]
    kp = inst.group["keypoints3d"]
    assert inst.block == 4 and kp.chunks[0] == 4 and kp.shards is None  # small frames: one chunk per block
    ds = xr.open_zarr(str(root), group=inst.path, consolidated=False)
    np.testing.assert_array_equal(ds.keypoints3d.sel(frame=6).values, inst.read_frame("keypoints3d", 6))
    assert list(ds.frame.values) == list(range(11))


def test_large_frames_are_sharded_one_inner_chunk_per_frame(tmp_path):
    """A per-frame array of >= 64 KiB per frame: one shard file per block, one inner chunk per frame (one frame
    reads alone); xarray reads it; a missing shard of a finished frame is an error, not fill values."""
    from totalcapture.pipeline.engine.store import SHARD_MIN_FRAME_BYTES, ArraySpec
    from totalcapture.schemas.data_manifest import ArrayDecl

    points = -(-SHARD_MIN_FRAME_BYTES // 12)  # (point, xyz) float32: just over the threshold
    decl = ArrayDecl(dims=("frame", "point", "xyz"), dtype="float32", chunks=(1, -1, -1))
    small = ArrayDecl(dims=("frame", "xyz"), dtype="float32", chunks=(1, -1))
    store = ArtifactStore(str(tmp_path / "store.zarr"))
    specs = [ArraySpec("points", decl, (10, points, 3)), ArraySpec("centre", small, (10, 3))]
    inst = store.ensure_instance("cloudy", "k", {}, tuple(range(10)), specs, block=4)
    assert inst.group["points"].shards == (4, points, 3) and inst.group["points"].chunks == (1, points, 3)
    assert inst.group["centre"].shards is None and inst.group["centre"].chunks == (4, 3)
    rng = np.random.default_rng(0)
    values = [{"points": rng.random((points, 3), np.float32), "centre": rng.random(3, np.float32)} for _ in range(10)]
    for lo in (0, 4, 8):
        idx = list(range(lo, min(lo + 4, 10)))
        inst.write_frames(idx, [inst.check_frame(values[i]) for i in idx], ["s"] * len(idx))
    for name in ("points", "centre"):
        files = [p for p in (tmp_path / "store.zarr" / "cloudy" / "k" / name / "c").rglob("*") if p.is_file()]
        assert len(files) == 3, name
        np.testing.assert_array_equal(inst.read_frame(name, 5), values[5][name])
    ds = xr.open_zarr(str(tmp_path / "store.zarr"), group=inst.path, consolidated=False)
    np.testing.assert_array_equal(ds.points.sel(frame=9).values, values[9]["points"])
    (tmp_path / "store.zarr" / "cloudy" / "k" / "centre" / "c" / "1" / "0").unlink()  # frames 4-7
    with pytest.raises(
        Exception,
        match=r"frame 5 of stage cloudy \(instance k, array centre\) is damaged on disk \(the chunk file c/1/0 is missing",
    ):
        ArtifactStore(str(tmp_path / "store.zarr"), create=False).instances("cloudy")[0].read_frame("centre", 5)


def test_tasks_are_blocks_and_stencils_depend_across_block_edges(seq, tmp_path):
    ctx = G.RunContext(discover_sequence(seq), str(tmp_path / "store.zarr"))
    plan = G.plan(PIPELINE, _config(4), ctx)
    instances = G.ensure_instances(plan, ArtifactStore(ctx.store_location))
    graph, keys, _ = G.build_graph(plan, instances)
    per_frame_stages = [s for s in PIPELINE if s.kind == "frame" and s.name in plan.stage_names]  # detect: absent
    reductions = [
        s for s in PIPELINE if s.kind == "reduction" and (s.active is None or s.active(PipelineConfig().track))
    ]
    assert len(keys) == len(per_frame_stages) * 3 + len(reductions)  # 11 frames in blocks 0-3, 4-7, 8-10
    smooth_mid = next(k for k in keys if k.startswith("smooth-") and k.endswith("-4..7"))
    deps = sorted(d.rsplit("-", 1)[1] for d in graph[smooth_mid][3:])
    assert deps == ["0..3", "4..7", "8..10"]  # frames 3 and 8 are the halo of block 4..7


def test_a_frame_range_reads_its_halo_across_blocks(seq, tmp_path):
    ref = tmp_path / "ref"
    _run(seq, ref, 1, frames="3:6")
    work = tmp_path / "work"
    r = _run(seq, work, 4, frames="3:6")
    assert r.ok
    _same(_arrays(work), _arrays(ref))
    status = _arrays(work)["smooth2/_status"]
    assert (status[3:6] == DONE).all() and (status[:3] == MISSING).all()


def test_a_failing_frame_inside_a_block_fails_alone(seq, tmp_path):
    import shutil

    bad = tmp_path / "seq"
    shutil.copytree(seq, bad)
    m = discover_sequence(bad)
    openpose_path(bad, m.rig.fit_cameras[0], 5).write_text('{"people": [')  # truncated JSON: frame 5 fails
    ref, work = tmp_path / "ref", tmp_path / "work"
    _run(bad, ref, 1)
    r = _run(bad, work, 4)
    failed = [(x.stage, x.frame) for x in r.summary.records if x.status == FAILED]
    assert failed == [("ingest", 5)]
    arrays = _arrays(work)
    _same(arrays, _arrays(ref))
    assert arrays["ingest/_status"].tolist() == [DONE] * 5 + [FAILED] + [DONE] * 5  # its block-mates are done
    assert (arrays["smooth/_status"][4:7] != DONE).all() and (arrays["smooth/_status"][[3, 7]] == DONE).all()


class _Kill(BaseException):
    """A simulated kill inside a block (in-process, synchronous scheduler)."""


def test_a_killed_block_keeps_the_frames_it_wrote_and_resume_computes_the_rest(seq, per_frame, tmp_path, monkeypatch):
    original = engine_toys.centroid

    def dying(keypoints3d, frame, config):
        if frame == 6:  # the 3rd frame of block 4..7
            raise _Kill
        return original(keypoints3d, config)

    stages = [
        s
        if s.name != "centroid"
        else dataclasses.replace(s, func=dying, inputs={**s.inputs, "frame": G.Input("context.frame")})
        for s in PIPELINE
    ]
    monkeypatch.setattr(G, "FLUSH_S", 0.0)  # write after every frame
    work = tmp_path / "work"
    with pytest.raises(_Kill):
        run_pipeline(seq, str(work), _config(4), scheduler="synchronous", stages=stages, progress=False)
    store = ArtifactStore(str(work) + "/store.zarr", create=False)
    status = store.instances("centroid")[0].status()
    assert (status[4:6] == DONE).all() and (status[6:8] == MISSING).all()  # block 4..7 kept frames 4 and 5
    unfinished = [int(i) for i in np.flatnonzero(status != DONE)]
    monkeypatch.setattr(G, "FLUSH_S", 2.0)
    r = _run(seq, work, 4)
    assert r.ok and sorted(x.frame for x in r.summary.records if x.stage == "centroid") == unfinished
    _same(_arrays(work), per_frame)


def test_an_existing_instance_keeps_its_block_layout(seq, per_frame, tmp_path):
    work = tmp_path / "work"
    _run(seq, work, 4, frames="0:5")
    r = _run(seq, work, 2)  # another block size: the instances created with 4 keep 4 (layout, not results)
    assert r.ok
    store = ArtifactStore(str(work) + "/store.zarr", create=False)
    assert store.instances("ingest")[0].block == 4
    _same(_arrays(work), per_frame)


def test_short_sequences_get_blocks_for_every_worker_and_bad_settings_are_named(seq, tmp_path):
    ctx = G.RunContext(discover_sequence(seq), str(tmp_path / "store.zarr"))
    plan = G.plan(PIPELINE, PipelineConfig(), ctx)
    blocks = {p.name: p.block for p in plan.instances if p.stage.kind == "frame"}
    assert blocks["ingest"] == 1  # 11 frames // min_blocks 8
    plan = G.plan(PIPELINE, PipelineConfig.model_validate({"engine": {"min_blocks": 2}}), ctx)
    assert {p.name: p.block for p in plan.instances}["ingest"] == 5
    with pytest.raises(G.WiringError, match="unknown stages.*'nope'"):
        G.plan(PIPELINE, PipelineConfig.model_validate({"engine": {"block_frames": {"nope": 3}}}), ctx)
    with pytest.raises((ConfigError, ValueError), match="block_frames"):
        PipelineConfig.model_validate({"engine": {"block_frames": {"ingest": 0}}})
