"""`totalcapture verify`: check (and with --repair, mend) the stored chunks and the locks of a work directory."""

from __future__ import annotations

from totalcapture.pipeline.commands.common import EXIT_FAILED_FRAMES, EXIT_OK


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "verify", help="check every stored chunk (checksums) and the locks; --repair to recompute"
    )
    p.add_argument("work")
    p.add_argument("--repair", action="store_true", help="mark corrupt frames for recomputation, clear stale locks")
    p.set_defaults(handler=handle)


def handle(args) -> int:
    from totalcapture.pipeline.engine import runner

    report, bad = runner.verify_store(args.work, args.repair)
    print(report)
    return EXIT_OK if not bad or args.repair else EXIT_FAILED_FRAMES
