"""Damage found where it is read (issue 29): a chunk file of a finished stage truncated, garbled or deleted is found
by `run` (the cheap checksum check of the frames it delivers), `export` and `evaluate`; each names the stage,
instance, frame and array, and recomputes the frame from its inputs (the same numbers as before), or, where its
inputs are gone, gives the repair commands."""

from __future__ import annotations

import logging
import shutil
from pathlib import Path

import numpy as np
import pytest
from totalcapture.pipeline.cli import main
from totalcapture.pipeline.engine.errors import CorruptChunkError
from totalcapture.pipeline.engine.runner import run_pipeline, verify_store
from totalcapture.pipeline.engine.store import DONE, ArraySpec, ArtifactStore
from totalcapture.pipeline.report.evaluate import evaluate
from totalcapture.schemas.config import EngineConfig, PipelineConfig
from totalcapture.schemas.data_manifest import ArrayDecl

STAGE = "fit_keypoints"
BLOCK = 4
CONFIG = PipelineConfig(engine=EngineConfig(block_frames={STAGE: BLOCK}))
"""Blocks of 4 frames for the damaged stage: a damaged chunk holds frames 4..7."""


@pytest.fixture(scope="module")
def reference(sample_master, tmp_path_factory):
    """The 8-frame sample run through fit_keypoints (seconds); its own copy of the sequence."""
    root = tmp_path_factory.mktemp("damage")
    seq = root / "seq"
    shutil.copytree(sample_master, seq)
    work = root / "work"
    r = run_pipeline(seq, str(work), CONFIG, scheduler="synchronous", until=STAGE, progress=False)
    assert r.ok
    return seq, work


def _instance(work: Path, stage: str = STAGE):
    (inst,) = ArtifactStore(str(work) + "/store.zarr", create=False).instances(stage)
    return inst


def _arrays(work: Path, stage: str = STAGE) -> dict[str, np.ndarray]:
    inst = _instance(work, stage)
    return {n: inst.read_all(n) for n in inst.array_names()}


