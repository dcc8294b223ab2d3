"""The `totalcapture` command line."""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

from totalcapture import ASSETS_DIR, DATA_MANIFEST, resource_path
from totalcapture.pipeline.engine.errors import InputError, StoreError
from totalcapture.schemas.config import BUNDLED_FIT_MODELS

log = logging.getLogger("totalcapture")
EXIT_OK, EXIT_FAILED_FRAMES, EXIT_BAD_INPUT = 0, 1, 2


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


def _version() -> str:
    try:
        return version("totalcapture")
    except PackageNotFoundError:
        return "0+unknown"


def _load_config(path: str | None, model=None):
    """The pipeline config of a run: the file (or the defaults), `model` (a bundled name from --model, or the
    `ModelPartsConfig` of --model-parts, whose files replace those of the config's `parts`) applied to every fit
    stage, custom part files resolved (absolute paths, sha256)."""
    from totalcapture.pipeline.io.models import resolve_model_parts
    from totalcapture.schemas.config import ModelPartsConfig, PipelineConfig

    config = PipelineConfig.from_yaml(path) if path else PipelineConfig()
    if isinstance(model, ModelPartsConfig):  # the files from the command line, the other options from the config
        base = config.fit_torso.parts
        files = {role: getattr(model, role) for role in ("body", "face", "hand_left", "hand_right")}
        config = config.with_parts(model if base is None else base.model_copy(update=files))
    elif isinstance(model, Path):
        config = config.with_model_file(model)
    elif model:
        config = config.with_model(model)
    return resolve_model_parts(config)


def _model_parts(spec: str):
    """--model-parts ROLE=PATH,...: a `ModelPartsConfig` (argparse type; bad specs name what is wrong)."""
    from pydantic import ValidationError
    from totalcapture.schemas.config import PART_ROLES, ModelPartsConfig, format_validation_error

    files = {}
    for item in filter(None, (x.strip() for x in spec.split(","))):
        role, sep, path = item.partition("=")
        if not sep or role not in PART_ROLES or not path:
            raise argparse.ArgumentTypeError(f"{item!r}: expected ROLE=PATH with ROLE one of {', '.join(PART_ROLES)}")
        files[role] = {"path": path}
    try:
        return ModelPartsConfig.model_validate(files)
    except ValidationError as exc:
        raise argparse.ArgumentTypeError(f"{spec!r}:\n{format_validation_error(exc)}") from exc


