"""`totalcapture stages`: the stage table (and the `artifacts` of data_manifest.yaml made from it)."""

from __future__ import annotations

import json
from pathlib import Path

from totalcapture import DATA_MANIFEST, resource_path
from totalcapture.pipeline.commands.common import EXIT_OK


def register(subparsers) -> None:
    p = subparsers.add_parser("stages", help="the stage table: kind, inputs, outputs with dims, config section, block")
    p.add_argument("--json", action="store_true", help="as JSON")
    p.add_argument(
        "--write-manifest",
        nargs="?",
        const=str(resource_path(DATA_MANIFEST)),
        metavar="PATH",
        help="regenerate the `artifacts` of data_manifest.yaml from the table (default: the package's)",
    )
    p.set_defaults(handler=handle)


def handle(args) -> int:
    from totalcapture.pipeline.stages import STAGES
    from totalcapture.pipeline.stages.catalog import format_table, table_rows, write_manifest

    if args.write_manifest:
        path = Path(args.write_manifest)
        print(f"{'wrote' if write_manifest(STAGES, path) else 'unchanged:'} {path}")
        return EXIT_OK
    rows = table_rows(STAGES)
    print(json.dumps(rows, indent=1) if args.json else format_table(rows), end="\n" if args.json else "")
    return EXIT_OK
