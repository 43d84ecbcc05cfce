"""The ``ingest`` command: one parser per subcommand, each calling one library function.

Exit codes: 0 success, 1 a known error (bad input; the message says which file and what to
do), 2 a usage error, 130 interrupted.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from core.errors import PoseConvGRUError
from core.store.writer import DEFAULT_FRAMES_PER_SHARD

EPILOG = """\
examples:
  ingest synth --out demo-out/kitti --sequences 3 --frames 300 --size 320x96
  ingest synth --out synth/ --follow ../shared/data/kitti_poses/04.txt --size 640x192
  ingest synth --out logs/ --format mcap --sequences 2 --first-name 5 --workers 2   # logs/05.mcap 06.mcap
  ingest synth --out heldout/ --world heldout --sequences 2 --seed 900   # the held-out family
  ingest kitti /data/kitti/odometry --out shards/ --sequences 00 01 02 08 09 --resize 640x192
  ingest kitti /data/kitti/odometry --out shards/ --encoding jpeg --workers 8
  ingest kitti /data/kitti/odometry --out shards/ --ray auto      # chunks as Ray tasks
  ingest kitti /data/kitti/odometry --out s3://bucket/shards --ray HEAD:6379   # each task uploads
  ingest mcap drive.mcap --list-topics
  ingest mcap drive.mcap --out shards/ --camera-topic /camera/image --pose-topic /odom
  ingest mcap a.mcap b.mcap --out shards/ --poses gt.tum --salvage
  ingest mcap phone.mcap --out shards/ --fov 66     # a log without a calibration topic
  ingest mcap BAG_DIR --list-topics                  # a rosbag2 folder: topics and TF tree
  ingest mcap BAG_DIR --out shards/ --camera-topic /camera/image_raw/compressed   # poses from TF
  ingest rosbag drive.bag --out shards/ --camera-topic /camera/image_raw/compressed
  ingest rosbag BAG_DIR_DB3 --out shards/ --world-frame map --pose-topic /odom
  ingest inspect shards/
  ingest verify shards/

