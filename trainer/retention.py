"""Which checkpoints a run keeps: the newest ``checkpoint.keep`` plus the best ones by the
eval service's scores (Ray's own ``num_to_keep`` is off, as it knows only the newest)."""

from __future__ import annotations

from pathlib import Path

from trainer import checkpoint as ckpt
from trainer.config import TrainConfig


def apply_retention(cfg: TrainConfig, log=print) -> list[int]:
    """Prune the run's checkpoints to ``checkpoint.keep`` newest plus the best ones (see
    ``trainer.checkpoint.retained``), asking the eval database (``eval.db``) for its scores and
    what it has not scored yet. Rank 0 calls it after every epoch, the driver once more after
    ``fit()`` (when every scoring task is done); Ray's own ``num_to_keep`` is off, as it knows
    only the newest."""
    run_dir: ckpt.Location = cfg.run_dir if ckpt.is_uri(cfg.run_dir) else Path(cfg.run_dir)
    scores = settled = None
    if cfg.eval.db:
        from core.evaldb import EvalDB  # the eval service's verdicts, read only

        db = EvalDB(cfg.eval.db)
        try:
            scores, settled = db.retention(ckpt.name(run_dir))
        finally:
            db.close()
    gone = ckpt.prune(run_dir, cfg.checkpoint.keep, scores, settled, log)
    if gone:
        log(f"trainer: pruned checkpoints of epoch(s) {', '.join(map(str, gone))}")
    return gone
