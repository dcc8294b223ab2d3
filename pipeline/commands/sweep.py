"""`totalcapture sweep`: run several values of one parameter, reusing the cached upstream stages."""

from __future__ import annotations

from totalcapture.pipeline.commands.common import EXIT_FAILED_FRAMES, EXIT_OK, add_run_options, load_config


def register(subparsers) -> None:
    p = subparsers.add_parser("sweep", help="run several values of one parameter, reusing cached upstream stages")
    p.add_argument("seq", help="sequence directory or dataset file")
    p.add_argument("--work", required=True)
    p.add_argument("--set", dest="set_", required=True, metavar="STAGE.PARAM=V1,V2,...")
    p.add_argument("--until", help="stop after this stage (default: the last stage the swept section configures)")
    add_run_options(p)
    p.set_defaults(handler=handle)


def handle(args) -> int:
    from totalcapture.pipeline.engine import runner

    table, results = runner.run_sweep(
        args.seq,
        args.work,
        args.set_,
        load_config(args.config, args.model),
        scheduler=args.scheduler,
        workers=args.workers,
        frames=args.frames,
        progress=not args.no_progress,
        until=args.until,
    )
    print(table)
    return EXIT_OK if all(r.ok for r in results) else EXIT_FAILED_FRAMES