exit codes: 0 ok, 1 bad input (message names the file), 2 usage error, 130 interrupted
"""


def _add_kitti(sub) -> None:
    p = sub.add_parser(
        "kitti",
        help="KITTI odometry folder -> store",
        description="Ingest a KITTI odometry folder (sequences/NN/image_2, times.txt, calib.txt, "
        "poses/NN.txt) into a clip store. Sequences without a pose file (11-21) are stored "
        "without poses.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("src", type=Path, help="KITTI odometry root (holds sequences/ and poses/)")
    p.add_argument(
        "--out",
        type=_store_out,
        required=True,
        help="store to write or extend: a folder or a URI (s3://bucket/store)",
    )
    p.add_argument("--sequences", nargs="+", help="sequence names (default: all), e.g. 00 01")
    p.add_argument("--resize", help="store frames at WIDTHxHEIGHT, e.g. 640x192")
    p.add_argument("--encoding", choices=["png", "jpeg", "raw"], default="png")
    p.add_argument(
        "--camera",
        default="image_2",
        help="camera folder (default image_2; image_0 / image_1 are KITTI's grayscale cameras: "
        "their frames are stored as RGB, the channel repeated, with the P0 / P1 calibration)",
    )
    _add_fov(p, "sequences without calib.txt")
    _add_engine_options(p)
    p.set_defaults(run=_run_kitti)


def _add_fov(p, what: str) -> None:
    p.add_argument(
        "--fov",
        type=float,
        metavar="DEG",
        help=f"horizontal field of view in degrees of the camera of {what} (square pixels, "
        "centred principal point); refused where the source has its own calibration",
    )


def _engine_kwargs(args) -> dict:
    """The options `_add_engine_options` added, as keyword arguments of ingest_kitti/mcap."""
    return {
        "frames_per_shard": args.frames_per_shard,
        "overwrite": args.overwrite,
        "progress": not args.quiet,
        "workers": args.workers,
        "ray_address": args.ray,
    }


def _add_engine_options(p) -> None:
    p.add_argument(
        "--workers", type=int, default=os.cpu_count(), help="worker processes (default: all cores)"
    )
    p.add_argument(
        "--ray", metavar="ADDRESS", help="run the chunks as Ray tasks on this cluster (e.g. auto)"
    )
    p.add_argument(
        "--frames-per-shard",
        type=int,
        default=DEFAULT_FRAMES_PER_SHARD,
        help="frames per shard = per work chunk (default %(default)s)",
    )
    p.add_argument("--overwrite", action="store_true", help="replace sequences already stored")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")


def _run_kitti(args) -> None:
    from ingest.from_kitti import ingest_kitti, parse_size

    report = ingest_kitti(
        args.src,
        args.out,
        sequences=_split(args.sequences),
        resize=parse_size(args.resize) if args.resize else None,
        encoding=args.encoding,
        camera=args.camera,
        fov_deg=args.fov,
        **_engine_kwargs(args),
    )
    print(report.summary())


def _add_mcap(sub) -> None:
    p = sub.add_parser(
        "mcap",
        help="MCAP camera logs and rosbag2 folders of MCAP files -> store",
        description="Ingest MCAP logs (foxglove protobuf or ROS 2 CDR images; poses from a pose "
        "topic, the TF tree or a --poses file, interpolated to each frame) into a clip store, one "
        "sequence per log. A rosbag2 folder (metadata.yaml + split .mcap files) is one log. "
        "Frame timestamps are header stamps when present, else log times.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("logs", nargs="+", type=Path, help="MCAP file(s) or rosbag2 folder(s)")
    _add_recording_options(p)
    p.set_defaults(run=_run_mcap, kinds=("mcap", "rosbag2-mcap"), reader="ingest mcap")


def _add_rosbag(sub) -> None:
    p = sub.add_parser(
        "rosbag",
        help="ROS 1 .bag files and rosbag2 folders (sqlite3 or MCAP) -> store",
        description="Ingest ROS recordings: ROS 1 .bag files and rosbag2 folders of either "
        "storage (sqlite3 .db3 or MCAP), one sequence per recording; the same options and "
        "output as `ingest mcap`.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("logs", nargs="+", type=Path, help=".bag file(s) or rosbag2 folder(s)")
    _add_recording_options(p)
    from ingest.recording import KINDS

    p.set_defaults(run=_run_mcap, kinds=KINDS, reader="ingest rosbag")


def _add_recording_options(p) -> None:
    """The options of `ingest mcap` and `ingest rosbag` (one reading layer under both)."""
    p.add_argument(
        "--out", type=_store_out, help="store to write or extend: a folder or a URI (s3://...)"
    )
    p.add_argument(
        "--list-topics", action="store_true", help="list each log's topics and TF tree, and exit"
    )
    p.add_argument("--camera-topic", help="image topic (default: the only one)")
    p.add_argument(
        "--pose-topic",
        help="pose topic (PoseInFrame, PoseStamped, Odometry); default: the camera's pose from "
        "the TF tree when there is one, else the only pose topic",
    )
    p.add_argument(
        "--world-frame", help="TF frame the camera poses are in (default: the TF tree's root)"
    )
    p.add_argument(
        "--camera-frame", help="TF frame of the camera (default: the images' header frame_id)"
    )
    p.add_argument(
        "--pose-frame",
        help="frame whose pose --pose-topic gives (default: an Odometry's child_frame_id); "
        "joined to the camera by the static TF chain",
    )
    p.add_argument(
        "--poses", type=Path, help="external ground truth: TUM (timestamps) or KITTI file"
    )
    p.add_argument("--poses-format", choices=["tum", "kitti"], default="tum")
    p.add_argument(
        "--max-pose-gap",
        type=float,
        default=0.25,
        metavar="SECONDS",
        help="interpolate only between pose samples at most this far apart (default 0.25)",
    )
    p.add_argument("--sequence", help="sequence name (default: the log's file or folder name)")
    p.add_argument(
        "--encoding",
        choices=["auto", "png", "jpeg", "raw"],
        default="auto",
        help="auto: keep JPEG/PNG bytes, raw images as PNG",
    )
    p.add_argument("--resize", help="store frames at WIDTHxHEIGHT")
    p.add_argument(
        "--salvage",
        action="store_true",
        help="keep the frames around damage instead of failing; the report lists what was lost",
    )
    _add_fov(p, "logs without a calibration topic (CameraCalibration / CameraInfo)")
    _add_engine_options(p)


def _run_mcap(args) -> None:
    from ingest.from_kitti import parse_size

    if args.list_topics:
        _list_topics(args)
        return
    if args.out is None:
        raise _usage(f"{args.reader}: --out is required (or --list-topics)")
    from ingest.from_mcap import McapOptions, ingest_mcap, ingest_rosbag

    options = McapOptions(
        camera_topic=args.camera_topic,
        pose_topic=args.pose_topic,
        poses_file=args.poses,
        poses_format=args.poses_format,
        max_pose_gap_s=args.max_pose_gap,
        encoding=args.encoding,
        resize=parse_size(args.resize) if args.resize else None,
        salvage=args.salvage,
        fov_deg=args.fov,
        world_frame=args.world_frame,
        camera_frame=args.camera_frame,
        pose_frame=args.pose_frame,
    )
    ingest = ingest_rosbag if args.reader == "ingest rosbag" else ingest_mcap
    report = ingest(args.logs, args.out, options, sequence=args.sequence, **_engine_kwargs(args))
    print(report.summary())


def _list_topics(args) -> None:
    """Each recording's topics (schema, encoding, count, role) and its TF tree."""
    from ingest.recording import find_recording, list_recording_topics, scan_recording, tf_tree

    for path in args.logs:
        rec = find_recording(path, args.kinds, args.reader)
        topics = list_recording_topics(rec)
        files = f" ({rec.kind}, {len(rec.files)} files)" if rec.kind != "mcap" else ""
        print(f"{path}:{files}")
        for t in topics:
            count = "?" if t.message_count is None else str(t.message_count)
            print(
                f"  {t.topic:<32} {t.schema_name:<42} {t.message_encoding:<9} {count:>7} msgs  {t.role or ''}"
            )
        if any(t.role == "tf" for t in topics):
            try:
                tree = tf_tree(scan_recording(rec, salvage=True, tf_only=True))
            except PoseConvGRUError as exc:  # a broken tree: say why, the topics stand
                print(f"  TF tree: {exc}")
                continue
            if tree is not None:
                print("  TF tree:")
                for line in tree.describe().splitlines():
                    print(f"    {line}")


