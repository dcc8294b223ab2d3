"""`totalcapture config`: print, validate or describe the pipeline config."""

from __future__ import annotations

import json

from totalcapture.pipeline.commands.common import EXIT_OK


def register(subparsers) -> None:
    p = subparsers.add_parser("config", help="print, validate or describe the pipeline config")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--defaults", action="store_true", help="print the full default config as YAML")
    g.add_argument("--validate", metavar="CFG.yaml", help="check a config file")
    g.add_argument("--schema", action="store_true", help="print the JSON schema of the config")
    p.set_defaults(handler=handle)


def handle(args) -> int:
    from totalcapture.schemas.config import PipelineConfig

    if args.defaults:
        print(PipelineConfig().to_yaml(), end="")
    elif args.schema:
        print(json.dumps(PipelineConfig.model_json_schema(), indent=1))
    else:
        PipelineConfig.from_yaml(args.validate)
        print(f"{args.validate}: valid")
    return EXIT_OK
