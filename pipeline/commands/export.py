"""`totalcapture export`: write a stage's results (keypoints, meshes, animation files) to a directory."""

from __future__ import annotations

from totalcapture.pipeline.commands.common import EXIT_OK


def register(subparsers) -> None:
    p = subparsers.add_parser("export", help="write a stage's results (keypoints3d.npz, meshes) to a directory")
    p.add_argument("work")
    p.add_argument("--stage", required=True, help="stage name; fit_icp = its last pass, fit_icp:1 = the first")
    p.add_argument("--key", help="instance key (default: the most recently run instance)")
    p.add_argument(
        "--format",
        dest="mesh_format",
        default="ply",
        metavar="FMT[,FMT...]",
        help="ply or obj (keypoints3d.npz + meshes, the default), glb (animated skinned glTF), bvh, "
        "trc, c3d, easymocap, params; comma-separated for several",
    )
    p.add_argument("--force", action="store_true", help="overwrite existing glb/bvh/trc/c3d/easymocap/params files")
    p.add_argument("--frames", help="A:B exports frame numbers A <= f < B (default: every finished frame)")
    p.add_argument("--fps", type=float, help="frame rate of the animation files (default: the sequence's, else 30)")
    p.add_argument("--out", help="output directory (default: WORK/results/<stage>, or WORK/results/<seq>/<stage>)")
    p.add_argument("--sequence", help="which sequence of a dataset run (the name `status` lists)")
    p.add_argument(
        "--person",
        default="all",
        metavar="K|all",
        help="several people: export person slot K only (default: every slot holding a person; "
        "each into OUT/person_<k>/)",
    )
    p.set_defaults(handler=handle)


def handle(args) -> int:
    from totalcapture.pipeline.engine import runner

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
