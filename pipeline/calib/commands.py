"""`totalcapture calib compute` and `calib sync`: `register(calib_subparsers)` adds both sub-parsers, each with its
handler (`handler(args) -> exit code`). Heavy imports happen inside the handlers."""

from __future__ import annotations

import argparse
from pathlib import Path

EXIT_OK, EXIT_BAD_INPUT = 0, 2


def _corners(text: str) -> tuple[int, int]:
    try:
        a, b = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected COLSxROWS, e.g. 4x7") from None
    if a < 2 or b < 2:
        raise argparse.ArgumentTypeError(f"{text!r}: at least 2x2")
    return a, b


def _board_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--board",
        choices=("checkerboard", "charuco"),
        default="checkerboard",
        help="the board in calibration/intrinsics/<camera>/ and extrinsics/<camera>/ (default checkerboard)",
    )
    p.add_argument(
        "--corners",
        type=_corners,
        default=(4, 7),
        help="checkerboard inner corners, or ChArUco squares, COLSxROWS (default 4x7)",
    )
    p.add_argument("--square-mm", type=float, default=60.0, help="square side, millimetres (default 60)")
    p.add_argument("--marker-mm", type=float, default=None, help="ChArUco marker side, mm (default 0.75 x square)")
    p.add_argument("--aruco-dict", default="DICT_4X4_50", help="ChArUco dictionary (default DICT_4X4_50)")
    p.add_argument("--every", type=int, default=10, help="from a board video, try every N-th frame (default 10)")
    p.add_argument("--k3", action="store_true", help="also estimate the k3 distortion coefficient")
    p.add_argument(
        "--intrinsics",
        type=Path,
        default=None,
        help="a calibration whose intrinsics to reuse for cameras without board views",
    )


def register(calib_subparsers) -> None:
    """Add `compute` and `sync` to the `calib` group's sub-parsers."""
    p = calib_subparsers.add_parser(
        "compute", help="calibrate the rig: intrinsics from a board, camera poses from the people -> Calib.toml"
    )
    p.add_argument("seq", help="sequence folder (detections in openpose/, board views in calibration/intrinsics/)")
    _board_options(p)
    p.add_argument(
        "--person-height-m",
        type=float,
        default=None,
        help="the person's height (metres): sets the scale (default: a population prior)",
    )
    p.add_argument(
        "--sync",
        choices=("auto", "always", "never"),
        default="auto",
        help="run `calib sync` first: auto (when sequence.yaml declares no video_offsets), always, never",
    )
    p.add_argument(
        "--world-moment",
        default=None,
        help="with views in calibration/extrinsics/ and no person: the moment (file name or number) "
        "whose board is the floor (default: the first seen by the most cameras)",
    )
    p.add_argument("--force", action="store_true", help="replace an existing calibration/Calib.toml (kept beside)")
    p.add_argument(
        "--no-detect",
        action="store_true",
        help="do not run the built-in detector on cameras with videos or images but no detections",
    )
    p.set_defaults(handler=handle_compute)

    s = calib_subparsers.add_parser(
        "sync", help="frame offsets of the cameras from the people's motion -> video_offsets in sequence.yaml"
    )
    s.add_argument("seq", help="sequence folder (detections in openpose/)")
    _board_options(s)
    s.add_argument("--max-offset", type=int, default=60, help="largest offset tried, frames (default 60)")
    s.add_argument("--window", type=int, default=0, help="also estimate in windows of N frames (drift report)")
    s.add_argument("--dry-run", action="store_true", help="report the offsets, write nothing")
    s.set_defaults(handler=handle_sync)


def _board(args):
    from totalcapture.schemas.calibration import BoardConfig

    return BoardConfig(
        kind=args.board,
        corners=tuple(args.corners),
        square_mm=args.square_mm,
        marker_mm=args.marker_mm,
        aruco_dict=args.aruco_dict,
        video_every=args.every,
        k3=args.k3,
    )


