"""Graph builder: wiring checks, task dependencies along stencils and reductions, stored arrays as declared.

Values of every declaration kind, under every runner, are in test_wiring.py."""

import dataclasses

import engine_toys
import pytest
from engine_toys import centroid, decl
from totalcapture.pipeline.engine.graph import Input, RunContext, Stage, WiringError, check_wiring
from totalcapture.pipeline.engine.runner import run_pipeline
from totalcapture.pipeline.engine.store import ArtifactStore, _compressors
from totalcapture.pipeline.stages import STAGES
from totalcapture.schemas.config import PipelineConfig


def _sizes(ctx, config):
    return {"keypoint": 137}


TOY = engine_toys.TOY


def test_stencil_tasks_depend_on_neighbour_frames(sample_seq, tmp_path):
    from totalcapture.pipeline.engine import graph as G
    from totalcapture.pipeline.io.panoptic import discover_sequence

    ctx = RunContext(discover_sequence(sample_seq), str(tmp_path / "store.zarr"))
    plan = G.plan(STAGES[:4] + TOY, PipelineConfig(), ctx)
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
    def wrong_signature(detections, config):
        return {}

    bad = [
        *STAGES[:2],
        Stage(
            "triangulate",
            wrong_signature,
            {"detections2d": Input("ingest.detections2d")},
            STAGES[3].outputs,
            "triangulate",
            "1",
            _sizes,
        ),
    ]
    with pytest.raises(WiringError, match=r"inputs \['detections2d'\] are not parameters of .*wrong_signature"):
        check_wiring(bad)
    undeclared = STAGES + [dataclasses.replace(TOY[0], outputs=("centroid",))]  # names without declarations
    with pytest.raises(WiringError, match=r"stage 'centroid': outputs must map names to output\(...\) declarations"):
        check_wiring(undeclared)
    dangling = [
        Stage(
            "centroid",
            centroid,
            {"keypoints3d": Input("nowhere.keypoints3d")},
            {"centroid": decl(("frame", "person", "xyz"))},
            "triangulate",
            "1",
            _sizes,
        )
    ]
    with pytest.raises(WiringError, match=r"reads nowhere.keypoints3d, which no stage produces"):
        check_wiring(dangling)

    def a(x, config):
        return {}

    cyc = [
        Stage("a", a, {"x": Input("b.y")}, {"x": decl(("frame",))}, "triangulate", "1", _sizes),
        Stage("b", a, {"x": Input("a.x")}, {"y": decl(("frame",))}, "triangulate", "1", _sizes),
    ]
    with pytest.raises(WiringError, match=r"cycle: a -> b -> a"):
        check_wiring(cyc)


def test_store_arrays_match_the_declarations(sample_seq, tmp_path):
    """Every array the pipeline writes is as its stage declares it: dims, dtype, chunks and compressor."""
    work = str(tmp_path / "work")
    run_pipeline(sample_seq, work, scheduler="synchronous", frames="0:2", progress=False)
    declared_by = {s.name: s.outputs for s in STAGES}
    store = ArtifactStore(work + "/store.zarr", create=False)
    seen = set()
    for inst in store.instances():
        for name in inst.array_names():
            decl = declared_by[inst.stage][name]
            arr = inst.group[name]
            assert tuple(arr.metadata.dimension_names) == decl.dims, name
            assert str(arr.dtype) == decl.dtype, name
            expected_chunks = tuple(s if c == -1 else c for c, s in zip(decl.chunks, arr.shape))
            assert tuple(arr.chunks) == expected_chunks, name
            assert [type(c) for c in arr.compressors] == [type(c) for c in (_compressors(decl.compressor) or ())]
            seen.add(f"{inst.stage}.{name}")
    ran = {inst.stage for inst in store.instances()}
    derived = {f"{s.name}.{a}" for s in STAGES for a in s.derived}  # recomputed when read unless asked for
    declared = {f"{s}.{a}" for s, arrays in declared_by.items() if s in ran for a in arrays}
    assert seen == declared - derived and derived & declared


def test_frame_affinity_places_dependent_tasks_by_their_frames(sample_seq, tmp_path):
    """Stretches of frames go to one worker each; root tasks and reductions are left to the scheduler."""
    from totalcapture.pipeline.engine import graph as G
    from totalcapture.pipeline.engine.scheduling import _with_affinity
    from totalcapture.pipeline.io.panoptic import discover_sequence

    ctx = RunContext(discover_sequence(sample_seq), str(tmp_path / "store.zarr"))
    plan = G.plan(STAGES[:4] + TOY, PipelineConfig(), ctx)
    instances = G.ensure_instances(plan, ArtifactStore(ctx.store_location))
    graph, keys, _ = G.build_graph(plan, instances)
    affinity = G.frame_affinity(graph)
    roots = [k for k in keys if len(graph[k]) == 3]
    assert roots and not any(k in affinity for k in roots)  # e.g. ingest: queued on the scheduler
    assert not any(k.startswith(("reduce-", "dataset_mean-")) for k in affinity)
    smooth = {int(k.rsplit("-", 1)[1]): affinity[k] for k in affinity if k.startswith("smooth-")}
    assert sorted(smooth) == list(range(8))
    assert [smooth[f] for f in range(8)] == [f / 8 for f in range(8)]  # rank of the first frame among 8
    hlg = _with_affinity(graph, affinity, ["tcp://a:1", "tcp://b:2"])
    layers = dict(hlg.layers)
    assert set(layers) == {"worker-0", "worker-1", "unplaced"}
    assert layers["worker-0"].annotations == {"workers": ["tcp://a:1"], "allow_other_workers": True}
    assert {k for k in layers["worker-0"] if k.startswith("smooth-")} == {
        k for k in affinity if k.startswith("smooth-") and int(k.rsplit("-", 1)[1]) < 4
    }
    assert set().union(*(set(layer) for layer in layers.values())) == set(graph)  # every task once
    assert sum(len(layer) for layer in layers.values()) == len(graph)
