"""The engine's wiring, under every runner: stencils, reductions with dims of their own, broadcasts, datasets with a
dataset-wide reduction, frame ranges with halos, and stamps that rerun exactly what an edited input file affects.

Each scenario runs under `synchronous`, `threads` and a `LocalCluster` and must give identical arrays (as Kedro
parametrizes its pipeline tests over runners)."""

from __future__ import annotations

import dataclasses
import json
import os

import cloudpickle
import engine_toys
import numpy as np
import pytest
import xarray as xr
from engine_toys import GAP_PIPELINE, PIPELINE
from totalcapture.pipeline.engine.graph import WiringError, check_wiring
from totalcapture.pipeline.engine.runner import run_pipeline
from totalcapture.pipeline.engine.store import DONE, ArtifactStore
from totalcapture.pipeline.io.panoptic import openpose_path
from totalcapture.pipeline.sim.stick_sample import write_sample

# distributed workers cannot import test modules: ship the toy stage functions by value
cloudpickle.register_pickle_by_value(engine_toys)
RUNNERS = ["synchronous", "threads", "local"]


@pytest.fixture(scope="module")
def dataset_file(tmp_path_factory):
    """Two small sequences (different motion seeds, 6 and 5 frames) and a dataset file listing them."""
    root = tmp_path_factory.mktemp("dataset")
    write_sample(root / "walk_a", n_frames=6, n_views=5, width=480, height=270, seed=1)
    write_sample(root / "walk_b", n_frames=5, n_views=5, width=480, height=270, seed=2)
    path = root / "dataset.yaml"
    path.write_text("name: two_walks\nsequences:\n  - walk_a\n  - {path: walk_b, name: second}\n")
    return path


def _run(seq, work, scheduler, **kw):
    return run_pipeline(seq, str(work), scheduler=scheduler, workers=2, stages=PIPELINE, progress=False, **kw)


def _store(work) -> ArtifactStore:
    return ArtifactStore(str(work) + "/store.zarr", create=False)


def _all_arrays(work) -> dict[str, np.ndarray]:
    out = {}
    for inst in _store(work).instances():
        seq = inst.attrs.get("sequence_name") or "dataset"
        for name in inst.array_names():
            out[f"{inst.stage}/{seq}/{name}"] = inst.read_all(name)
        out[f"{inst.stage}/{seq}/_status"] = inst.status()
    return out


def _computed(result) -> dict[str, list[int | None]]:
    out: dict[str, list] = {}
    for r in result.summary.records:
        if r.status == DONE:
            out.setdefault(r.stage, []).append(r.frame)
    return {k: sorted(v, key=lambda f: -1 if f is None else f) for k, v in out.items()}


@pytest.fixture(scope="module")
def reference(dataset_file, tmp_path_factory):
    work = tmp_path_factory.mktemp("ref") / "work"
    r = _run(dataset_file, work, "synchronous")
    assert r.ok, [x.error for x in r.summary.failed]
    return work, _all_arrays(work)


