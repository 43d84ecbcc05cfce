"""``python -m trainer.main``: train PoseConvGRU from a TOML config.

This release trains in one process; the same command becomes the Ray Train + DDP entry point.
Exit codes: 0 done, 1 bad input (config, store), 2 usage, 130 interrupted.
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
  python -m trainer.main --config configs/paper.toml --set optim.lr=3e-4 --set model.variant=onlyCNN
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
    p.add_argument("--run-dir", help="where checkpoints and metrics go (run_dir)")
    p.add_argument("--epochs", type=int, help="number of epochs (epochs)")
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
    try:
        from trainer.loop import train

        cfg = load_config(args.config, overrides)
        train(cfg)
    except PoseConvGRUError as exc:
        print(f"trainer: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("trainer: interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