class _usage(Exception):  # noqa: N801 - reads as a verb at the raise
    pass


def _add_inspect(sub) -> None:
    p = sub.add_parser(
        "inspect",
        help="summarise a store",
        description="Print each sequence of a store: frames, duration, resolution, bytes, pose "
        "coverage, speed and turn-rate statistics.",
    )
    p.add_argument("store", help="store path or pyarrow.fs URI")
    p.add_argument("--json", action="store_true", help="one JSON object per sequence")
    p.set_defaults(run=_run_inspect)


def _run_inspect(args) -> None:
    from ingest.inspect import inspect_store

    print(inspect_store(args.store, as_json=args.json))


def _add_verify(sub) -> None:
    p = sub.add_parser(
        "verify",
        help="re-check every checksum of a store",
        description="Re-hash every shard against the manifest (sha256) and read every shard. "
        "Exit 0 when all match, 1 on any mismatch (the message lists them).",
    )
    p.add_argument("store", help="store path or pyarrow.fs URI")
    p.set_defaults(run=_run_verify)


def _run_verify(args) -> None:
    from core.store import ClipStore

    store = ClipStore.open(args.store, verify=True)
    for seq in store.sequences:
        store.frame_ids(seq)  # opens every shard: schema and row counts checked
    n = len(store.manifest.shards)
    print(
        f"{args.store}: ok, {n} shard(s) of {len(store.sequences)} sequence(s) match the manifest"
    )


def _add_synth(sub) -> None:
    p = sub.add_parser(
        "synth",
        help="render synthetic driving sequences in the KITTI layout",
        description="Render camera sequences of a procedural driving world with exact "
        "ground-truth poses into a KITTI odometry folder (then `ingest kitti` it). With "
        "--follow, each sequence moves exactly along a given KITTI pose file.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--out", type=_local_dir, required=True, help="KITTI-layout folder to write")
    p.add_argument("--sequences", type=int, default=1, help="number of generated sequences")
    p.add_argument("--frames", type=int, default=200, help="frames per sequence")
    p.add_argument("--size", default="640x192", help="WIDTHxHEIGHT of the frames")
    p.add_argument("--seed", type=int, default=0, help="seed of the first sequence (+1 each)")
    p.add_argument("--follow", nargs="+", type=Path, help="KITTI pose file(s) to follow")
    p.add_argument("--start", type=int, default=0, help="first pose of --follow files to use")
    p.add_argument("--stride", type=int, default=1, help="take every STRIDE-th pose of --follow")
    p.add_argument("--first-name", type=int, default=0, help="number of the first sequence")
    p.add_argument(
        "--format",
        choices=["kitti", "mcap"],
        default="kitti",
        help="kitti: OUT/sequences/NN + OUT/poses/NN.txt (default); mcap: OUT/NN.mcap with "
        "JPEG frames, a ground-truth pose topic and the calibration (foxglove schemas)",
    )
    p.add_argument(
        "--workers",
        type=int,
        default=1,
        help="processes rendering at once (a long sequence is split between them)",
    )
    p.add_argument(
        "--world",
        choices=["train", "heldout", "classic", "train-roadside"],
        default="train",
        help="world family each sequence's look is drawn from: train (default), heldout (its "
        "own textures, objects and camera range, never drawn for training), classic (the "
        "original unrandomised world) or train-roadside (train, with how far the roadside "
        "stands back and how dense it is drawn too); see docs/synthetic-world.md",
    )
    p.add_argument(
        "--looks",
        type=int,
        default=None,
        metavar="K",
        help="draw the appearance (textures, objects, camera, light, sensor, traffic density) "
        "from a pool of K looks: seed S looks like seed S mod K, its drive stays its own "
        "(default: every seed its own look; the demo uses 4)",
    )
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(run=_run_synth)


