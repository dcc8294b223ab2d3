"""`totalcapture demo`: simulate the built-in sample (cached), run the whole pipeline, evaluate, write a report."""

from __future__ import annotations

from pathlib import Path

from totalcapture.pipeline.engine import runner
from totalcapture.pipeline.io import layout
from totalcapture.pipeline.stages import KEYPOINT_STAGES

DEMO_SIMULATION = {"frames": 60, "views": 16, "eval_views": 5, "width": 960, "height": 540, "seed": 0}


def ensure_sample(work_dir: Path, scheduler: str, workers: int | None, progress: bool, **overrides) -> Path:
    """The simulated sample under WORK/sample, re-simulated only when its options changed."""
    from totalcapture.pipeline.sim.simulate import simulate, simulation_is_current
    from totalcapture.schemas.simulation import SimulationConfig

    config = SimulationConfig(**{**DEMO_SIMULATION, **overrides})
    seq = work_dir / "sample"
    if simulation_is_current(seq, config):
        return seq
    print(f"simulating the built-in sample into {seq} (once; cached afterwards)")
    return simulate(seq, config, scheduler=scheduler, workers=workers, progress=progress)


def run_demo(work: str, config, scheduler: str, workers: int | None, frames: str | None, progress: bool) -> int:
    from totalcapture.pipeline.report.camera_sheets import write_camera_sheets
    from totalcapture.pipeline.report.evaluate import evaluate, format_table, write_report
    from totalcapture.pipeline.report.overlays import write_index, write_overlays

    work_dir = Path(work)
    seq = ensure_sample(work_dir, scheduler, workers, progress)
    print(f"built-in sample: {runner.check_sequence(seq)}")
    result = runner.run_pipeline(seq, str(work_dir), config, scheduler, workers, frames, progress=progress)
    summary = runner.format_summary(result)
    print(summary)
    # the last stage with meshes and keypoints (joint_uncertainty, after flow_3, annotates it)
    last = [s for s in result.plan.stage_names if s in KEYPOINT_STAGES][-1]
    for kind, path in runner.export_stage(str(work_dir), last, mesh_format="ply,glb", force=True).items():
        print(f"exported {kind}: {path}")
    report_dir = work_dir / "report"
    # the Butterworth row is what a Pose2Sim user would apply to the last per-frame fit instead of the flow passes
    evaluation = evaluate(str(work_dir), layout.gt_dir(seq), surface_every=5, butterworth=("fit_icp_2",))
    print("accuracy against the simulator's ground truth (mm):")
    print(format_table(evaluation))
    write_report(evaluation, report_dir)
    overlays = write_overlays(str(work_dir), seq, last, report_dir)
    if overlays.get("silhouette_iou"):
        print(
            "silhouette IoU on held-out views: "
            + ", ".join(f"{c} {v:.3f}" for c, v in overlays["silhouette_iou"].items())
        )
    sheets = write_camera_sheets(str(work_dir), seq, last, report_dir)
    print(f"report: {write_index(report_dir, evaluation, overlays, summary, sheets=sheets)}")
    return 0 if result.ok else 1
