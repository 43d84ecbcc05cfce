"""``evaluate serve RUN_DIR``: score every checkpoint a run writes, exactly once.

Watches ``RUN_DIR/epoch_*/meta.json`` (meta.json is written last, so a checkpoint being written
is not picked up half-done). For each checkpoint not yet in the database it claims it
(:meth:`EvalDB.claim`), runs :func:`evaluate_checkpoint` on the held-out sequences (default: the
run's validation sequences), and records the KITTI numbers per sequence; a checkpoint that does
not load is recorded as ``failed`` with the reason and never retried. After each scored
checkpoint the run's best epoch by mean t_rel is reported. Several services may watch the same
run against one database: the claim makes each checkpoint scored once.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

from deploy.evaluate.db import EvalDB
from trainer import checkpoint as ckpt


@dataclass
class ServeReport:
    scored: list[int] = field(default_factory=list)
    failed: list[int] = field(default_factory=list)
    skipped: int = 0
    best: tuple[int, float] | None = None


def score_once(
    run_dir: str | Path,
    db: EvalDB,
    store: str | None = None,
    sequences: list[str] | None = None,
    out_root: str | Path | None = None,
    log=print,
) -> ServeReport:
    """One pass over the run's complete checkpoints."""
    from deploy.evaluate.checkpoint import evaluate_checkpoint

    run_dir = Path(run_dir)
    run = run_dir.name
    report = ServeReport()
    for d in reversed(ckpt.listed(run_dir)):  # oldest first
        try:
            meta = ckpt.read_meta(d)
        except ckpt.CheckpointError:
            continue  # still being written (no meta.json yet) or not ours
        epoch, sha = int(meta["epoch"]), str(meta["sha256"])
        if not db.claim(run, epoch, sha, str(d)):
            report.skipped += 1
            continue
        try:
            state_store = store or _run_store(d)
            out = Path(out_root or run_dir / "eval") / d.name
            scores = evaluate_checkpoint(d, state_store, sequences, out)
        except ckpt.CheckpointError as exc:
            db.fail(run, epoch, sha, str(exc))
            report.failed.append(epoch)
            log(f"evaluate serve: {run} epoch {epoch}: failed: {exc}")
            continue
        db.record(run, epoch, sha, [s.as_dict() for s in scores])
        report.scored.append(epoch)
        line = ", ".join(
            f"{s.sequence} t_rel {s.result.t_rel:.2f} %" for s in scores if s.result is not None
        )
        log(f"evaluate serve: {run} epoch {epoch}: {line or 'no sequence with ground truth'}")
    report.best = db.best_epoch(run)
    if report.scored and report.best:
        log(
            f"evaluate serve: {run}: best epoch {report.best[0]} (mean t_rel {report.best[1]:.2f} %)"
        )
    return report


def validate_checkpoint(
    checkpoint, run_dir: str, db: str, store: str, sequences: list[str]
) -> dict:
    """Ray Train ``ValidationConfig`` function: score one reported checkpoint into the eval
    database (claimed like :func:`score_once` does, so a service watching the same run does not
    score it again) and return its mean KITTI numbers for the run's metrics."""
    from deploy.evaluate.checkpoint import evaluate_checkpoint

    with checkpoint.as_directory() as d:
        d = Path(d)
        meta = ckpt.read_meta(d)
        epoch, sha, run = int(meta["epoch"]), str(meta["sha256"]), Path(run_dir).name
        edb = EvalDB(db)
        try:
            if not edb.claim(run, epoch, sha, str(Path(run_dir) / d.name)):
                return {}
            try:
                out = Path(run_dir) / "eval" / ckpt.dir_name(epoch)
                scores = evaluate_checkpoint(d, store, sequences, out)
            except ckpt.CheckpointError as exc:
                edb.fail(run, epoch, sha, str(exc))
                return {}
            edb.record(run, epoch, sha, [s.as_dict() for s in scores])
        finally:
            edb.close()
    scored = [s.result for s in scores if s.result is not None and s.result.segments]
    if not scored:
        return {}
    return {
        "val_t_rel": sum(r.t_rel for r in scored) / len(scored),
        "val_r_rel": sum(r.r_rel for r in scored) / len(scored),
    }


def _run_store(directory: Path) -> str:
    from trainer.config import config_from_dict

    return config_from_dict(ckpt.load(directory)["config"]).data.store


def serve(
    run_dir: str | Path,
    db_path: str | Path,
    store: str | None = None,
    sequences: list[str] | None = None,
    interval_s: float = 10.0,
    once: bool = False,
    log=print,
) -> ServeReport:
    """Score new checkpoints every ``interval_s`` until interrupted (``once``: one pass)."""
    db = EvalDB(db_path)
    total = ServeReport()
    try:
        while True:
            r = score_once(run_dir, db, store, sequences, log=log)
            total.scored += r.scored
            total.failed += r.failed
            total.skipped += r.skipped
            total.best = r.best
            if once:
                return total
            time.sleep(interval_s)
    finally:
        db.close()
