"""The `totalcapture` subcommands: one module per command (the four simulators share `sim`).

The protocol: a command module's `register(subparsers)` adds its sub-parser(s) with `subparsers.add_parser(...)`,
their arguments, and `p.set_defaults(handler=...)`, a callable `handler(args) -> int` (the exit code, see
`common.EXIT_OK` ...). `totalcapture.pipeline.cli.build_parser` calls the `register` functions of its `COMMANDS`
list in order (the order of `totalcapture --help`) and `cli.main` calls `args.handler(args)`. A command with
subcommands (`calib`, `adam`, `models`) sets the handler on each of them. The heavy modules (the runner, open3d,
dask, mediapipe) are imported inside the handlers, so that building the parser, and `totalcapture --help`, stays
fast; no command module imports `cli`. Options that several commands share live in `common`.
"""
