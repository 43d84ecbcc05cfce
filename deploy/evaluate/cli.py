"""The ``evaluate`` command: one parser per subcommand, each calling one library function.

Exit codes: 0 success, 1 a known error (bad input; the message names the file), 2 a usage
error, 130 interrupted.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from core import metric_registry
from core.errors import PoseConvGRUError
from core.metrics import ALIGNMENTS
from core.text import t_rel_words

EPILOG = """\
examples:
  evaluate poses --gt ../shared/data/kitti_poses/09.txt --est results/09.txt
  evaluate poses --gt kitti/poses --est results/ --align sim3      # monocular: scale unknown
  evaluate poses --gt gt.tum --est est.tum --json
  evaluate checkpoint runs/gru/epoch_0089 --store shards/ --sequences 03 04 05 --out eval/
  evaluate serve runs/gru --db eval.sqlite          # score each new epoch's checkpoint, once
  evaluate serve s3://bucket/runs/gru --db eval.sqlite     # a run directory on object storage
  evaluate nightly --config deploy/nightly/nightly.toml   # exit 3 on a regression
  evaluate report runs/gru --db eval.sqlite               # runs/gru/report/report.html

exit codes: 0 ok, 1 bad input (message names the file), 2 usage error, 3 nightly regression,
130 interrupted
"""


def _add_poses(sub) -> None:
    p = sub.add_parser(
        "poses",
        help="KITTI metrics of pose files",
        description="Score estimated trajectories against ground truth with the KITTI odometry "
        "metric (t_rel %%, r_rel deg/100 m over 100-800 m segments), ATE and the errors by "
        "length and speed. KITTI files (12 or 13 columns) or TUM files; files or folders.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--gt", type=Path, required=True, help="ground-truth file or folder")
    p.add_argument("--est", type=Path, required=True, help="estimated file or folder")
    p.add_argument(
        "--align",
        choices=ALIGNMENTS,
        default="none",
        help="align the estimate first: none, scale (least squares), se3, sim3 (Umeyama); the "
        "table always shows t_rel after scale alignment and the fitted scale beside it",
    )
    p.add_argument("--json", action="store_true", help="one JSON object per sequence, a line each")
    p.set_defaults(run=_run_poses)


def _run_poses(args) -> int:
    from deploy.evaluate.poses import evaluate_poses, table

    scores = evaluate_poses(args.gt, args.est, args.align)
    if args.json:
        for s in scores:
            print(json.dumps(s.as_dict()))
    else:
        print(table(scores))
    return 0


def _add_checkpoint(sub) -> None:
    p = sub.add_parser(
        "checkpoint",
        help="run a checkpoint over store sequences and score it",
        description="Run a trained checkpoint over whole store sequences (windows of the run's "
        "clip length T overlapping by one frame; --state reset starts each from the zero state "
        "as training did, carry streams the state on), compose the trajectories, write them as "
        "KITTI pose files and print their KITTI metrics.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    # str, not Path: Path() would fold a URI's "//"
    p.add_argument("checkpoint", help="checkpoint directory or URI (RUN_DIR/epoch_NNNN)")
    p.add_argument("--store", required=True, help="clip store path or URI")
    p.add_argument("--sequences", nargs="+", help="default: the run's validation sequences")
    p.add_argument("--out", type=Path, required=True, help="folder for the NN.txt trajectories")
    p.add_argument("--align", choices=ALIGNMENTS, default="none")
    p.add_argument("--state", choices=["reset", "carry"], default="reset")
    p.add_argument("--json", action="store_true", help="one JSON object per sequence, a line each")
    p.set_defaults(run=_run_checkpoint)


def _check_names(specs: list[str] | None, what: str = "sequence name") -> None:
    """Sequence names (or slices) name the trajectory files (``OUT/NAME.txt``, a report's
    figures): each by the store's rule, before anything is written."""
    from core.store.slices import parse_sequence
    from core.store.writer import check_sequence_name

    for spec in specs or ():
        check_sequence_name(parse_sequence(spec).name, what)


def _run_checkpoint(args) -> int:
    from core.out_path import check_out
    from core.store import ClipStore
    from deploy.evaluate.checkpoint import evaluate_checkpoint

    _check_names(args.sequences)
    check_out(args.out, "--out", [args.checkpoint])
    store = ClipStore.open(args.store)
    for spec in args.sequences or ():
        store.num_frames(spec)  # a name the store lacks fails here, before --out is made
    scores = evaluate_checkpoint(
        args.checkpoint, args.store, args.sequences, args.out, args.align, args.state
    )
    for s in scores:
        if args.json:
            print(json.dumps(s.as_dict()))
        elif s.result is None:
            print(f"{s.sequence}: {s.frames} frames -> {s.path} (no ground truth to score)")
        else:
            r = s.result
            # t_rel with its scale view, then every other registered metric (r_rel, ATE, ...)
            rest = metric_registry.phrases(metric_registry.after_t_rel(), r.value)
            print(
                f"{s.sequence}: {t_rel_words(r.t_rel, r.t_rel_scale_aligned, r.scale_fit, 3)}"
                f"{rest}  ({r.segments} segments) -> {s.path}"
            )
    return 0


