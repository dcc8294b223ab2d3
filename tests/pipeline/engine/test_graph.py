"""Graph builder: wiring checks, stencil and reduction declarations, and the manifest/code agreement."""

import numpy as np
import pytest
from totalcapture.pipeline.engine.graph import Input, RunContext, Stage, WiringError, check_wiring
from totalcapture.pipeline.engine.runner import load_data_manifest, run_pipeline
from totalcapture.pipeline.engine.store import DONE, ArtifactStore, _compressors
from totalcapture.pipeline.stages import STAGES
from totalcapture.schemas.config import PipelineConfig
from totalcapture.schemas.data_manifest import ArrayDecl, DataManifest


def _sizes(ctx, config):
    return {"keypoint": 137}


def centroid(keypoints3d, config):
    """(person, keypoint, xyzc) -> (person, xyz) mean of triangulated keypoints."""
    return {"centroid": np.nanmean(keypoints3d[..., :3], axis=1)}


def smooth(centroid, config):
    """3-frame stencil: mean of the centroid at t-1, t, t+1 (those inside the sequence)."""
    present = [c for c in centroid if c is not None]
    return {"smoothed": np.mean(present, axis=0), "stencil_size": np.asarray([len(present)], dtype=np.int16)}


def mean_over_frames(centroid, config):
    values, done = centroid
    return {"mean_centroid": values[done].mean(axis=0)}


def _decl(dims, dtype="float32"):
    return ArrayDecl(dims=dims, dtype=dtype, chunks=tuple([1] + [-1] * (len(dims) - 1)))


TOY = [
    Stage(
        "centroid",
        centroid,
        {"keypoints3d": Input("triangulate.keypoints3d")},
        ("centroid",),
        "triangulate",
        "1",
        _sizes,
    ),
    Stage(
        "smooth",
        smooth,
        {"centroid": Input("centroid.centroid", offsets=(-1, 0, 1))},
        ("smoothed", "stencil_size"),
        "triangulate",
        "1",
        _sizes,
    ),  # fmt: skip
    Stage(
        "reduce",
        mean_over_frames,
        {"centroid": Input("centroid.centroid")},
        ("mean_centroid",),
        "triangulate",
        "1",
        _sizes,
        kind="reduction",
    ),  # fmt: skip
]


def _toy_manifest() -> DataManifest:
    base = load_data_manifest()
    artifacts = dict(base.artifacts)
    artifacts["centroid"] = {"centroid": _decl(("frame", "person", "xyz"))}
    artifacts["smooth"] = {
        "smoothed": _decl(("frame", "person", "xyz")),
        "stencil_size": _decl(("frame", "person"), "int16"),
    }
    artifacts["reduce"] = {"mean_centroid": _decl(("frame", "person", "xyz"))}
    return DataManifest(artifacts=artifacts)


def test_stencil_and_reduction_are_ordinary_declarations(sample_seq, tmp_path):
    work = str(tmp_path / "work")
    r = run_pipeline(
        sample_seq, work, scheduler="threads", stages=STAGES[:2] + TOY, data_manifest=_toy_manifest(), progress=False
    )
    assert r.ok, [x.error for x in r.summary.failed]
    store = ArtifactStore(work + "/store.zarr", create=False)
    c = store.instances("centroid")[0].read_all("centroid")[:, 0]
    s = store.instances("smooth")[0]
    sm = s.read_all("smoothed")[:, 0]
    np.testing.assert_allclose(sm[1:-1], (c[:-2] + c[1:-1] + c[2:]) / 3, rtol=1e-6)
    np.testing.assert_allclose(sm[0], (c[0] + c[1]) / 2, rtol=1e-6)
    assert s.read_all("stencil_size")[:, 0].tolist() == [2, 3, 3, 3, 3, 3, 3, 2]
    red = store.instances("reduce")[0]
    assert red.status().tolist() == [DONE]
    np.testing.assert_allclose(red.read_all("mean_centroid")[0, 0], c.mean(axis=0), rtol=1e-6)
    again = run_pipeline(
        sample_seq, work, scheduler="threads", stages=STAGES[:2] + TOY, data_manifest=_toy_manifest(), progress=False
    )
    assert again.summary.records == []


