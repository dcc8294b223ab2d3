"""`totalcapture status`: what a work directory holds, per stage instance."""

from __future__ import annotations

from totalcapture.pipeline.commands.common import EXIT_OK


def register(subparsers) -> None:
    p = subparsers.add_parser("status", help="per stage instance: key, frames done / failed / missing")
    p.add_argument("work")
    p.set_defaults(handler=handle)


def handle(args) -> int:
    from totalcapture.pipeline.engine import runner

    print(runner.status_table(args.work))
    return EXIT_OK
