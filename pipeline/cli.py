"""The `totalcapture` command line: the top-level parser, and `main`, which runs the chosen command's handler.

Each command lives in its own module, which registers its sub-parser and handler (`register(subparsers)`, see
`totalcapture.pipeline.commands`); `COMMANDS` lists them in the order of `totalcapture --help`.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from importlib.metadata import PackageNotFoundError, version

from totalcapture.pipeline.commands import (
    adam,
    calib,
    check,
    config,
    demo,
    detect,
    evaluate,
    export,
    models,
    run,
    sim,
    stages,
    status,
    sweep,
    verify,
)
from totalcapture.pipeline.commands.common import EXIT_BAD_INPUT, EXIT_FAILED_FRAMES, EXIT_OK, load_config
from totalcapture.pipeline.engine.errors import InputError, StoreError
from totalcapture.pipeline.report import benchmark_suite

log = logging.getLogger("totalcapture")
_load_config = load_config  # the name the tests import

COMMANDS = (
    run.register,
    stages.register,
    status.register,
    verify.register,
    sweep.register,
    config.register,
    export.register,
    evaluate.register,
    check.register,
    detect.register,
    calib.register,
    demo.register,
    sim.register,  # sample, simulate-crowd, simulate, simulate-dataset
    benchmark_suite.register,
    adam.register,
    models.register,
)
"""The `register(subparsers)` of every command, in the order of `totalcapture --help`."""


def _version() -> str:
    try:
        return version("totalcapture")
    except PackageNotFoundError:
        return "0+unknown"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="totalcapture",
        description="Markerless capture of body, hands and face from a calibrated multiview rig.",
    )
    parser.add_argument("--version", action="version", version=f"totalcapture {_version()}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    subparsers = parser.add_subparsers(dest="command", required=True)
    for register in COMMANDS:
        register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from totalcapture.pipeline import logs

    logs.configure(args.verbose)  # before the handlers' heavy imports: native loggers quiet unless -v
    try:
        return args.handler(args)
    except (InputError, StoreError, ValueError, FileNotFoundError, ConnectionError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("interrupted; finished frames are kept, rerun the same command to resume", file=sys.stderr)
        return 130


__all__ = ["COMMANDS", "EXIT_BAD_INPUT", "EXIT_FAILED_FRAMES", "EXIT_OK", "build_parser", "main"]

if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    sys.exit(main())
