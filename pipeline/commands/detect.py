"""`totalcapture detect`: 2D keypoints with MediaPipe Holistic, written as OpenPose JSON under SEQ/openpose/."""

from __future__ import annotations

import sys

from totalcapture.pipeline.commands.common import EXIT_BAD_INPUT, EXIT_FAILED_FRAMES, EXIT_OK


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "detect", help="2D keypoints (body, hands, face) of every person, MediaPipe -> SEQ/openpose/"
    )
    p.add_argument("seq", help="sequence directory with images (hdImgs/) or videos (hdVideos/, videos/)")
    p.add_argument("--cameras", help="comma-separated camera names (default: every camera with images or a video)")
    p.add_argument("--frames", help="frame numbers A:B to detect (B exclusive; default: all)")
    p.add_argument("--overwrite", action="store_true", help="redo frames that already have an OpenPose file")
    p.add_argument("--chunk", type=int, default=0, help="frames per tracking chunk (default 0: the whole camera)")
    p.add_argument("--workers", type=int, default=1, help="cameras detected in parallel processes")
    p.add_argument(
        "--max-people",
        type=int,
        default=8,
        help="people per image (default 8; 1: MediaPipe Holistic's one person per camera)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(handler=handle)


def handle(args) -> int:
    from totalcapture.pipeline.detect.holistic import DetectorMissingError, DetectorSettings, detect_sequence
    from totalcapture.pipeline.engine.runner import parse_frames
    from totalcapture.pipeline.io.panoptic import discover_sequence

    manifest = discover_sequence(args.seq)
    frames = parse_frames(args.frames, manifest.frames)
    cameras = [c.strip() for c in args.cameras.split(",") if c.strip()] if args.cameras else None
    if cameras:
        manifest.rig.subset(cameras)  # unknown names: a KeyError naming the known cameras
    try:
        report = detect_sequence(
            manifest,
            cameras,
            frames,
            DetectorSettings(max_people=args.max_people),
            args.overwrite,
            args.chunk,
            args.workers,
            not args.no_progress,
        )
    except DetectorMissingError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    print(report.summary())
    return EXIT_OK if not report.failures else EXIT_FAILED_FRAMES
