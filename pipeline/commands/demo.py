"""`totalcapture demo`: write the built-in sample and run the whole pipeline on it (`pipeline.demo`)."""

from __future__ import annotations

from totalcapture.pipeline.commands.common import add_run_options, load_config


def register(subparsers) -> None:
    p = subparsers.add_parser("demo", help="write the built-in sample and run the whole pipeline on it")
    p.add_argument("--work", default="demo_work", help="work directory (default: ./demo_work)")
    add_run_options(p)
    p.set_defaults(handler=handle)


def handle(args) -> int:
    from totalcapture.pipeline.demo import run_demo

    return run_demo(
        args.work, load_config(args.config, args.model), args.scheduler, args.workers, args.frames, not args.no_progress
    )
