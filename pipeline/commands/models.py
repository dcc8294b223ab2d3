"""`totalcapture models build|show`: the bundled body models (`pipeline.build`)."""

from __future__ import annotations

from totalcapture import ASSETS_DIR, resource_path


def register(subparsers) -> None:
    p = subparsers.add_parser("models", help="bundled body models")
    msub = p.add_subparsers(dest="models_command", required=True)
    mb = msub.add_parser("build", help="rebuild assets/ from the Anny body model (needs the [anny] extra)")
    mb.add_argument("--out", default=str(resource_path(ASSETS_DIR)))
    mb.set_defaults(handler=handle_build)
    ms = msub.add_parser("show", help="render a contact sheet of a model")
    ms.add_argument("--model", default="frankenstein")
    ms.add_argument("--out", required=True)
    ms.set_defaults(handler=handle_show)


def handle_build(args) -> int:
    try:
        from totalcapture.pipeline.build.anny_export import models_build_main
    except ImportError as exc:
        raise ValueError(f"`models build` needs the optional [anny] extra (pip install -e '.[anny]'): {exc}") from exc
    return models_build_main(args.out)


def handle_show(args) -> int:
    from totalcapture.pipeline.build.model_show import models_show_main

    return models_show_main(args.model, args.out)
