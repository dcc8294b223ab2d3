"""`totalcapture adam build | detector-targets`: the Adam model (paper §5), built from a captured population (`pipeline.build`)."""

from __future__ import annotations


def register(subparsers) -> None:
    p = subparsers.add_parser("adam", help="the Adam model (paper §5): build it from a captured population")
    asub = p.add_subparsers(dest="adam_command", required=True)
    ab = asub.add_parser("build", help="run the Adam build over DATASET.yaml (cached in --work) and write the model")
    ab.add_argument("dataset", help="dataset file of the training population (e.g. from `simulate-dataset`)")
    ab.add_argument("--work", required=True, help="work directory of the build (reused by a rerun)")
    ab.add_argument("--out", required=True, help="the Adam model file to write (.npz)")
    ab.add_argument("--config", help="pipeline config YAML (its `adam:` section; `build` is switched on)")
    ab.add_argument("--components", type=int, default=None, help="shape components K (default adam.shape: 40)")
    ab.add_argument(
        "--anchor",
        choices=("fits", "truth"),
        default="fits",
        help="the meshes the detection targets are learned on: fits: the build's own fits of its detections "
        "(default); truth: fits of the population's truth keypoints (a simulated population: gt/keypoints3d.npz), "
        "so that the targets learn the detector's offsets from the truth, not from fits that follow them",
    )
    ab.add_argument("--scheduler", default="local", help="synchronous | threads | local | tcp://HOST:PORT")
    ab.add_argument("--workers", type=int, default=None)
    ab.add_argument("--no-progress", action="store_true", help="no progress bar")
    ab.set_defaults(handler=handle_build)
    dt = asub.add_parser(
        "detector-targets",
        help="add detection targets for the built-in detector to an Adam (the fits of its detections match them and "
        "report the model's own keypoints)",
    )
    dt.add_argument("model", help="the Adam model file (.npz) to add them to")
    dt.add_argument(
        "source",
        help="an Adam on the same mesh whose targets were learned from the built-in detector (`adam build` "
        "with `detect: {mode: always}`, or benchmarks/bench_detector_targets.py --keep)",
    )
    dt.add_argument("--out", required=True, help="the model file to write (.npz)")
    dt.add_argument(
        "--rows",
        default="body",
        help="the keypoints taken, comma-separated: body (the BODY_25 keypoints off the head; the default), hands, "
        "head (the BODY_25 keypoints on it), face, all",
    )
    dt.set_defaults(handler=handle_detector_targets)


def handle_detector_targets(args) -> int:
    from totalcapture.pipeline.build.adam_build import detector_targets_main

    return detector_targets_main(args.model, args.source, args.out, args.rows)


def handle_build(args) -> int:
    from totalcapture.pipeline.build.adam_build import adam_build_main

    return adam_build_main(args)