def test_values_of_every_declaration_kind(reference):
    """Stencil, stencil-on-stencil, reduction, broadcast, dataset reduction: values checked against numpy."""
    _, a = reference
    for seq in ("walk_a", "second"):
        c = a[f"centroid/{seq}/centroid"][:, 0]
        sm = a[f"smooth/{seq}/smoothed"][:, 0]
        np.testing.assert_allclose(sm[1:-1], (c[:-2] + c[1:-1] + c[2:]) / 3, rtol=1e-6)
        np.testing.assert_allclose(sm[0], (c[0] + c[1]) / 2, rtol=1e-6)
        np.testing.assert_allclose(sm[-1], (c[-2] + c[-1]) / 2, rtol=1e-6)
        n = len(c)
        assert a[f"smooth/{seq}/stencil_size"][:, 0].tolist() == [2] + [3] * (n - 2) + [2]
        np.testing.assert_allclose(a[f"smooth2/{seq}/smoothed2"][1, 0], sm[:3].mean(axis=0), rtol=1e-6)
        mean = a[f"reduce/{seq}/mean_centroid"]
        assert mean.shape == (1, 3)  # own dims (person, xyz): no fake frame axis
        np.testing.assert_allclose(mean[0], c.mean(axis=0), rtol=1e-6)
        assert a[f"reduce/{seq}/frames_used"].tolist() == [n]
        np.testing.assert_allclose(a[f"centred/{seq}/centred"][:, 0], c - mean[0], rtol=1e-5, atol=1e-6)
    ca, cb = a["centroid/walk_a/centroid"][:, 0], a["centroid/second/centroid"][:, 0]
    per = a["dataset_mean/dataset/per_sequence"]
    assert per.shape == (2, 1, 3)  # (sequence, person, xyz) in dataset order
    np.testing.assert_allclose(per[:, 0], [ca.mean(axis=0), cb.mean(axis=0)], rtol=1e-6)
    pooled = np.concatenate([ca, cb]).mean(axis=0)
    np.testing.assert_allclose(a["dataset_mean/dataset/pooled"][0], pooled, rtol=1e-6)
    np.testing.assert_allclose(a["relative/second/relative"][:, 0], cb - pooled, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("scheduler", RUNNERS)
def test_runners_give_identical_arrays_and_a_rerun_computes_nothing(dataset_file, reference, tmp_path, scheduler):
    work = tmp_path / "work"
    r = _run(dataset_file, work, scheduler)
    assert r.ok, [x.error for x in r.summary.failed]
    ref_work, ref = reference
    got = _all_arrays(work)
    assert got.keys() == ref.keys()
    for k in ref:
        np.testing.assert_array_equal(got[k], ref[k], err_msg=k)
    # same cache keys as the reference store: keys do not depend on where the work directory is
    assert sorted(i.path for i in _store(work).instances()) == sorted(i.path for i in _store(ref_work).instances())
    again = _run(dataset_file, work, scheduler)
    assert again.summary.records == []


@pytest.mark.parametrize("scheduler", RUNNERS)
def test_frame_range_computes_the_halo_clamped_at_the_sequence_ends(sample_master, tmp_path, scheduler):
    """--frames 3:5 on a two-level stencil needs centroid at 1..6; --frames 0:2 clamps at frame 0, not at A."""
    work = tmp_path / "work"
    r = _run(sample_master, work, scheduler, frames="3:5", until="smooth2")
    assert r.ok, [x.error for x in r.summary.failed]
    got = _computed(r)
    assert got["smooth2"] == [3, 4]
    assert got["smooth"] == [2, 3, 4, 5]
    assert got["centroid"] == got["triangulate"] == got["ingest"] == [1, 2, 3, 4, 5, 6]
    st = _store(work)
    (s2,) = st.instances("smooth2")
    (sm,) = st.instances("smooth")
    # the boundary-free values equal a full run's: frame 3 of smooth2 saw real neighbours, not skipped ones
    full = tmp_path / "full"
    _run(sample_master, full, "synchronous", until="smooth2")
    (s2_full,) = _store(full).instances("smooth2")
    np.testing.assert_array_equal(s2.read_all("smoothed2")[3:5], s2_full.read_all("smoothed2")[3:5])
    assert (sm.status() == DONE).tolist() == [False, False, True, True, True, True, False, False]
    r = _run(sample_master, work, scheduler, frames="0:2", until="smooth2")
    got = _computed(r)
    assert got["smooth2"] == [0, 1] and got["smooth"] == [0, 1] and got["centroid"] == [0]  # 1..2 were cached
    # a reduction reads every frame: asking for frames 0:2 of `reduce` computes the rest of centroid too
    r = _run(sample_master, work, scheduler, frames="0:2", until="reduce")
    assert _computed(r)["centroid"] == [7] and _computed(r)["reduce"] == [None]


@pytest.mark.parametrize("scheduler", RUNNERS)
def test_edited_input_file_reruns_exactly_that_frame_and_what_depends_on_it(sample_seq, tmp_path, scheduler):
    work = tmp_path / "work"
    first = _run(sample_seq, work, scheduler)
    assert first.ok
    # nudge one keypoint of one view of frame 5 by a few pixels
    path = openpose_path(sample_seq, "00_01", 5)
    data = json.loads(path.read_text())
    data["people"][0]["pose_keypoints_2d"][0] += 3.0
    path.write_text(json.dumps(data))
    os.utime(path, ns=(path.stat().st_atime_ns, path.stat().st_mtime_ns + 1_000_000))
    r = _run(sample_seq, work, scheduler)
    assert r.ok
    got = _computed(r)
    assert got.pop("ingest") == [5] and got.pop("triangulate") == [5] and got.pop("centroid") == [5]
    assert got.pop("smooth") == [4, 5, 6]  # the stencil's neighbours read frame 5 too
    assert got.pop("smooth2") == [3, 4, 5, 6, 7]
    assert got.pop("reduce") == [None] and got.pop("dataset_mean") == [None]
    assert got.pop("centred") == got.pop("relative") == list(range(8))  # every frame reads a new broadcast value
    assert got == {}  # nothing else
    assert _run(sample_seq, work, scheduler).summary.records == []


def test_a_failed_frame_is_retried_and_the_reduction_follows(sample_seq, tmp_path):
    work = tmp_path / "work"
    path = openpose_path(sample_seq, "00_02", 3)
    good = path.read_text()
    path.write_text("{not json")
    r = _run(sample_seq, work, "threads", until="reduce")
    assert [x.frame for x in r.summary.records if x.status == 2] == [3]  # ingest of frame 3 failed, the run went on
    (red,) = _store(work).instances("reduce")
    assert red.read_all("frames_used").tolist() == [7]
    path.write_text(good)
    r = _run(sample_seq, work, "threads", until="reduce")
    assert _computed(r) == {"ingest": [3], "triangulate": [3], "centroid": [3], "reduce": [None]}
    assert red.read_all("frames_used").tolist() == [8]


@pytest.mark.parametrize("scheduler", ["synchronous", "threads"])
def test_optional_stencil_fills_a_failed_frame_and_reruns_when_it_is_fixed(sample_seq, tmp_path, scheduler):
    """An optional stencil input: a failed upstream frame arrives as None (the frame and its neighbours still run);
    once the input is repaired, exactly that frame and its stencil neighbours rerun."""
    work = tmp_path / "work"
    path = openpose_path(sample_seq, "00_02", 3)
    good = path.read_text()
    path.write_text("{not json")

    def run():
        return run_pipeline(sample_seq, str(work), scheduler=scheduler, workers=2, stages=GAP_PIPELINE, progress=False)

    r = run()
    assert [(x.stage, x.frame) for x in r.summary.records if x.status == 2] == [("ingest", 3)]
    assert sorted(x.frame for x in r.summary.records if x.stage == "gap_fill" and x.status == DONE) == list(range(8))
    (gap,) = _store(work).instances("gap_fill")
    (cen,) = _store(work).instances("centroid")
    c = cen.read_all("centroid")[:, 0]
    filled = gap.read_all("filled_centroid")[:, 0]
    np.testing.assert_allclose(filled[3], (c[2] + c[4]) / 2, rtol=1e-6)
    assert gap.read_all("was_filled")[:, 0].tolist() == [0, 0, 0, 1, 0, 0, 0, 0]
    assert gap.read_all("neighbours")[:, 0].tolist() == [1, 2, 1, 2, 1, 2, 2, 1]
    path.write_text(good)
    r = run()
    assert _computed(r) == {"ingest": [3], "triangulate": [3], "centroid": [3], "gap_fill": [2, 3, 4]}
    assert gap.read_all("was_filled")[:, 0].tolist() == [0] * 8
    assert run().summary.records == []


def test_groups_open_with_xarray_with_named_dims(reference):
    work, _ = reference
    store_path = str(work) + "/store.zarr"
    st = _store(work)
    (tri,) = [i for i in st.instances("triangulate") if i.attrs["sequence_name"] == "walk_a"]
    ds = xr.open_zarr(store_path, group=tri.path, consolidated=False)
    assert ds["keypoints3d"].dims == ("frame", "person", "keypoint", "xyzc")
    assert ds["frame"].values.tolist() == tri.frames  # frame numbers as the coordinate
    np.testing.assert_array_equal(ds["keypoints3d"].values, tri.read_all("keypoints3d"))
    assert (ds["_status"].values == DONE).all()
    (red,) = st.instances("dataset_mean")
    dr = xr.open_zarr(store_path, group=red.path, consolidated=False)
    assert dr["per_sequence"].dims == ("sequence", "person", "xyz") and dr["_status"].dims == ("task",)


def test_wiring_errors_for_the_new_kinds():
    from engine_toys import _stage, centred, centroid, decl, smooth
    from totalcapture.pipeline.engine.graph import Input

    bad_stencil = [
        *PIPELINE[:5],
        _stage("smooth", smooth, {"centroid": Input("centroid.centroid", offsets=(-1, 1))}, PIPELINE[5].outputs),
    ]
    with pytest.raises(WiringError, match=r"a stencil must include offset 0"):
        check_wiring(bad_stencil)
    stencil_on_reduction = [
        *PIPELINE[:5],
        PIPELINE[7],
        _stage(
            "centred",
            centred,
            {"centroid": Input("centroid.centroid"), "mean_centroid": Input("reduce.mean_centroid", offsets=(-1, 0))},
            {"centred": decl(("frame", "person", "xyz"))},
        ),
    ]
    with pytest.raises(WiringError, match=r"offsets \(-1, 0\) need a per-frame stage reading a per-frame stage"):
        check_wiring(stencil_on_reduction)
    frame_dims = [
        s
        if s.name != "reduce"
        else dataclasses.replace(
            s, outputs={"mean_centroid": decl(("frame", "person", "xyz")), "frames_used": decl(("person",), "int32")}
        )
        for s in PIPELINE
    ]
    with pytest.raises(WiringError, match=r"reduce.mean_centroid: a reduction's arrays have dims of their own"):
        check_wiring(frame_dims)
    with pytest.raises(WiringError, match=r"unknown context value 'images'"):
        check_wiring(
            [
                *PIPELINE[:4],
                _stage(
                    "centroid",
                    centroid,
                    {"keypoints3d": Input("context.images")},
                    {"centroid": decl(("frame", "person", "xyz"))},
                ),
            ]
        )


def test_dataset_file_errors_name_the_file(tmp_path, sample_master):
    from totalcapture.schemas.dataset import DatasetManifest

    bad = tmp_path / "d.yaml"
    bad.write_text(f"sequences:\n  - {sample_master}\n  - {sample_master}\n")
    with pytest.raises(ValueError, match=r"d.yaml: invalid dataset file: .*both named 'seq'"):
        DatasetManifest.load(bad)
    bad.write_text("sequences: []\n")
    with pytest.raises(ValueError, match=r"d.yaml: invalid dataset file: sequences"):
        DatasetManifest.load(bad)
    bad.write_text("sequences:\n  - s3://bucket/seq\n")
    with pytest.raises(ValueError, match=r"local paths"):
        DatasetManifest.load(bad)
    bad.write_text(f"sequences:\n  - {tmp_path / 'nowhere'}\n")
    from totalcapture.pipeline.engine.errors import InputError

    with pytest.raises(InputError, match=r"d.yaml: sequence 'nowhere': .*nowhere: sequence directory not found"):
        run_pipeline(bad, str(tmp_path / "w"), scheduler="synchronous", progress=False)


def test_status_export_and_sweep_understand_datasets(dataset_file, tmp_path):
    from totalcapture.pipeline.engine import runner
    from totalcapture.pipeline.engine.errors import StoreError

    work = str(tmp_path / "work")
    r = runner.run_pipeline(dataset_file, work, scheduler="threads", workers=2, until="triangulate", progress=False)
    assert r.ok and r.summary.count("triangulate", DONE) == 11  # 6 + 5 frames, one graph
    table = runner.status_table(work)
    assert "walk_a" in table and "second" in table
    with pytest.raises(StoreError, match=r"several sequences \['second', 'walk_a'\]; choose one with --sequence"):
        runner.export_stage(work, "triangulate")
    written = runner.export_stage(work, "triangulate", sequence="second")
    assert written["keypoints"] == tmp_path / "work" / "results" / "second" / "triangulate" / "keypoints3d.npz"
    assert np.load(written["keypoints"])["body25"].shape == (5, 25, 3)
    from totalcapture.pipeline.report.evaluate import evaluate

    gt = dataset_file.parent / "walk_b" / "gt"
    per_stage = evaluate(work, gt, sequence="second")
    assert per_stage["triangulate"]["frames"] == 5 and per_stage["triangulate"]["body_mm"] < 20
    text, results = runner.run_sweep(
        dataset_file,
        work,
        "triangulate.min_confidence=0.1,0.3",
        until="triangulate",
        scheduler="synchronous",
        progress=False,
    )
    assert results[0].summary.records == []  # 0.1 is the default: cached
    assert results[1].summary.count("triangulate", DONE) == 11 and results[1].summary.count("ingest", DONE) == 0
    assert "0.3" in text


def test_a_store_written_before_stamps_reruns_its_frames_once(sample_seq, tmp_path):
    import zarr

    work = tmp_path / "work"
    assert _run(sample_seq, work, "synchronous", until="triangulate").ok
    (tri,) = _store(work).instances("triangulate")
    root = zarr.open_group(str(work) + "/store.zarr", mode="a")
    del root[f"{tri.path}/_stamp"]  # as an earlier version of the engine wrote it
    r = _run(sample_seq, work, "threads", until="triangulate")
    assert _computed(r) == {"triangulate": list(range(8))}  # ingest kept its stamps: only triangulate reruns
    assert _run(sample_seq, work, "threads", until="triangulate").summary.records == []
