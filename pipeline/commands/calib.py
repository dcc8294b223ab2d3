"""`totalcapture calib ...`: camera calibrations.

The group's subcommands are registered by the functions of `SUBCOMMANDS`, in the order of `calib --help`; each has
the protocol of a command module's `register` (see `totalcapture.pipeline.commands`), called with the group's
sub-parsers. A module with more calibration commands (its `register(calib_subparsers)` adding, say, `compute` and
`sync`) is one more entry of the list, imported at the top of this module; that module should import its heavy
dependencies inside its handlers, as the others do, or `totalcapture --help` waits for them.
"""

from __future__ import annotations

from totalcapture.pipeline.calib.commands import register as register_compute_and_sync
from totalcapture.pipeline.commands.common import EXIT_OK


def register_convert(calib_subparsers) -> None:
    """`calib convert`."""
    cc = calib_subparsers.add_parser(
        "convert", help="convert between Panoptic JSON, Pose2Sim/anipose TOML, EasyMocap, OpenCV YAML"
    )
    cc.add_argument("src", help="calibration file, or folder (EasyMocap intri.yml + extri.yml, OpenCV <cam>.yml)")
    cc.add_argument("dst", help="output file (.json, .toml) or folder (easymocap, opencv)")
    cc.add_argument("--from", dest="src_format", choices=("panoptic", "toml", "easymocap", "opencv"))
    cc.add_argument("--to", dest="dst_format", choices=("panoptic", "toml", "easymocap", "opencv"))
    cc.add_argument("--from-units", choices=("m", "cm", "mm"), help="length unit of SRC (default: the format's)")
    cc.add_argument("--to-units", choices=("m", "cm", "mm"), help="length unit of DST (default: the format's)")
    cc.set_defaults(handler=handle_convert)


def handle_convert(args) -> int:
    from totalcapture.pipeline.io.calibration_formats import convert_calibration

    for path in convert_calibration(
        args.src, args.dst, args.src_format, args.dst_format, args.from_units, args.to_units
    ):
        print(f"wrote {path}")
    return EXIT_OK


SUBCOMMANDS = [register_compute_and_sync, register_convert]
"""The `register(calib_subparsers)` functions of the `calib` subcommands, in help order."""


def register(subparsers) -> None:
    p = subparsers.add_parser("calib", help="camera calibrations")
    calib_subparsers = p.add_subparsers(dest="calib_command", required=True)
    for register_subcommands in SUBCOMMANDS:
        register_subcommands(calib_subparsers)
