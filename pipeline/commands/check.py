"""`totalcapture check`: scan a sequence directory and report what was found."""

from __future__ import annotations

from totalcapture.pipeline.commands.common import EXIT_OK


def register(subparsers) -> None:
    p = subparsers.add_parser("check", help="scan a sequence directory and report what was found")
    p.add_argument("seq")
    p.set_defaults(handler=handle)


def handle(args) -> int:
    from totalcapture.pipeline.engine import runner

    print(runner.check_sequence(args.seq))
    return EXIT_OK
