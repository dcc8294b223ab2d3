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
    p.add_argument("--overlay-frames", type=int, default=3, metavar="K",
                   help="the report shows the last fitted mesh over K frames of every camera's image (default 3; "
                   "0: none)")  # fmt: skip
    p.set_defaults(handler=handle)


def handle(args) -> int:
    from totalcapture.pipeline.report.evaluate import evaluate, format_table, write_report

    results = evaluate(args.work, args.gt, surface_every=args.surface_every, sequence=args.sequence,
                       butterworth=tuple(args.butterworth), cutoff_hz=args.cutoff, fps=args.fps)  # fmt: skip
    print(format_table(results))
    report_dir = Path(args.report or Path(args.work) / "report")
    for path in write_report(results, report_dir):
        print(f"wrote {path}")
    print(f"wrote {_evaluate_index(args, results, report_dir)}")
    return EXIT_OK


def _evaluate_index(args, results: dict, report_dir: Path) -> Path:
    """`evaluate`'s REPORT/index.html: the tables and plots, and the last fitted stage's mesh over `--overlay-frames`
    frames of every camera's images (one sheet per camera), when the run has one. (The demo's report adds two
    cameras at full size with the silhouette IoU of every frame, `write_overlays`: a minute on the demo sample.)"""
    from totalcapture.pipeline.engine.runner import status_table
    from totalcapture.pipeline.report.camera_sheets import mesh_stage, write_camera_sheets
    from totalcapture.pipeline.report.evaluate import STAGE_ORDER
    from totalcapture.pipeline.report.overlays import write_index

    stage = mesh_stage(args.work, STAGE_ORDER, args.sequence)
    sheets = {}
    if stage is not None and args.overlay_frames > 0:
        sheets = write_camera_sheets(args.work, None, stage, report_dir, args.overlay_frames, sequence=args.sequence)
        for cam, why in sheets.get("skipped", {}).items():
            print(f"camera sheets: {cam} skipped ({why})")
    return write_index(report_dir, results, {}, status_table(args.work), sheets=sheets)