def _fail(exc) -> int:
    import sys

    print(f"error: {exc}", file=sys.stderr)
    return EXIT_BAD_INPUT


def handle_compute(args) -> int:
    from pydantic import ValidationError
    from totalcapture.pipeline.calib.compute import ComputeOptions, compute_calibration
    from totalcapture.pipeline.engine.errors import InputError
    from totalcapture.schemas.calibration import BoardExtrinsicsConfig, WorldConfig

    try:
        opts = ComputeOptions(
            board=_board(args),
            world=WorldConfig(person_height_m=args.person_height_m),
            board_extrinsics=BoardExtrinsicsConfig(world_moment=args.world_moment),
            intrinsics=args.intrinsics,
            force=args.force,
            synchronize=args.sync,
            detect=not args.no_detect,
        )
        s = compute_calibration(args.seq, opts)
    except (InputError, ValidationError) as exc:
        return _fail(exc)
    if "detect" in s:
        d = s["detect"]
        print(f"detected {', '.join(d['cameras'])} first: {d['written']} OpenPose files, {d['failures']} failed")
    print(f"wrote {s['calibration']}" + (f" (previous kept as {s['previous']})" if s["previous"] else ""))
    if "sync" in s and s["sync"].get("changed"):
        print(f"synchronized first: video_offsets {s['sync']['video_offsets']} written to sequence.yaml")
    w = s["world"]
    measured = f"; the person measures {w['stature_measured_m']:.2f} m" if "stature_measured_m" in w else ""
    floor = "the board of moment " + w["reference_moment"] if w["floor_from"] == "board" else "the " + w["floor_from"]
    print(f"scale from {w['scale_source'].replace('_', ' ')}{measured}; floor from {floor.replace('_', ' ')}")
    if "note" in w:
        print(f"note: {w['note']}")
    print(f"camera poses from {s['extrinsics_from'].replace('+', ' and ')}")
    for n in s.get("notes", []):
        print(f"note: {n}")
    for c, e in s["cameras"].items():
        over = (
            f"{e['observations_used']} keypoints in {e['frames_used']} frames"
            if "frames_used" in e
            else f"{e['observations_used']} board corners in {e['board_views_used']} views"
        )
        line = f"  {c}: reprojection median {e['reprojection_median_px']:.2f} px over {over}"
        if "board_views_used" in e and "frames_used" in e:
            line += f", board {e['board_views_used']} views ({e['board_reprojection_median_px']:.2f} px)"
        print(line + f"; intrinsics from {e['intrinsics_from']}")
    for w in s.get("warnings", []):
        print(f"warning: {w}")
    print(f"report: {s['report']} ({s['seconds']['total']:.1f} s)")
    return EXIT_OK


def handle_sync(args) -> int:
    from pydantic import ValidationError
    from totalcapture.pipeline.calib.sync import sync_sequence
    from totalcapture.pipeline.engine.errors import InputError
    from totalcapture.schemas.calibration import SyncConfig

    try:
        cfg = SyncConfig(max_offset=args.max_offset, window=args.window)
        s = sync_sequence(args.seq, cfg, _board(args), args.intrinsics, write=not args.dry_run)
    except (InputError, ValidationError) as exc:
        return _fail(exc)
    verb = "would write" if args.dry_run else "wrote"
    print(f"{verb} video_offsets {s['video_offsets']} to {Path(args.seq) / 'sequence.yaml'}")
    for c, e in s["cameras"].items():
        line = f"  {c}: {e['offset_frames']:+d} frames (sub-frame {e['subframe']:+.2f}) against {s['reference']}"
        if "drift" in e:
            line += f"; {e['drift']}"
        if "ambiguous" in e:
            line += f"; {e['ambiguous']}"
        print(line)
    if s.get("renumbered_detections"):
        print(
            f"renumbered the detections of {', '.join(s['renumbered_detections'])} (originals in openpose_before_sync/)"
        )
    if "note" in s:
        print(f"note: {s['note']}")
    return EXIT_OK


__all__ = ["handle_compute", "handle_sync", "register"]