def _run_synth(args) -> None:
    from tqdm import tqdm

    from ingest.from_kitti import parse_size
    from ingest.synth.generate import SynthJob, generate_many

    width, height = parse_size(args.size)
    names = (
        [(p.stem, p) for p in args.follow]
        if args.follow
        else [(f"{args.first_name + i:02d}", None) for i in range(args.sequences)]
    )
    _check_synth_target(args.out, names)
    jobs = [
        SynthJob(
            name,
            num_frames=args.frames,
            width=width,
            height=height,
            seed=args.seed + i,
            pose_file=pose_file,
            start=args.start,
            stride=args.stride,
            world=args.world,
            looks=args.looks,
        )
        for i, (name, pose_file) in enumerate(names)
    ]
    total = sum(len(job.poses()) for job in jobs)
    # Frames, not sequences, are shared out: a long sequence keeps every worker busy too.
    with tqdm(
        total=total, desc="render", unit="frame", disable=True if args.quiet else None
    ) as bar:
        generate_many(
            args.out,
            jobs,
            fmt=args.format,
            workers=args.workers,
            progress=bar,
            done=lambda path: tqdm.write(f"wrote {path}"),
        )


def _check_synth_target(out: Path, names: list[tuple[str, Path | None]]) -> None:
    """Before anything is rendered: each sequence's name (a --follow file's stem names
    OUT/sequences/NAME/ and OUT/poses/NAME.txt, which `ingest kitti` then stores under that
    name: the store's rule) and OUT itself (a folder, or none yet)."""
    from core.out_path import check_out
    from core.store.writer import check_sequence_name

    for name, pose_file in names:
        what = f"--follow {pose_file}: sequence name" if pose_file else "sequence name"
        check_sequence_name(name, what)
    check_out(out, "--out")


def _local_dir(value: str) -> Path:
    """--out of `ingest synth`: a local folder (it renders KITTI folders and MCAP files, which
    `ingest kitti|mcap` then read). A URI is refused here, before Path() folds "s3://b/s" into
    a local folder named "s3:" and the command reports files it did not upload."""
    if "://" in value or value.startswith(_URI_LIKE):
        raise argparse.ArgumentTypeError(
            f"{value}: ingest synth renders into a local folder; ingest what it renders with "
            "`ingest kitti|mcap ... --out s3://bucket/store`"
        )
    return Path(value)


_URI_LIKE = ("s3:", "gs:", "gcs:", "hdfs:", "abfs:")


def _store_out(value: str) -> str:
    """--out of `ingest kitti|mcap`: a local folder or a pyarrow.fs URI, kept as a string (a
    Path() would fold "s3://b/s" into a local folder "s3:/b/s")."""
    if "://" not in value and value.startswith(_URI_LIKE):
        raise argparse.ArgumentTypeError(
            f"{value}: a storage URI needs two slashes (s3://bucket/store); a local folder "
            "cannot be named like a URI scheme"
        )
    return value


def _split(values: list[str] | None) -> list[str] | None:
    """Accept both `--sequences 00 01` and `--sequences 00,01`."""
    if not values:
        return None
    return [v for item in values for v in item.split(",") if v]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="ingest",
        description="Turn camera logs into a sharded Arrow clip store for PoseConvGRU.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _add_kitti(sub)
    _add_mcap(sub)
    _add_rosbag(sub)
    _add_synth(sub)
    _add_inspect(sub)
    _add_verify(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        args.run(args)
    except PoseConvGRUError as exc:
        print(f"ingest {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except _usage as exc:
        print(str(exc), file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"ingest {args.command}: interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
