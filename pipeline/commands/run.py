"""`totalcapture run`: run the pipeline on a sequence or dataset."""

from __future__ import annotations

from totalcapture.pipeline.commands.common import EXIT_FAILED_FRAMES, EXIT_OK, add_run_options, load_config


def register(subparsers) -> None:
    p = subparsers.add_parser("run", help="run the pipeline on a sequence (resumes; reuses cached stages)")
    p.add_argument(
        "seq", help="sequence directory (Panoptic layout), or a dataset file DATASET.yaml (sequences: [...])"
    )
    p.add_argument("--work", required=True, help="work directory (or fsspec URL) holding store.zarr")
    p.add_argument("--until", help="stop after this stage (and what it needs)")
    add_run_options(p)
    p.set_defaults(handler=handle)


def handle(args) -> int:
    from totalcapture.pipeline.engine import runner

    result = runner.run_pipeline(
        args.seq,
        args.work,
        load_config(args.config, args.model),
        args.scheduler,
        args.workers,
        args.frames,
        args.until,
        progress=not args.no_progress,
    )
    print(runner.format_summary(result))
    return EXIT_OK if result.ok else EXIT_FAILED_FRAMES