def _same(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def damage(work: Path, how: str, array: str = "keypoints", frame: int = 5, stage: str = STAGE) -> Path:
    """Truncate, garble or delete the chunk file holding `frame` of `array`; returns its path."""
    inst = _instance(work, stage)
    path = Path(str(work) + "/store.zarr") / inst._chunk_key(array, inst._array(array), frame)
    data = path.read_bytes()
    if how == "truncate":
        path.write_bytes(data[: len(data) // 2])
    elif how == "garble":
        garbled = bytearray(data)
        garbled[len(data) // 3] ^= 0x40
        path.write_bytes(bytes(garbled))
    else:
        path.unlink()
    return path


@pytest.fixture
def damaged_copy(reference, tmp_path):
    """A copy of the reference work directory (same sequence) to damage."""
    seq, work = reference
    copy = tmp_path / "work"
    shutil.copytree(work, copy)
    return seq, copy


KINDS = ("truncate", "garble", "delete")


@pytest.mark.parametrize("how", KINDS)
def test_run_finds_damaged_delivered_frames_and_recomputes_them(reference, damaged_copy, how, caplog):
    seq, work = damaged_copy
    damage(work, how)
    with caplog.at_level(logging.WARNING):
        r = run_pipeline(seq, str(work), CONFIG, scheduler="synchronous", until=STAGE, progress=False)
    assert r.ok
    assert r.summary.count(STAGE, DONE) == BLOCK and r.summary.cached[STAGE] == 8 - BLOCK  # the damaged block
    assert f"{STAGE}/{_instance(work).key}: frame 5: damaged chunk (keypoints: the chunk file c/1/0/0/0" in caplog.text
    assert "it will be recomputed" in caplog.text
    _same(_arrays(work), _arrays(reference[1]))
    assert verify_store(str(work))[1] == 0


def test_run_checks_only_what_it_delivers(reference, damaged_copy, caplog):
    """Damage in a stage the run neither delivers nor reads stays for `verify` (and for the reader that needs it)."""
    seq, work = damaged_copy
    damage(work, "garble", "keypoints3d", 2, stage="triangulate")
    with caplog.at_level(logging.WARNING):
        r = run_pipeline(seq, str(work), CONFIG, scheduler="synchronous", until=STAGE, progress=False)
    assert r.ok and r.summary.count(STAGE, DONE) == 0 and "damaged chunk" not in caplog.text
    assert verify_store(str(work))[1] == 1


@pytest.mark.parametrize("how", KINDS)
def test_export_recomputes_a_damaged_frame_from_its_inputs(reference, damaged_copy, how, caplog, capsys):
    seq, work = damaged_copy
    damage(work, how, array="params", frame=6)
    with caplog.at_level(logging.WARNING):
        assert main(["export", str(work), "--stage", STAGE, "--format", "ply,glb"]) == 0
    key = _instance(work).key
    assert f"{STAGE}/{key}: frame 6: damaged chunk (params: the chunk file c/1/0/0" in caplog.text
    assert f"{STAGE}/{key}: recomputed frames 4, 5, 6, 7 from its inputs in the store" in caplog.text
    assert "wrote glb" in capsys.readouterr().out
    _same(_arrays(work), _arrays(reference[1]))
    assert len(list((work / "results" / STAGE / "meshes").glob("*.ply"))) == 8


@pytest.mark.parametrize("how", KINDS)
def test_evaluate_recomputes_a_damaged_frame_from_its_inputs(reference, damaged_copy, how, caplog):
    seq, work = damaged_copy
    damage(work, how, array="keypoints3d", frame=3, stage="triangulate")  # triangulate: blocks of 1 frame
    clean = evaluate(str(reference[1]))
    with caplog.at_level(logging.WARNING):
        results = evaluate(str(work))
    assert "triangulate/" in caplog.text and "recomputed frame 3 from its inputs in the store" in caplog.text
    for stage in clean:
        assert results[stage]["jitter_body_mm"] == clean[stage]["jitter_body_mm"], stage
    _same(_arrays(work, "triangulate"), _arrays(reference[1], "triangulate"))


@pytest.mark.parametrize("command", ["export", "evaluate"])
def test_without_its_inputs_the_reader_names_the_damage_and_the_repair(reference, tmp_path, command, capsys):
    """The sequence it was computed from is gone: nothing can be recomputed here; the error says what is damaged
    (stage, instance, frame, array) and the exact commands that repair it."""
    seq = tmp_path / "moved"
    shutil.copytree(reference[0], seq)
    work = tmp_path / "work"
    assert run_pipeline(seq, str(work), CONFIG, scheduler="synchronous", until=STAGE, progress=False).ok
    shutil.rmtree(seq)
    damage(work, "truncate", array="keypoints", frame=1)
    argv = ["export", str(work), "--stage", STAGE] if command == "export" else ["evaluate", str(work)]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    key = _instance(work).key
    lines = err.splitlines()  # (a warning that the gone sequence's frame rate is unknown may come first)
    assert lines[-1].startswith("error: ") and sum(x.startswith("error: ") for x in lines) == 1, err
    err = lines[-1]
    assert f"frames 0, 1, 2, 3 of stage {STAGE} (instance {key}, array keypoints) are damaged on disk" in err
    assert "the chunk file c/0/0/0/0 fails its CRC-32C checksum" in err and "not recomputed here" in err
    assert f"`totalcapture verify {work} --repair`, then `totalcapture run {seq} --work {work} --until {STAGE}`" in err
    # the commands it names repair it (the sequence back in place)
    shutil.copytree(reference[0], seq)
    assert main(["verify", str(work), "--repair"]) == 0
    assert (
        main(["run", str(seq), "--work", str(work), "--until", STAGE, "--scheduler", "synchronous", "--no-progress"])
        == 0
    )
    _same(_arrays(work), _arrays(reference[1]))


def test_reading_a_damaged_frame_names_it(reference, damaged_copy):
    _, work = damaged_copy
    damage(work, "garble", array="params", frame=2)
    inst = _instance(work)
    with pytest.raises(CorruptChunkError, match=r"frames 0, 1, 2, 3 of stage fit_keypoints .* array params\)") as e:
        inst.read_all("params")
    assert e.value.damage.frames == (0, 1, 2, 3) and e.value.damage.array == "params"
    with pytest.raises(CorruptChunkError, match=r"frame 2 of stage fit_keypoints"):
        inst.read_frame("params", 2)
    np.testing.assert_array_equal(inst.read_frame("params", 5), _instance(reference[1]).read_frame("params", 5))


def test_recovering_gives_up_where_the_sequence_is_gone(damaged_copy):
    from dataclasses import replace

    from totalcapture.pipeline.engine.runner import recovering

    _, work = damaged_copy
    moved = replace(_instance(work).damaged("params", {2: "params: garbled"}).damage, sequence=str(work / "gone"))

    def read():
        err = CorruptChunkError("damaged")
        err.damage = moved
        raise err

    with pytest.raises(CorruptChunkError, match=r"not recomputed here \(its inputs cannot be read: .*gone"):
        recovering(read)


# ------------------------------------------------------------------------------------------------ check_chunks
def _sharded(tmp_path):
    """An instance with a sharded per-frame array (4 frames per shard, one inner chunk per frame), a small one and
    a reduction's array."""
    from totalcapture.pipeline.engine.store import SHARD_MIN_FRAME_BYTES

    points = -(-SHARD_MIN_FRAME_BYTES // 12)
    decl = ArrayDecl(dims=("frame", "point", "xyz"), dtype="float32", chunks=(1, -1, -1))
    small = ArrayDecl(dims=("frame", "xyz"), dtype="float32", chunks=(1, -1))
    store = ArtifactStore(str(tmp_path / "store.zarr"))
    inst = store.ensure_instance(
        "cloudy",
        "k",
        {},
        tuple(range(8)),
        [ArraySpec("points", decl, (8, points, 3)), ArraySpec("centre", small, (8, 3))],
        block=4,
    )
    rng = np.random.default_rng(0)
    values = [{"points": rng.random((points, 3), np.float32), "centre": rng.random(3, np.float32)} for _ in range(8)]
    for lo in (0, 4):
        idx = list(range(lo, lo + 4))
        inst.write_frames(idx, [inst.check_frame(values[i]) for i in idx], ["s"] * 4)
    red = store.ensure_instance("reduce", "r", {}, None, [ArraySpec("table", small, (6, 3))])
    red.write_frame(0, {"table": rng.random((6, 3), np.float32)})
    return store, inst, red


def test_check_chunks_names_the_frame_inside_a_shard(tmp_path):
    store, inst, red = _sharded(tmp_path)
    assert inst.check_chunks() == {} and red.check_chunks() == {}
    shard = tmp_path / "store.zarr" / "cloudy" / "k" / "points" / "c" / "1" / "0" / "0"
    data = bytearray(shard.read_bytes())
    data[100] ^= 0x01  # inside frame 4's inner chunk (the first of the shard)
    shard.write_bytes(bytes(data))
    assert list(inst.check_chunks()) == [4] and "the frame's chunk fails its CRC-32C" in inst.check_chunks()[4]
    assert inst.check_chunks([0, 1, 5]) == {}
    shard.write_bytes(bytes(data[:-10]))  # the index lost its tail: the whole shard
    assert sorted(inst.check_chunks()) == [4, 5, 6, 7] and "index fails its CRC-32C" in inst.check_chunks()[5]
    (tmp_path / "store.zarr" / "cloudy" / "k" / "centre" / "c" / "0" / "0").unlink()
    bad = inst.check_chunks([0])
    assert bad == {0: "centre: the chunk file c/0/0 is missing"}
    with pytest.raises(CorruptChunkError, match=r"frames 0, 1, 2, 3 of stage cloudy \(instance k, array centre\)"):
        inst.read_all("centre")
    table = tmp_path / "store.zarr" / "reduce" / "r" / "table" / "c" / "0" / "0"  # one of its 6 chunks
    table.write_bytes(table.read_bytes()[:3])
    assert red.check_chunks() == {0: "table: the chunk file c/0/0 is truncated (3 bytes)"}
    with pytest.raises(CorruptChunkError, match=r"the reduction's result of stage reduce"):
        red.read_reduction("table")


def test_check_chunks_reads_no_more_than_the_files(tmp_path, monkeypatch):
    """Nothing is decoded: zarr's own read path is never entered."""
    store, inst, _ = _sharded(tmp_path)

    def boom(*a, **k):
        raise AssertionError("decoded")

    status = inst.status()
    monkeypatch.setattr(inst, "status", lambda: status)  # the status is decoded (1 byte per frame); nothing else
    monkeypatch.setattr(type(inst._array("points")), "__getitem__", boom)
    assert inst.check_chunks() == {}