def _add_serve(sub) -> None:
    p = sub.add_parser(
        "serve",
        help="score every checkpoint of a run as it appears",
        description="Watch RUN_DIR for epoch checkpoints (complete ones: meta.json written) and "
        "score each exactly once into an SQLite database, even with several services or "
        "restarts; a checkpoint that does not load is recorded as failed, not retried.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("run_dir", help="the run directory, a path or URI (holds epoch_NNNN/)")
    p.add_argument("--db", type=Path, required=True, help="SQLite database file (created)")
    p.add_argument("--store", help="store to score on (default: the run's)")
    p.add_argument("--sequences", nargs="+", help="default: the run's validation sequences")
    p.add_argument("--interval", type=float, default=10.0, help="seconds between scans")
    p.add_argument("--once", action="store_true", help="one pass, then exit")
    p.set_defaults(run=_run_serve)


def _run_serve(args) -> int:
    from core.out_path import check_out
    from deploy.evaluate.service import serve

    _check_names(args.sequences)
    check_out(args.db, "--db", kind="file")
    serve(args.run_dir, args.db, args.store, args.sequences, args.interval, args.once)
    return 0


def _add_nightly(sub) -> None:
    p = sub.add_parser(
        "nightly",
        help="score the newest checkpoints, compare with earlier nights",
        description="Score the newest checkpoint of every configured run on the registered eval "
        "stores, store the night in the eval database, compare each tracked metric with the "
        "previous night and the best so far, and exit 3 when one regresses by more than the "
        "threshold (each regression is named: run, store, sequence, metric).",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--config", type=Path, required=True, help="nightly TOML (see deploy/nightly/)")
    p.set_defaults(run=_run_nightly)


def _run_nightly(args) -> int:
    from deploy.evaluate.nightly import EXIT_REGRESSION, run_nightly

    _check_nightly(args.config)
    r = run_nightly(args.config)
    # t_rel with its scale view, r_rel, and the metrics registered beyond the KITTI ones (ATE
    # is in the night's summary.md)
    shown = [metric_registry.get("r_rel"), *metric_registry.extras()]
    for row in r.rows:
        words = t_rel_words(row["t_rel"], row["t_rel_scale_aligned"], row["scale_fit"], 3)
        print(
            f"{row['run']} epoch {row['epoch']} {row['store']}/{row['sequence']}: "
            f"{words}{metric_registry.phrases(shown, row.get)}"
        )
    print(f"compared with: {r.compared_with or 'no earlier night'}")
    for line in r.regressions:
        print(f"evaluate nightly: regression: {line}", file=sys.stderr)
    return EXIT_REGRESSION if r.regressions else 0


def _check_nightly(path: Path) -> None:
    """The nightly config's names (each run's and store's name is a folder of the night:
    OUT/NIGHT/RUN/STORE/; the sequences name its files) and its ``out`` and ``db``, checked
    before the night writes anything."""
    from core.out_path import check_out
    from core.store.writer import check_sequence_name
    from deploy.evaluate.nightly import NightlyConfig

    cfg = NightlyConfig.load(path)
    for key, tables in (("runs", cfg.runs), ("stores", cfg.stores)):
        for i, table in enumerate(tables):
            check_sequence_name(table["name"], f"{path}: {key}[{i}].name")
            _check_names(table.get("sequences"), f"{path}: {key}[{i}].sequences: sequence name")
    check_out(cfg.out, f"{path}: out")
    check_out(cfg.db, f"{path}: db", kind="file")


def _add_report(sub) -> None:
    p = sub.add_parser(
        "report",
        help="static HTML report of a run, with figures",
        description="Write RUN_DIR/report/report.html: the KITTI metrics per epoch and sequence "
        "from the eval database (best epoch marked), the baselines on the same sequences, "
        "trajectories (x-z) against ground truth and baselines, errors vs path length and "
        "speed, and the loss curves, as PNGs beside the page.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("run_dir", help="the run directory (path or pyarrow.fs URI)")
    p.add_argument("--db", type=Path, required=True, help="the eval database")
    p.add_argument("--store", help="default: the run's")
    p.add_argument("--sequences", nargs="+", help="default: the scored ones")
    p.add_argument("--out", type=Path, help="default: RUN_DIR/report")
    p.set_defaults(run=_run_report)


def _run_report(args) -> int:
    from core.out_path import check_out
    from deploy.evaluate.report import write_report

    _check_names(args.sequences)
    check_out(args.out, "--out")
    check_out(args.db, "--db", kind="file")
    path = write_report(args.run_dir, args.db, args.store, args.sequences, args.out)
    print(f"wrote {path}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="evaluate",
        description="Evaluate visual odometry: KITTI metrics of trajectories.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = p.add_subparsers(dest="command", required=True)
    _add_poses(sub)
    _add_checkpoint(sub)
    _add_serve(sub)
    _add_nightly(sub)
    _add_report(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.run(args)
    except PoseConvGRUError as exc:
        print(f"evaluate {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"evaluate {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
