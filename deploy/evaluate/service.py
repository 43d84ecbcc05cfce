"""``evaluate serve RUN_DIR``: score every checkpoint a run writes, exactly once.

Watches ``RUN_DIR/epoch_*/meta.json`` (meta.json is written last, so a checkpoint being written
is not picked up half-done); RUN_DIR is a path or a ``pyarrow.fs`` URI
(``s3://bucket/runs/gru``), listed and read through ``trainer.checkpoint``. For each checkpoint
not yet in the database it claims it (:meth:`EvalDB.claim`), runs :func:`evaluate_checkpoint`
on the held-out sequences (default: the run's validation sequences), and records every
registered metric (``core.metric_registry``: the KITTI numbers and any beyond them) per
sequence; a checkpoint that does not load is recorded as ``failed`` with the reason
and never retried. After each scored checkpoint the run's best epoch by mean t_rel is reported.
Several services may watch the same run against one database: the claim makes each checkpoint
scored once. A checkpoint whose meta.json is there but not yet its state.pt (Ray copies the
files in no set order) is left for the next pass.

Trajectories go to ``RUN_DIR/eval/epoch_NNNN/`` (of a URI: written in the run's local working
folder, :func:`trainer.checkpoint.work_dir`, then uploaded there).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

from core import metric_registry
from core.evaldb import EvalDB
from core.text import t_rel_words
from trainer import checkpoint as ckpt

# Before a checkpoint whose state.pt does not match its meta.json is recorded as failed, it is
# looked at again after each of these waits (s): a copy in progress finishes in that time.
ARRIVAL_WAITS_S = (1.0, 2.0, 4.0, 8.0)


@dataclass
class ServeReport:
    scored: list[int] = field(default_factory=list)
    failed: list[int] = field(default_factory=list)
    skipped: int = 0
    best: tuple[int, float] | None = None
    damaged: list[str] = field(default_factory=list)  # checkpoints whose meta.json is damaged


def score_checkpoint(
    db: EvalDB,
    run: str,
    directory: ckpt.Location,
    listed_as: ckpt.Location,
    store: str | None,
    sequences: list[str] | None,
    out: Path,
    publish: ckpt.Location | None = None,
) -> tuple[int, str, list | str | None]:
    """Claim, score and record one complete checkpoint: ``(epoch, status, detail)`` with status
    ``"skipped"`` (another scorer has it), ``"failed"`` (detail: why it did not load) or
    ``"done"`` (detail: the per-sequence scores). ``listed_as``: its path or URI in the run
    directory, as the database records it; ``store`` None uses the run's. ``publish``: where
    the trajectories written under ``out`` are uploaded (and recorded) to, if anywhere."""
    from deploy.evaluate.checkpoint import evaluate_checkpoint

    meta = ckpt.read_meta(directory)
    epoch, sha = int(meta["epoch"]), str(meta["sha256"])
    if not db.claim(run, epoch, sha, ckpt.describe(listed_as)):
        return epoch, "skipped", None
    waits = iter(ARRIVAL_WAITS_S)
    while True:
        try:
            scores = evaluate_checkpoint(directory, store, sequences, out)
            break
        except ckpt.IncompleteCheckpointError as exc:
            # Still arriving (Ray may copy meta.json before state.pt) or damaged: a failed row
            # is never retried, so wait and look again before recording one.
            wait = next(waits, None)
            if wait is None:
                why = (
                    f"{exc} (still so after {len(ARRIVAL_WAITS_S) + 1} tries over "
                    f"{sum(ARRIVAL_WAITS_S):g} s)"
                )
                db.fail(run, epoch, sha, why)
                return epoch, "failed", why
            time.sleep(wait)
        except ckpt.CheckpointError as exc:  # not ours, or refused by torch.load: final
            db.fail(run, epoch, sha, str(exc))
            return epoch, "failed", str(exc)
    if publish is not None:
        files = [Path(s.path).name for s in scores]
        ckpt.publish(out, publish, files)
        for s, f in zip(scores, files, strict=True):
            s.path = ckpt.describe(ckpt.join(publish, f))
    db.record(run, epoch, sha, [s.as_dict() for s in scores])
    return epoch, "done", scores


def _run_dir(run_dir: str | Path) -> ckpt.Location:
    return run_dir if ckpt.is_uri(run_dir) else Path(run_dir)


def _eval_out(run_dir: ckpt.Location, name: str) -> tuple[Path, ckpt.Location | None]:
    """(local folder to write checkpoint ``name``'s trajectories in, where to upload them):
    RUN_DIR/eval/NAME itself for a local run, else the working folder's, then RUN_DIR's."""
    local = ckpt.work_dir(run_dir) / "eval" / name
    return local, (ckpt.join(run_dir, "eval", name) if ckpt.is_uri(run_dir) else None)


def score_once(
    run_dir: str | Path,
    db: EvalDB,
    store: str | None = None,
    sequences: list[str] | None = None,
    out_root: str | Path | None = None,
    log=print,
    noted: set[str] | None = None,
) -> ServeReport:
    """One pass over the run's complete checkpoints (``run_dir``: a path or URI). A checkpoint
    whose meta.json is damaged is named in a line (once per checkpoint over the passes that
    share ``noted``) and skipped: without a readable meta.json it has no content hash to be
    recorded under, and is looked at again next pass (a copy in progress reads whole then)."""
    run_dir = _run_dir(run_dir)
    run = ckpt.name(run_dir)
    report = ServeReport()
    noted = set() if noted is None else noted
    for d in reversed(ckpt.listed(run_dir)):  # oldest first
        try:
            ckpt.read_meta(d)
        except ckpt.DamagedMetaError as exc:
            report.damaged.append(ckpt.name(d))
            if ckpt.describe(d) not in noted:
                noted.add(ckpt.describe(d))
                log(f"evaluate serve: {run} {ckpt.name(d)}: skipped: {exc}")
            continue
        except ckpt.CheckpointError:
            continue  # still being written (no meta.json yet) or not ours
        if not ckpt.exists(ckpt.join(d, ckpt.STATE)):
            # Ray Train copies a checkpoint's files in no set order: on object storage
            # meta.json can land first. Not yet whole: the next pass takes it.
            continue
        out, publish = _eval_out(run_dir, ckpt.name(d))
        if out_root:
            out, publish = Path(out_root) / ckpt.name(d), None
        epoch, status, detail = score_checkpoint(db, run, d, d, store, sequences, out, publish)
        if status == "skipped":
            report.skipped += 1
        elif status == "failed":
            report.failed.append(epoch)
            log(f"evaluate serve: {run} epoch {epoch}: failed: {detail}")
        else:
            report.scored.append(epoch)
            # t_rel with its scale view, then the metrics registered beyond the KITTI ones
            line = ", ".join(
                f"{s.sequence}{' (generalisation)' if s.split == 'generalisation' else ''} "
                f"{t_rel_words(r.t_rel, r.t_rel_scale_aligned, r.scale_fit)}"
                f"{metric_registry.phrases(metric_registry.extras(), r.value)}"
                for s in detail
                if (r := s.result) is not None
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
    score it again) and return, for the run's metrics, the mean per split of every registered
    metric ``during_training`` (``val_t_rel``, ``gen_r_rel``, ...). ``run_dir``: a path or
    URI."""
    run_dir = _run_dir(run_dir)
    # Named from Ray's path: as_directory() of a checkpoint on object storage is a download
    # into a temporary folder of another name.
    name = ckpt.name(checkpoint.path)
    out, publish = _eval_out(run_dir, name)
    with checkpoint.as_directory() as d:
        edb = EvalDB(db)
        try:
            _, status, scores = score_checkpoint(
                edb,
                ckpt.name(run_dir),
                Path(d),
                ckpt.join(run_dir, name),
                store,
                sequences,
                out,
                publish,
            )
        finally:
            edb.close()
    if status != "done":
        return {}
    out = {}
    # val_*: the validation split's means; gen_*: the generalisation test's (held-out world
    # family), reported beside it and never used to select.
    for prefix, split in (("val", "validation"), ("gen", "generalisation")):
        scored = [
            s.result
            for s in scores
            if s.result is not None and s.result.segments and (s.split or "validation") == split
        ]
        if not scored:
            continue
        for m in metric_registry.registered():
            # NaN: no value (scale_fit of an estimate that stood still): left out of the mean
            mean = metric_registry.mean_of_values(r.value(m.name) for r in scored)
            if m.during_training and mean is not None:
                out[f"{prefix}_{m.name}"] = mean
    return out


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
    noted: set[str] = set()  # damaged checkpoints already named: one line each, not per pass
    try:
        while True:
            r = score_once(run_dir, db, store, sequences, log=log, noted=noted)
            total.scored += r.scored
            total.failed += r.failed
            total.skipped += r.skipped
            total.damaged = r.damaged
            total.best = r.best
            if once:
                return total
            time.sleep(interval_s)
    finally:
        db.close()
