"""What `run`'s delivery check costs (issue 29): before computing, `run` checks the finished frames it delivers (the
`--until` stage's requested frames) cheaply — every chunk file exists, is long enough and matches its CRC-32C,
nothing decompressed (`runner.check_delivery`, `Instance.check_chunks`) — and recomputes damaged ones.

Run: `.venv/bin/python benchmarks/bench_delivery_check.py [--frames 2000] [--views 8] [--repeats 5]`. Writes
`benchmarks/results/delivery_check.json` and prints the figures. The case is `benchmarks/bench_scale.py`'s:
`write_sample` (a stick figure's OpenPose JSON, `--frames` x `--views`, 960x540), run through `triangulate` once
(scheduler `synchronous`, the default blocks of 64 frames). Then, on the finished store, best of `--repeats`:

- ``check_s``: `check_delivery` alone on the plan of `run --until triangulate` (all frames delivered, none
  scheduled): the files read, their bytes;
- ``decode_s``: for comparison, `Instance.verify` (what `verify` does: decode every chunk) on the same frames;
- ``rerun_s`` / ``rerun_without_check_s``: the whole `run_pipeline(until="triangulate")` of the finished
  sequence (plan, stamps of every frame, nothing to compute), with the check and with it switched off
  (`check_delivery` patched to return nothing); ``added_s`` is their difference.
"""

from __future__ import annotations

import argparse
import platform
import tempfile
import time
from pathlib import Path

import _prologue  # noqa: F401  (BLAS and OpenMP threads = 1, before numpy loads)
from _results import write_result

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results" / "delivery_check.json"


def _best(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=2000)
    ap.add_argument("--views", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", default=str(RESULTS))
    args = ap.parse_args()

    from totalcapture.pipeline.engine import graph as G
    from totalcapture.pipeline.engine import runner
    from totalcapture.pipeline.engine.store import DONE, ArtifactStore
    from totalcapture.pipeline.sim.stick_sample import write_sample
    from totalcapture.pipeline.stages import STAGES
    from totalcapture.schemas.config import PipelineConfig

    with tempfile.TemporaryDirectory(prefix="bench_delivery_") as tmp:
        tmp = Path(tmp)
        seq = write_sample(tmp / "seq", n_frames=args.frames, n_views=args.views, width=960, height=540)
        work = tmp / "work"
        t = time.perf_counter()
        first = runner.run_pipeline(seq, str(work), scheduler="synchronous", until="triangulate", progress=False)
        first_s = time.perf_counter() - t
        assert first.ok
        location = runner.store_location(str(work))
        store = ArtifactStore(location)
        contexts = runner.load_sequences(seq, location)
        plan = G.plan(STAGES, PipelineConfig(), contexts, "triangulate")
        instances = G.ensure_instances(plan, store)
        graph, keys, _ = G.build_graph(plan, instances)
        assert not keys
        (delivered,) = runner.delivered_instances(plan)
        inst = instances[(delivered.name, delivered.sequence)]
        arrays = inst.array_names()
        files = nbytes = 0
        for name in inst.array_names():
            for p in (work / "store.zarr" / inst.path / name / "c").rglob("*"):
                if p.is_file():
                    files, nbytes = files + 1, nbytes + p.stat().st_size
        check_s = _best(lambda: runner.check_delivery(plan, instances, graph, keys), args.repeats)
        done = (inst.status() == DONE).nonzero()[0]
        decode_s = _best(lambda: inst.verify(done, inst.array_names()), max(1, args.repeats // 2))

        def rerun():
            r = runner.run_pipeline(seq, str(work), scheduler="synchronous", until="triangulate", progress=False)
            assert r.ok and not r.summary.records

        rerun_s = _best(rerun, args.repeats)
        original = runner.check_delivery
        runner.check_delivery = lambda *a, **k: []
        try:
            rerun_without_s = _best(rerun, args.repeats)
        finally:
            runner.check_delivery = original
    result = {
        "frames": args.frames,
        "views": args.views,
        "delivered_stage": delivered.name,
        "delivered_arrays": arrays,
        "block": inst.block,
        "chunk_files": files,
        "chunk_mb": nbytes / 1e6,
        "first_run_s": first_s,
        "check_s": check_s,
        "check_ms_per_frame": 1000 * check_s / args.frames,
        "decode_s": decode_s,
        "rerun_s": rerun_s,
        "rerun_without_check_s": rerun_without_s,
        "added_s": rerun_s - rerun_without_s,
        "added_fraction_of_rerun": (rerun_s - rerun_without_s) / rerun_without_s,
        "repeats": args.repeats,
        "machine": f"{platform.machine()}, {platform.python_version()}",
    }
    write_result(result, args.out, echo=True)


if __name__ == "__main__":
    main()
