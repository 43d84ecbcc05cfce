"""The ``deploy`` command: ``export`` (checkpoint -> model package) and ``infer`` (model over a log).

One parser per subcommand, each calling one library function (``deploy.export.export_model``,
``deploy.infer.infer``). ``--format``'s choices are the table of ``deploy.formats`` when the
parser is built (a format registered before :func:`main` runs is one). Exit codes: 0 success,
1 a known error (bad input; the message names the file), 2 a usage error (an unknown
``--format`` too: argparse names the known ones), 130 interrupted.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from core.errors import PoseConvGRUError
from deploy import formats

EPILOG = """\
examples:
  deploy export runs/gru/epoch_0089 --format onnx --out models/gru-onnx
  deploy export runs/gru/epoch_0089 --format torchscript --out models/gru-ts
  deploy infer models/gru-onnx drive.mcap --out vo/ --mcap-out      # open vo/drive.mcap in Foxglove
  deploy infer models/gru-onnx kitti/sequences/05 --out vo/          # vo/05.txt, vo/05.tum + metrics
  deploy infer models/gru-onnx kitti/sequences/00 --camera image_0 --out vo/   # grayscale frames
  deploy infer models/gru-onnx kitti/sequences/00/image_0 --out vo/            # the same
  deploy infer models/gru-ts shards/ --sequence 05 --out vo/ --state carry
  deploy infer runs/gru/epoch_0089 drive.mcap --out vo/               # a checkpoint runs eagerly
  deploy infer models/gru-onnx phone.mcap --out vo/ --fov 66          # a log without calibration
  deploy infer models/gru-onnx BAG_DIR --camera-topic /camera/image_raw/compressed --out vo/
  deploy infer models/gru-onnx drive.bag --camera-topic /camera/image_raw/compressed --out vo/

