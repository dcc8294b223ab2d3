"""`totalcapture evaluate`: per-stage metrics of a run and its report (REPORT/index.html)."""

from __future__ import annotations

from pathlib import Path

from totalcapture.pipeline.commands.common import EXIT_OK


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "evaluate", help="per-stage metrics: accuracy against ground truth, jitter, bones, reprojection"
    )
    p.add_argument("work")
    p.add_argument("--gt", help="a gt/ folder (written by `totalcapture simulate`; default: the sequence's, if any)")
    p.add_argument(
        "--butterworth",
        action="append",
        default=[],
        metavar="STAGE",
        help="also evaluate STAGE's keypoints after a zero-phase 4th-order Butterworth low-pass (repeatable)",
    )
    p.add_argument("--cutoff", type=float, default=6.0, help="Butterworth cut-off, Hz (default 6, as Pose2Sim)")
    p.add_argument("--fps", type=float, help="frame rate (default: the sequence's sequence.yaml / gt / Panoptic fps)")
    p.add_argument("--surface-every", type=int, default=1, help="evaluate surfaces on every n-th frame")
    p.add_argument("--report", help="directory for evaluation.json, plots and index.html (default: WORK/report)")
    p.add_argument("--sequence", help="which sequence of a dataset run (the name `status` lists)")
    p.add_argument(
        "--overlay-frames",
        type=int,
        default=3,
        metavar="K",
        help="the report shows the last fitted mesh over K frames of every camera's image (default 3; 0: none)",
    )
    p.set_defaults(handler=handle)


def handle(args) -> int:
    from totalcapture.pipeline.report.evaluate import evaluate, format_table, write_report

    results = evaluate(
        args.work,
        args.gt,
        surface_every=args.surface_every,
        sequence=args.sequence,
        butterworth=tuple(args.butterworth),
        cutoff_hz=args.cutoff,
        fps=args.fps,
    )
    print(format_table(results))
    report_dir = Path(args.report or Path(args.work) / "report")
    for path in write_report(results, report_dir):
        print(f"wrote {path}")
    from totalcapture.pipeline.report.html import evaluate_index

    print(f"wrote {evaluate_index(args.work, results, report_dir, args.sequence, args.overlay_frames)}")
    return EXIT_OK
