"""Graph builder: wiring checks, task dependencies along stencils and reductions, the manifest/code agreement.

Values of every declaration kind, under every runner, are in test_wiring.py."""

import engine_toys
import pytest
from engine_toys import centroid, decl, toy_manifest
from totalcapture.pipeline.engine.graph import Input, RunContext, Stage, WiringError, check_wiring
from totalcapture.pipeline.engine.runner import load_data_manifest, run_pipeline
from totalcapture.pipeline.engine.store import ArtifactStore, _compressors
from totalcapture.pipeline.stages import STAGES
from totalcapture.schemas.config import PipelineConfig
from totalcapture.schemas.data_manifest import DataManifest


def _sizes(ctx, config):
    return {"keypoint": 137}


TOY = engine_toys.TOY
_toy_manifest = toy_manifest
_decl = decl


def test_stencil_tasks_depend_on_neighbour_frames(sample_seq, tmp_path):
    from totalcapture.pipeline.engine import graph as G
    from totalcapture.pipeline.io.panoptic import discover_sequence

    ctx = RunContext(discover_sequence(sample_seq), str(tmp_path / "store.zarr"))
    plan = G.plan(STAGES[:4] + TOY, PipelineConfig(), ctx, _toy_manifest())
    instances = G.ensure_instances(plan, ArtifactStore(ctx.store_location))
    graph, keys, _ = G.build_graph(plan, instances)
    smooth_key = next(k for k in graph if k.startswith("smooth-") and k.endswith("-4"))
    deps = [d.rsplit("-", 1)[1] for d in graph[smooth_key][3:]]  # (run_task, spec, plan key, *deps)
    assert sorted(deps) == ["3", "4", "5"]
    reduce_key = next(k for k in graph if k.startswith("reduce-"))
    assert len(graph[reduce_key]) - 3 == 8  # the reduction waits for every centroid frame
    centred_key = next(k for k in graph if k.startswith("centred-") and k.endswith("-2"))
    assert reduce_key in graph[centred_key][3:]  # a broadcast input waits for the reduction
    dataset_key = next(k for k in graph if k.startswith("dataset_mean-"))
    assert len(graph[dataset_key]) - 3 == 8


def test_wiring_errors_name_the_offending_pieces():
    manifest = load_data_manifest()

    def wrong_signature(detections, config):
        return {}

    bad = [*STAGES[:2], Stage("triangulate", wrong_signature, {"detections2d": Input("ingest.detections2d")},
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
    derived = {f"{s.name}.{a}" for s in STAGES for a in s.derived}  # recomputed when read unless asked for
    declared = {f"{s}.{a}" for s, arrays in manifest.artifacts.items() if s in ran for a in arrays}
    assert seen == declared - derived and derived & declared