def _add_run_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", help="pipeline config YAML (see `totalcapture config --defaults`)")
    p.add_argument(
        "--scheduler",
        default="local",
        help="synchronous | threads | local (a dask LocalCluster, default) | tcp://HOST:PORT (an existing cluster)",
    )
    p.add_argument("--workers", type=int, default=None, help="workers for threads/local (default: number of cores)")
    p.add_argument("--frames", help="frame numbers A:B to compute (B exclusive; default: all)")
    m = p.add_mutually_exclusive_group()
    m.add_argument("--model", choices=(*BUNDLED_FIT_MODELS, "adam"),
                   help="model for every fit stage (overrides the config; adam: the bundled Adam)")  # fmt: skip
    m.add_argument("--model-file", dest="model", type=Path, metavar="ADAM.npz",
                   help="fit the Adam model of this file (a build of `totalcapture adam build`)")  # fmt: skip
    m.add_argument(
        "--model-parts",
        dest="model",
        type=_model_parts,
        metavar="body=SMPL.npz[,face=FLAME.npz,hand_left=MANO_L.npz,hand_right=MANO_R.npz]",
        help="fit a Frankenstein stitched from licensed part files (SMPL / SMPL+H, FLAME, MANO .npz)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="totalcapture",
        description="Markerless capture of body, hands and face from a calibrated multiview rig.",
    )
    parser.add_argument("--version", action="version", version=f"totalcapture {_version()}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("run", help="run the pipeline on a sequence (resumes; reuses cached stages)")
    p.add_argument(
        "seq", help="sequence directory (Panoptic layout), or a dataset file DATASET.yaml (sequences: [...])"
    )
    p.add_argument("--work", required=True, help="work directory (or fsspec URL) holding store.zarr")
    p.add_argument("--until", help="stop after this stage (and what it needs)")
    _add_run_options(p)

    p = sub.add_parser("stages", help="the stage table: kind, inputs, outputs with dims, config section, block")
    p.add_argument("--json", action="store_true", help="as JSON")
    p.add_argument("--write-manifest", nargs="?", const=str(resource_path(DATA_MANIFEST)), metavar="PATH",
                   help="regenerate the `artifacts` of data_manifest.yaml from the table (default: the package's)")  # fmt: skip

    p = sub.add_parser("status", help="per stage instance: key, frames done / failed / missing")
    p.add_argument("work")

    p = sub.add_parser("verify", help="check every stored chunk (checksums) and the locks; --repair to recompute")
    p.add_argument("work")
    p.add_argument("--repair", action="store_true", help="mark corrupt frames for recomputation, clear stale locks")

    p = sub.add_parser("sweep", help="run several values of one parameter, reusing cached upstream stages")
    p.add_argument("seq", help="sequence directory or dataset file")
    p.add_argument("--work", required=True)
    p.add_argument("--set", dest="set_", required=True, metavar="STAGE.PARAM=V1,V2,...")
    p.add_argument("--until", help="stop after this stage (default: the last stage the swept section configures)")
    _add_run_options(p)

    p = sub.add_parser("config", help="print, validate or describe the pipeline config")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--defaults", action="store_true", help="print the full default config as YAML")
    g.add_argument("--validate", metavar="CFG.yaml", help="check a config file")
    g.add_argument("--schema", action="store_true", help="print the JSON schema of the config")

    p = sub.add_parser("export", help="write a stage's results (keypoints3d.npz, meshes) to a directory")
    p.add_argument("work")
    p.add_argument("--stage", required=True, help="stage name; fit_icp = its last pass, fit_icp:1 = the first")
    p.add_argument("--key", help="instance key (default: the most recently run instance)")
    p.add_argument("--format", dest="mesh_format", default="ply", metavar="FMT[,FMT...]",
                   help="ply or obj (keypoints3d.npz + meshes, the default), glb (animated skinned glTF), bvh, "
                   "trc, c3d, easymocap, params; comma-separated for several")  # fmt: skip
    p.add_argument("--force", action="store_true", help="overwrite existing glb/bvh/trc/c3d/easymocap/params files")
    p.add_argument("--frames", help="A:B exports frame numbers A <= f < B (default: every finished frame)")
    p.add_argument("--fps", type=float, help="frame rate of the animation files (default: the sequence's, else 30)")
    p.add_argument("--out", help="output directory (default: WORK/results/<stage>, or WORK/results/<seq>/<stage>)")
    p.add_argument("--sequence", help="which sequence of a dataset run (the name `status` lists)")
    p.add_argument("--person", default="all", metavar="K|all",
                   help="several people: export person slot K only (default: every slot holding a person; "
                   "each into OUT/person_<k>/)")  # fmt: skip

    p = sub.add_parser("evaluate", help="per-stage metrics: accuracy against ground truth, jitter, bones, reprojection")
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

    p = sub.add_parser("check", help="scan a sequence directory and report what was found")
    p.add_argument("seq")

    p = sub.add_parser("detect", help="2D keypoints (body, hands, face) with MediaPipe Holistic -> SEQ/openpose/")
    p.add_argument("seq", help="sequence directory with images (hdImgs/) or videos (hdVideos/, videos/)")
    p.add_argument("--cameras", help="comma-separated camera names (default: every camera with images or a video)")
    p.add_argument("--frames", help="frame numbers A:B to detect (B exclusive; default: all)")
    p.add_argument("--overwrite", action="store_true", help="redo frames that already have an OpenPose file")
    p.add_argument("--chunk", type=int, default=0, help="frames per tracking chunk (default 0: the whole camera)")
    p.add_argument("--workers", type=int, default=1, help="cameras detected in parallel processes")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")

    p = sub.add_parser("calib", help="camera calibrations")
    csub = p.add_subparsers(dest="calib_command", required=True)
    cc = csub.add_parser("convert", help="convert between Panoptic JSON, Pose2Sim/anipose TOML, EasyMocap, OpenCV YAML")
    cc.add_argument("src", help="calibration file, or folder (EasyMocap intri.yml + extri.yml, OpenCV <cam>.yml)")
    cc.add_argument("dst", help="output file (.json, .toml) or folder (easymocap, opencv)")
    cc.add_argument("--from", dest="src_format", choices=("panoptic", "toml", "easymocap", "opencv"))
    cc.add_argument("--to", dest="dst_format", choices=("panoptic", "toml", "easymocap", "opencv"))
    cc.add_argument("--from-units", choices=("m", "cm", "mm"), help="length unit of SRC (default: the format's)")
    cc.add_argument("--to-units", choices=("m", "cm", "mm"), help="length unit of DST (default: the format's)")

    p = sub.add_parser("demo", help="write the built-in sample and run the whole pipeline on it")
    p.add_argument("--work", default="demo_work", help="work directory (default: ./demo_work)")
    _add_run_options(p)

    p = sub.add_parser("sample", help="write the procedural stick-figure sample (seconds; OpenPose JSON, no images)")
    p.add_argument("out", help="sequence directory to write")
    p.add_argument("--frames", type=int, default=30)
    p.add_argument("--views", type=int, default=12)
    p.add_argument("--seed", type=int, default=0)

    p = sub.add_parser("simulate-crowd", help="write a simulated multi-person sequence (OpenPose JSON, no images)")
    p.add_argument("out", help="sequence directory to write")
    p.add_argument("--people", type=int, default=3)
    p.add_argument("--frames", type=int, default=60)
    p.add_argument("--views", type=int, default=16)
    p.add_argument("--width", type=int, default=1920)
    p.add_argument("--height", type=int, default=1080)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--noise-scale", type=float, default=1.0, help="multiplier of the detector-like 2D errors")
    p.add_argument(
        "--bodies",
        action="store_true",
        help="people as clothed model meshes: also point clouds of the scene and gt meshes per person",
    )
    p.add_argument(
        "--preset",
        choices=("legacy", "realistic"),
        default="realistic",
        help="with --bodies: the studio simulator's preset of the people, clouds and calibration errors",
    )
    p.add_argument("--cloud-width", type=int, default=960, help="with --bodies: image width the cloud is cast at")

    p = sub.add_parser("simulate", help="render a simulated multiview capture (Panoptic layout + ground truth)")
    p.add_argument("out", help="sequence directory to write")
    p.add_argument("--frames", type=int, default=None, help="number of frames (default 60)")
    p.add_argument("--views", type=int, default=None, help="fitting views (default 16)")
    p.add_argument("--eval-views", type=int, default=None, help="held-out evaluation views (default 5)")
    p.add_argument("--width", type=int, default=None)
    p.add_argument("--height", type=int, default=None)
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--motion", default=None, help="gesture (default) | static | hands")
    p.add_argument("--clothing", action=argparse.BooleanOptionalAction, default=None)
    p.add_argument("--noise-scale", type=float, default=None)
    p.add_argument("--preset", choices=("legacy", "realistic"), default=None,
                   help="realism preset (issue 12): legacy (default) | realistic; the options above override it")  # fmt: skip
    p.add_argument("--drop-frames", default=None, metavar="FIRST:COUNT",
                   help="no detections at all in these frames (tests gap filling)")  # fmt: skip
    p.add_argument("--drop-camera", default=None, metavar="VIEW:FIRST:COUNT",
                   help="fitting view VIEW has no detections for COUNT frames from FIRST")  # fmt: skip
    p.add_argument("--preview", default=None, metavar="FILE.png", help="also write a contact sheet")
    p.add_argument("--scheduler", default="local", help="synchronous | threads | local | tcp://HOST:PORT")
    p.add_argument("--workers", type=int, default=None)

    p = sub.add_parser("simulate-dataset", help="simulate a population of clothed subjects in a few poses each "
                       "(Adam's training data): OUT/dataset.yaml and OUT/held_out/dataset.yaml")  # fmt: skip
    p.add_argument("out", help="dataset folder to write")
    p.add_argument("--subjects", type=int, default=4, help="training subjects (default 4)")
    p.add_argument("--poses", type=int, default=3, help="poses (frames) per subject (default 3)")
    p.add_argument("--held-out", type=int, default=2, help="held-out subjects, written under OUT/held_out/ (default 2)")
    p.add_argument("--seed", type=int, default=0, help="seed of the population")
    p.add_argument("--views", type=int, default=None, help="fitting views per subject (default 16)")
    p.add_argument("--eval-views", type=int, default=None, help="held-out evaluation views (default 2)")
    p.add_argument("--width", type=int, default=None, help="image width (default 480)")
    p.add_argument("--height", type=int, default=None, help="image height (default 270)")
    p.add_argument("--noise-scale", type=float, default=None)
    p.add_argument("--clothing", action=argparse.BooleanOptionalAction, default=None)
    p.add_argument("--preset", choices=("legacy", "realistic"), default=None,
                   help="realism preset of every subject's capture (as `simulate --preset`; default legacy)")  # fmt: skip
    p.add_argument("--scheduler", default="local", help="synchronous | threads | local | tcp://HOST:PORT")
    p.add_argument("--workers", type=int, default=None)
    p.add_argument("--no-progress", action="store_true", help="no progress bar")

    from totalcapture.pipeline.report.benchmark_suite import add_parser as add_benchmark_parser

    add_benchmark_parser(sub)

    p = sub.add_parser("adam", help="the Adam model (paper §5): build it from a captured population")
    asub = p.add_subparsers(dest="adam_command", required=True)
    ab = asub.add_parser("build", help="run the Adam build over DATASET.yaml (cached in --work) and write the model")
    ab.add_argument("dataset", help="dataset file of the training population (e.g. from `simulate-dataset`)")
    ab.add_argument("--work", required=True, help="work directory of the build (reused by a rerun)")
    ab.add_argument("--out", required=True, help="the Adam model file to write (.npz)")
    ab.add_argument("--config", help="pipeline config YAML (its `adam:` section; `build` is switched on)")
    ab.add_argument("--components", type=int, default=None, help="shape components K (default adam.shape: 40)")
    ab.add_argument("--scheduler", default="local", help="synchronous | threads | local | tcp://HOST:PORT")
    ab.add_argument("--workers", type=int, default=None)
    ab.add_argument("--no-progress", action="store_true", help="no progress bar")

    p = sub.add_parser("models", help="bundled body models")
    msub = p.add_subparsers(dest="models_command", required=True)
    mb = msub.add_parser("build", help="rebuild assets/ from the Anny body model (needs the [anny] extra)")
    mb.add_argument("--out", default=str(resource_path(ASSETS_DIR)))
    ms = msub.add_parser("show", help="render a contact sheet of a model")
    ms.add_argument("--model", default="frankenstein")
    ms.add_argument("--out", required=True)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )
    try:
        return _dispatch(args)
    except (InputError, StoreError, ValueError, FileNotFoundError, ConnectionError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("interrupted; finished frames are kept, rerun the same command to resume", file=sys.stderr)
        return 130


def _stages(args) -> int:
    from totalcapture.pipeline.stages import STAGES
    from totalcapture.pipeline.stages.catalog import format_table, table_rows, write_manifest

    if args.write_manifest:
        path = Path(args.write_manifest)
        print(f"{'wrote' if write_manifest(STAGES, path) else 'unchanged:'} {path}")
        return EXIT_OK
    rows = table_rows(STAGES)
    print(json.dumps(rows, indent=1) if args.json else format_table(rows), end="\n" if args.json else "")
    return EXIT_OK


def _dispatch(args) -> int:
    from totalcapture.pipeline.engine import runner

    if args.command == "run":
        result = runner.run_pipeline(
            args.seq, args.work, _load_config(args.config, args.model), args.scheduler, args.workers, args.frames, args.until,
            progress=not args.no_progress,
        )  # fmt: skip
        print(runner.format_summary(result))
        return EXIT_OK if result.ok else EXIT_FAILED_FRAMES
    if args.command == "stages":
        return _stages(args)
    if args.command == "status":
        print(runner.status_table(args.work))
        return EXIT_OK
    if args.command == "verify":
        report, bad = runner.verify_store(args.work, args.repair)
        print(report)
        return EXIT_OK if not bad or args.repair else EXIT_FAILED_FRAMES
    if args.command == "sweep":
        table, results = runner.run_sweep(
            args.seq, args.work, args.set_, _load_config(args.config, args.model), scheduler=args.scheduler,
            workers=args.workers, frames=args.frames, progress=not args.no_progress, until=args.until,
        )  # fmt: skip
        print(table)
        return EXIT_OK if all(r.ok for r in results) else EXIT_FAILED_FRAMES
    if args.command == "config":
        from totalcapture.schemas.config import PipelineConfig

        if args.defaults:
            print(PipelineConfig().to_yaml(), end="")
        elif args.schema:
            print(json.dumps(PipelineConfig.model_json_schema(), indent=1))
        else:
            PipelineConfig.from_yaml(args.validate)
            print(f"{args.validate}: valid")
        return EXIT_OK
    if args.command == "export":
        for kind, path in runner.export_stage(
            args.work,
            args.stage,
            args.out,
            args.key,
            args.mesh_format,
            args.sequence,
            force=args.force,
            frames=args.frames,
            fps=args.fps,
            person=args.person,
        ).items():
            size = path.stat().st_size if path.is_file() else sum(f.stat().st_size for f in path.rglob("*"))
            print(f"wrote {kind}: {path} ({size / 1e6:.2f} MB)")
        return EXIT_OK
    if args.command == "evaluate":
        from totalcapture.pipeline.report.evaluate import evaluate, format_table, write_report

        results = evaluate(args.work, args.gt, surface_every=args.surface_every, sequence=args.sequence,
                           butterworth=tuple(args.butterworth), cutoff_hz=args.cutoff, fps=args.fps)  # fmt: skip
        print(format_table(results))
        report_dir = Path(args.report or Path(args.work) / "report")
        for path in write_report(results, report_dir):
            print(f"wrote {path}")
        print(f"wrote {_evaluate_index(args, results, report_dir)}")
        return EXIT_OK
    if args.command == "check":
        print(runner.check_sequence(args.seq))
        return EXIT_OK
    if args.command == "detect":
        return _detect(args)
    if args.command == "calib":
        from totalcapture.pipeline.io.calibration_formats import convert_calibration

        for path in convert_calibration(args.src, args.dst, args.src_format, args.dst_format, args.from_units,
                                        args.to_units):  # fmt: skip
            print(f"wrote {path}")
        return EXIT_OK
    if args.command == "demo":
        from totalcapture.pipeline.demo import run_demo

        return run_demo(args.work, _load_config(args.config, args.model), args.scheduler, args.workers, args.frames,
                        not args.no_progress)  # fmt: skip
    if args.command == "models":
        return _models(args)
    if args.command == "benchmark":
        from totalcapture.pipeline.report.benchmark_suite import benchmark_main

        return benchmark_main(args)
    if args.command == "sample":
        from totalcapture.pipeline.sim.stick_sample import write_sample

        print(f"wrote {write_sample(args.out, n_frames=args.frames, n_views=args.views, seed=args.seed)}")
        return EXIT_OK
    if args.command == "simulate-crowd":
        from totalcapture.pipeline.sim.crowd_sample import simulate_crowd_main

        return simulate_crowd_main(args)
    if args.command == "adam":
        from totalcapture.pipeline.build.adam_build import adam_build_main

        return adam_build_main(args)
    if args.command == "simulate-dataset":
        from totalcapture.pipeline.sim.dataset import simulate_dataset_main

        return simulate_dataset_main(args)
    if args.command == "simulate":
        from totalcapture.pipeline.sim.simulate import simulate_main

        return simulate_main(args)
    raise AssertionError(args.command)


def _detect(args) -> int:
    from totalcapture.pipeline.detect.holistic import DetectorMissingError, DetectorSettings, detect_sequence
    from totalcapture.pipeline.engine.runner import parse_frames
    from totalcapture.pipeline.io.panoptic import discover_sequence

    manifest = discover_sequence(args.seq)
    frames = parse_frames(args.frames, manifest.frames)
    cameras = [c.strip() for c in args.cameras.split(",") if c.strip()] if args.cameras else None
    if cameras:
        manifest.rig.subset(cameras)  # unknown names: a KeyError naming the known cameras
    try:
        report = detect_sequence(manifest, cameras, frames, DetectorSettings(),
                                 args.overwrite, args.chunk, args.workers, not args.no_progress)  # fmt: skip
    except DetectorMissingError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    print(report.summary())
    return EXIT_OK if not report.failures else EXIT_FAILED_FRAMES


def _models(args) -> int:
    if args.models_command == "build":
        try:
            from totalcapture.pipeline.build.anny_export import models_build_main
        except ImportError as exc:
            raise ValueError(
                f"`models build` needs the optional [anny] extra (pip install -e '.[anny]'): {exc}"
            ) from exc
        return models_build_main(args.out)
    from totalcapture.pipeline.build.model_show import models_show_main

    return models_show_main(args.model, args.out)


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    sys.exit(main())