exit codes: 0 ok, 1 bad input (message names the file), 2 usage error, 130 interrupted
"""


def _add_export(sub) -> None:
    known = formats.names()
    p = sub.add_parser(
        "export",
        help=f"package a checkpoint ({' or '.join(known)})",
        description="Write a self-contained model package: the network as one frame-pair step "
        "with the ConvGRU state as explicit inputs/outputs, and model.json (input size, "
        "normalisation, state shapes, config, version, sha256). The exported network is checked "
        "against PyTorch before the package is written.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    # str, not Path: Path() would fold a URI's "//"
    p.add_argument("checkpoint", help="checkpoint directory or URI (RUN_DIR/epoch_NNNN)")
    p.add_argument(
        "--format",
        choices=known,
        required=True,
        help="; ".join(f"{n}: {formats.get(n).description or formats.get(n).file}" for n in known),
    )
    p.add_argument(
        "--out", required=True, help="package directory to create (or a URI: s3://bucket/models/x)"
    )
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    p.set_defaults(run=_run_export)


def _run_export(args) -> int:
    from deploy.export import export_model
    from deploy.package import read_package
    from deploy.remote import local_out

    with local_out(args.out, package=True, overwrite=args.overwrite) as out:
        path = export_model(args.checkpoint, args.format, out, args.overwrite)
        m = read_package(path).manifest
    w, h = m["input"]["width"], m["input"]["height"]
    where = args.out if "://" in args.out else path
    print(
        f"wrote {where}/ ({m['runtime']}, {m['bytes'] / 1e6:.1f} MB, {w}x{h} input, "
        f"{len(m['state'])} state tensor(s), version {m['model_version']})"
    )
    return 0


def _add_infer(sub) -> None:
    p = sub.add_parser(
        "infer",
        help="run a model over a KITTI sequence, an MCAP log or a store sequence",
        description="Stream the frames of SOURCE through the model, carrying the ConvGRU state "
        "(reset every training-clip length by default), compose the trajectory and write it as "
        "KITTI and TUM files, optionally as an MCAP for Foxglove (--mcap-out: camera topic, "
        "/vo/pose, /tf, /vo/path). Undecodable frames are reported and skipped. When the "
        "source has ground truth, the KITTI metrics are printed: t_rel at metric scale, after "
        "scale alignment, and the fitted scale (a monocular model's scale is a learned prior); "
        "for a sequence too short for KITTI's 100 m segments, a per-pair table instead "
        "(translation error m, rotation error deg, scale ratio |t_est|/|t_gt|) beside zero "
        "motion and a constant step of the true mean length. Grayscale KITTI frames (image_0, "
        "image_1) are fed as RGB with the channel repeated.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "model", help="package from `deploy export`, or RUN_DIR/epoch_NNNN (a path or a URI)"
    )
    p.add_argument(
        "source",
        help="KITTI sequence folder, *.mcap log, rosbag2 folder, ROS 1 *.bag, or clip store "
        "(path or URI)",
    )
    p.add_argument("--out", required=True, help="folder for the outputs (or a URI: uploaded)")
    _add_source_options(p)
    _add_stream_options(p)
    p.set_defaults(run=_run_infer)


def _add_source_options(p) -> None:
    """``deploy infer``: which sequence, camera and ground truth of SOURCE."""
    p.add_argument("--sequence", help="store or KITTI root: the sequence to run on")
    p.add_argument(
        "--camera",
        help="KITTI: the camera folder (default image_2, or the only one the sequence has); "
        "image_0 / image_1 are grayscale: each frame's channel is repeated into R, G and B, as "
        "the model takes RGB",
    )
    p.add_argument("--camera-topic", help="MCAP / bag: the image topic (default: the only one)")
    p.add_argument(
        "--pose-topic",
        help="MCAP / bag: ground-truth pose topic (default: the camera's pose from the TF tree "
        "when there is one, else the only pose topic)",
    )
    for flag, what in (
        ("--world-frame", "TF frame of the ground truth (default: the TF tree's root)"),
        ("--camera-frame", "TF frame of the camera (default: the images' header frame_id)"),
        ("--pose-frame", "frame whose pose --pose-topic gives (default: Odometry child_frame_id)"),
    ):
        p.add_argument(flag, help=what)
    p.add_argument(
        "--fov",
        type=float,
        metavar="DEG",
        help="horizontal field of view in degrees of a source without camera calibration "
        "(square pixels, centred principal point); refused where the source has one",
    )


def _add_stream_options(p) -> None:
    """``deploy infer``: the recurrent state, the outputs and the run."""
    p.add_argument(
        "--state",
        choices=["reset", "carry"],
        default="reset",
        help="reset: zero the state every --reset-every pairs (default: the training clip's "
        "pairs, as training and `evaluate checkpoint` do); carry: never reset",
    )
    p.add_argument(
        "--reset-every", type=int, help="pairs between state resets (with --state reset)"
    )
    p.add_argument("--mcap-out", action="store_true", help="also write OUT/NAME.mcap for Foxglove")
    p.add_argument(
        "--path-every", type=int, default=10, help="frames between /vo/path messages (default 10)"
    )
    p.add_argument("--threads", type=int, help="ONNX Runtime intra-op threads (default: all cores)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")


def _run_infer(args) -> int:
    from deploy.infer import infer

    if args.state == "carry" and args.reset_every:
        print(
            "deploy infer: error: --reset-every goes with --state reset, not carry", file=sys.stderr
        )
        return 2
    reset = 0 if args.state == "carry" else args.reset_every
    from deploy.remote import local_out

    with local_out(args.out) as out:
        r = _infer(infer, args, out, reset)
    if "://" in args.out:  # name what was uploaded, not the staging folder
        r.outputs = {k: f"{args.out.rstrip('/')}/{Path(v).name}" for k, v in r.outputs.items()}
    _print_infer(r)
    return 0


def _infer(infer, args, out: Path, reset):
    return infer(
        args.model,
        args.source,
        out,
        sequence=args.sequence,
        camera=args.camera,
        camera_topic=args.camera_topic,
        pose_topic=args.pose_topic,
        reset_every=reset,
        mcap_out=args.mcap_out,
        path_every=args.path_every,
        threads=args.threads,
        fov_deg=args.fov,
        frames={
            "world_frame": args.world_frame,
            "camera_frame": args.camera_frame,
            "pose_frame": args.pose_frame,
        },
        progress=not args.quiet,
    )


def _print_infer(r) -> None:
    from core import metric_registry
    from core.pair_table import pair_table
    from core.text import number, t_rel_words

    print(
        f"{r.sequence}: {r.estimated} of {r.frames} frames estimated ({len(r.skipped)} skipped) "
        f"in {r.seconds:.1f} s, {r.fps:.1f} frames/s"
    )
    for note in r.notes:
        print(f"note: {note}")
    if r.metrics is not None:
        m = r.metrics
        if m.segments:
            # r_rel, ATE and every metric registered beyond the KITTI ones (core.metric_registry)
            more = metric_registry.phrases(metric_registry.after_t_rel(), m.value, digits=2)
            print(
                f"{r.sequence}: {t_rel_words(m.t_rel, m.t_rel_scale_aligned, m.scale_fit)}"
                f"{more}  ({m.segments} segments, KITTI metric; t_rel at metric scale)"
            )
        else:
            print(
                f"{r.sequence}: ATE {m.ate:.2f} m (scale-aligned {number(m.ate_scale_aligned, 2)}"
                f" m, scale fit x{number(m.scale_fit)}); too short for KITTI's 100-800 m "
                "segments, so per frame pair:"
            )
            print(pair_table(r.pairs, first=r.scored_from))
    for kind, path in r.outputs.items():
        print(f"  {kind:8s} {path}")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="deploy",
        description="Deploy a trained PoseConvGRU: export it, run it on camera logs.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = p.add_subparsers(dest="command", required=True)
    _add_export(sub)
    _add_infer(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.run(args)
    except PoseConvGRUError as exc:
        print(f"deploy {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"deploy {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