def test_stencil_tasks_depend_on_neighbour_frames(sample_seq, tmp_path):
    from totalcapture.pipeline.engine import graph as G
    from totalcapture.pipeline.io.panoptic import discover_sequence

    ctx = RunContext(discover_sequence(sample_seq), str(tmp_path / "store.zarr"))
    plan = G.plan(STAGES[:2] + TOY, PipelineConfig(), ctx, _toy_manifest())
    instances = G.ensure_instances(plan, ArtifactStore(ctx.store_location))
    graph, keys, _ = G.build_graph(plan, instances)
    smooth_key = next(k for k in graph if k.startswith("smooth-") and k.endswith("-4"))
    deps = [d.rsplit("-", 1)[1] for d in graph[smooth_key][2:]]
    assert sorted(deps) == ["3", "4", "5"]
    reduce_key = next(k for k in graph if k.startswith("reduce-"))
    assert len(graph[reduce_key]) - 2 == 8  # the reduction waits for every centroid frame


def test_wiring_errors_name_the_offending_pieces():
    manifest = load_data_manifest()

    def wrong_signature(detections, config):
        return {}

    bad = [STAGES[0], Stage("triangulate", wrong_signature, {"detections2d": Input("ingest.detections2d")},
                            ("keypoints3d", "inlier_views", "reprojection_error"), "triangulate", "1", _sizes)]  # fmt: skip
    with pytest.raises(WiringError, match=r"inputs \['detections2d'\] are not parameters of .*wrong_signature"):
        check_wiring(bad, manifest)
    undeclared = STAGES + [TOY[0]]  # centroid: declared only in the toy manifest
    with pytest.raises(WiringError, match=r"artifact centroid.centroid is not declared in data_manifest.yaml"):
        check_wiring(undeclared, manifest)
    dangling = [
        Stage(
            "centroid",
            centroid,
            {"keypoints3d": Input("nowhere.keypoints3d")},
            ("centroid",),
            "triangulate",
            "1",
            _sizes,
        )
    ]
    with pytest.raises(WiringError, match=r"reads nowhere.keypoints3d, which no stage produces"):
        check_wiring(dangling, _toy_manifest())

    def a(x, config):
        return {}

    m = DataManifest(artifacts={"a": {"x": _decl(("frame",))}, "b": {"y": _decl(("frame",))}})
    cyc = [
        Stage("a", a, {"x": Input("b.y")}, ("x",), "triangulate", "1", _sizes),
        Stage("b", a, {"x": Input("a.x")}, ("y",), "triangulate", "1", _sizes),
    ]
    with pytest.raises(WiringError, match=r"cycle: a -> b -> a"):
        check_wiring(cyc, m)


def test_store_arrays_match_the_manifest(sample_seq, tmp_path):
    """Every array the pipeline writes is declared with the same dims, dtype, chunks and compressor."""
    work = str(tmp_path / "work")
    run_pipeline(sample_seq, work, scheduler="synchronous", frames="0:2", progress=False)
    manifest = load_data_manifest()
    store = ArtifactStore(work + "/store.zarr", create=False)
    seen = set()
    for inst in store.instances():
        for name in inst.array_names():
            decl = manifest.array(inst.stage, name)
            arr = inst.group[name]
            assert tuple(arr.metadata.dimension_names) == decl.dims, name
            assert str(arr.dtype) == decl.dtype, name
            expected_chunks = tuple(s if c == -1 else c for c, s in zip(decl.chunks, arr.shape))
            assert tuple(arr.chunks) == expected_chunks, name
            assert [type(c) for c in arr.compressors] == [type(c) for c in (_compressors(decl.compressor) or ())]
            seen.add(f"{inst.stage}.{name}")
    ran = {inst.stage for inst in store.instances()}
    declared = {f"{s}.{a}" for s, arrays in manifest.artifacts.items() if s in ran for a in arrays}
    assert seen == declared
