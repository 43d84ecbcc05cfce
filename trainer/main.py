"""``python -m trainer.main``: train PoseConvGRU from a TOML config, data-parallel on Ray Train.

The same command runs directly (a private Ray instance starts) and under
``ray job submit --working-dir . -- python -m trainer.main ...`` (it joins that cluster).
Exit codes: 0 done, 1 bad input (config, store, checkpoint) or a failed run, 2 usage,
130 interrupted.
"""

from __future__ import annotations

import argparse
import json
import sys

from core.errors import PoseConvGRUError
from trainer.config import load_config

EPILOG = """\
examples:
  python -m trainer.main --config configs/cpu-demo.toml --store demo-out/store --run-dir demo-out/run
  python -m trainer.main --config configs/paper-onlycnn.toml --run-dir /runs/cnn            # stage 1
  python -m trainer.main --config configs/paper.toml --init-from /runs/cnn/epoch_0089 --run-dir /runs/gru
  python -m trainer.main --config configs/paper.toml --store s3://bucket/kitti-store \\
      --run-dir s3://bucket/runs/gru      # checkpoints and metrics on object storage
  ray job submit --working-dir . -- python -m trainer.main --config configs/paper.toml \\
      --store /data/kitti-store --run-dir /shared/runs/paper --workers 8

A rerun with the same --run-dir resumes from its newest valid checkpoint.
"""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m trainer.main",
        description="Train PoseConvGRU on a clip store. Settings: paper defaults < --config TOML "
        "< --set overrides < the flags below.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--config", help="TOML run config (see configs/)")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config value, e.g. optim.lr=1e-4",
    )
    p.add_argument("--store", help="clip store path or URI (data.store)")
    p.add_argument("--run-dir", help="where checkpoints and metrics go: a path or URI (run_dir)")
    p.add_argument("--epochs", type=int, help="number of epochs (epochs)")
    p.add_argument(
        "--workers", type=int, help="data-parallel Ray Train workers (scaling.num_workers)"
    )
    p.add_argument(
        "--init-from",
        metavar="CHECKPOINT",
        help="initialise the encoder from a checkpoint (init_from)",
    )
    p.add_argument(
        "--local", action="store_true", help="train in this process without Ray (world size 1)"
    )
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.add_argument(
        "-v",
        "--verbose",
        action="store_true",
        help="Ray's own INFO lines too (controller, worker group, validation tasks); "
        "by default only its warnings and errors",
    )
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    overrides = list(args.set)
    if args.store:
        overrides.append(f"data.store={json.dumps(args.store)}")
    if args.run_dir:
        overrides.append(f"run_dir={json.dumps(args.run_dir)}")
    if args.epochs is not None:
        overrides.append(f"epochs={args.epochs}")
    if args.workers is not None:
        overrides.append(f"scaling.num_workers={args.workers}")
    if args.init_from:
        overrides.append(f"init_from={json.dumps(args.init_from)}")
    try:
        cfg = load_config(args.config, overrides)
        return train(cfg, local=args.local, progress=not args.quiet, verbose=args.verbose)
    except PoseConvGRUError as exc:
        print(f"trainer: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("trainer: interrupted", file=sys.stderr)
        return 130
    return 0


def train(cfg, local: bool = False, progress: bool = True, verbose: bool = False) -> int:
    """One library call per command: train ``cfg``; 0 when it finished, 1 when it failed.
    ``verbose``: Ray's INFO lines too (see ``trainer.launch``)."""
    from core.store import ClipStore
    from trainer.config import check_against_store

    check_names_and_run_dir(cfg)  # before anything is written: nothing is left behind
    # A wrong store path or sequence name fails here, in one line, not in a Ray worker.
    check_against_store(cfg, ClipStore.open(cfg.data.store))
    from trainer.runlog import check_run_dir

    check_run_dir(cfg.run_dir)  # a damaged metrics.jsonl: one line here, not a worker failure
    if local:
        from trainer.launch import write_run_config
        from trainer.loop import LocalContext, run

        write_run_config(cfg)
        run(cfg, LocalContext(cfg.run_dir))
        return 0
    from trainer import checkpoint as ckpt
    from trainer.launch import fit

    result = fit(cfg, progress=progress, verbose=verbose)
    if result.error is not None:
        print(f"trainer: error: the run failed: {result.error}", file=sys.stderr)
        return 1
    best = result.checkpoint
    # Named in RUN_DIR's own terms (Ray's path has no scheme when RUN_DIR is a URI).
    where = ckpt.join(cfg.run_dir, ckpt.name(best.path)) if best else "none"
    print(f"trainer: done; last checkpoint {where}")
    return 0


def check_names_and_run_dir(cfg) -> None:
    """Every sequence name of the config by the store's rule (they name files: the eval
    service's ``RUN_DIR/eval/epoch_NNNN/NAME.txt``), and ``run_dir``: not a file, not the store
    or inside it; a URI's last part names the run (Ray's run name), so it must be one."""
    from core.errors import StoreError
    from core.out_path import OutPathError, check_out
    from core.store.slices import parse_sequence
    from core.store.writer import check_sequence_name
    from trainer import checkpoint as ckpt
    from trainer.config import SPLITS

    for field_name, get in SPLITS:
        for spec in get(cfg):
            try:
                name = parse_sequence(spec).name
            except StoreError:
                continue  # a malformed slice: check_against_store names the field and the form
            check_sequence_name(name, f"config field {field_name}: sequence name")
    run_dir = cfg.run_dir
    if ckpt.is_uri(run_dir) and ckpt.name(run_dir) in ("", ".", ".."):
        raise OutPathError(
            f"run_dir {run_dir}: names no run folder; give one below the bucket, e.g. "
            "s3://bucket/runs/NAME"
        )
    check_out(run_dir, "run_dir", [cfg.data.store, cfg.init_from])


if __name__ == "__main__":
    sys.exit(main())
