"""The simulators' commands: `sample`, `simulate-crowd`, `simulate` and `simulate-dataset`.

Their arguments are registered here and their work is done by the `*_main(args)` of `pipeline/sim/`, imported when
the command runs: those modules import the renderer (open3d) at the top, which `totalcapture --help` should not
wait for.
"""

from __future__ import annotations

import argparse

from totalcapture.pipeline.commands.common import EXIT_OK


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "sample", help="write the procedural stick-figure sample (seconds; OpenPose JSON, no images)"
    )
    p.add_argument("out", help="sequence directory to write")
    p.add_argument("--frames", type=int, default=30)
    p.add_argument("--views", type=int, default=12)
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(handler=handle_sample)

    p = subparsers.add_parser(
        "simulate-crowd", help="write a simulated multi-person sequence (OpenPose JSON, no images)"
    )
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
    p.set_defaults(handler=handle_simulate_crowd)

    p = subparsers.add_parser("simulate", help="render a simulated multiview capture (Panoptic layout + ground truth)")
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
    p.add_argument(
        "--preset",
        choices=("legacy", "realistic"),
        default=None,
        help="realism preset (issue 12): legacy (default) | realistic; the options above override it",
    )
    p.add_argument(
        "--drop-frames",
        default=None,
        metavar="FIRST:COUNT",
        help="no detections at all in these frames (tests gap filling)",
    )
    p.add_argument(
        "--drop-camera",
        default=None,
        metavar="VIEW:FIRST:COUNT",
        help="fitting view VIEW has no detections for COUNT frames from FIRST",
    )
    p.add_argument("--preview", default=None, metavar="FILE.png", help="also write a contact sheet")
    p.add_argument("--scheduler", default="local", help="synchronous | threads | local | tcp://HOST:PORT")
    p.add_argument("--workers", type=int, default=None)
    p.set_defaults(handler=handle_simulate)

    p = subparsers.add_parser(
        "simulate-dataset",
        help="simulate a population of clothed subjects in a few poses each "
        "(Adam's training data): OUT/dataset.yaml and OUT/held_out/dataset.yaml",
    )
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
    p.add_argument(
        "--preset",
        choices=("legacy", "realistic"),
        default=None,
        help="realism preset of every subject's capture (as `simulate --preset`; default legacy)",
    )
    p.add_argument("--scheduler", default="local", help="synchronous | threads | local | tcp://HOST:PORT")
    p.add_argument("--workers", type=int, default=None)
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(handler=handle_simulate_dataset)


def handle_sample(args) -> int:
    from totalcapture.pipeline.sim.stick_sample import write_sample

    print(f"wrote {write_sample(args.out, n_frames=args.frames, n_views=args.views, seed=args.seed)}")
    return EXIT_OK


def handle_simulate_crowd(args) -> int:
    from totalcapture.pipeline.sim.crowd_sample import simulate_crowd_main

    return simulate_crowd_main(args)


def handle_simulate(args) -> int:
    from totalcapture.pipeline.sim.simulate import simulate_main

    return simulate_main(args)


def handle_simulate_dataset(args) -> int:
    from totalcapture.pipeline.sim.dataset import simulate_dataset_main

    return simulate_dataset_main(args)
