"""What a run says: rank 0's metrics.jsonl and TensorBoard files, and the console lines (one
per epoch from the trainer, one per scored epoch from the eval service).

A damaged metrics.jsonl is named, never a traceback (:func:`read_records`). Its last line cut
short (the run was killed while appending it) is what a kill leaves: a (re)start drops it with
a line saying so (:func:`drop_cut_line`) and appends after it, so the records before it and
after it stay whole. Any other line that is not a record (not JSON, not an object with a
"kind", a field of another type) is damage from elsewhere: :class:`RunLogError` naming the file
and line, and the file is left as it is.
"""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path

from core.errors import PoseConvGRUError
from trainer import checkpoint as ckpt

METRICS = "metrics.jsonl"

RECORD_INTS = {
    "start": ("epochs", "start_epoch", "steps_per_epoch"),
    "step": ("epoch", "step"),
    "epoch": ("epoch", "step"),
}
"""The integer fields each kind of record has; every other field of these kinds is a number
(a loss, a rate, seconds, a time). A record of another kind needs only its "kind"."""

DAMAGED = (
    "the run's log is damaged there: move the file aside (a resumed run then starts a new "
    "one) or delete that line, and rerun"
)


class RunLogError(PoseConvGRUError):
    """A line of a run's metrics.jsonl (not its cut-short last one) is not a record."""


def _record(line: bytes, where: str, number: int) -> dict:
    """Line ``number`` (1-based) of the metrics.jsonl named ``where`` as a record, or
    :class:`RunLogError` saying what is wrong with it."""
    try:
        rec = json.loads(line)
    except UnicodeDecodeError:
        raise RunLogError(f"{where}: line {number}: not text (UTF-8); {DAMAGED}") from None
    except json.JSONDecodeError as exc:
        raise RunLogError(
            f"{where}: line {number}: not JSON ({exc.msg} at column {exc.colno}); {DAMAGED}"
        ) from None
    if not isinstance(rec, dict) or not isinstance(rec.get("kind"), str):
        got = "an object without a string kind" if isinstance(rec, dict) else type(rec).__name__
        raise RunLogError(f"{where}: line {number}: a JSON {got}, not a record; {DAMAGED}")
    kind = rec["kind"]
    if kind not in RECORD_INTS:
        return rec
    for key in RECORD_INTS[kind]:
        v = rec.get(key)
        if not isinstance(v, int) or isinstance(v, bool) or v < 0:
            what = "missing" if key not in rec else f"{repr(v)[:40]}"
            raise RunLogError(
                f"{where}: line {number}: {kind!r} record: {key!r} is {what}, expected an "
                f"integer >= 0; {DAMAGED}"
            )
    for key, v in rec.items():
        if key != "kind" and (not isinstance(v, (int, float)) or isinstance(v, bool)):
            raise RunLogError(
                f"{where}: line {number}: {kind!r} record: {key!r} is {repr(v)[:40]}, "
                f"expected a number; {DAMAGED}"
            )
    return rec


def read_records(path: Path, where: str | None = None) -> tuple[list[dict], int]:
    """The records of the metrics.jsonl at ``path`` (named ``where`` in messages, default the
    path), and the length in bytes of its whole lines. A last line without its newline (cut
    short by a kill, or being appended right now) is left out, unless it is a whole record;
    blank lines (where a cut line was dropped) are skipped. Any other line that is not a
    record: :class:`RunLogError` naming the file and the line."""
    where = where or str(path)
    data = path.read_bytes()
    end = data.rfind(b"\n") + 1
    lines = data[:end].split(b"\n")[:-1]
    records = [_record(ln, where, n) for n, ln in enumerate(lines, 1) if ln.strip()]
    tail = data[end:]
    if tail.strip():
        try:
            records.append(_record(tail, where, len(lines) + 1))
        except RunLogError:
            pass  # cut short (or arriving): not a record yet
    return records, end


def drop_cut_line(path: Path, where: str | None = None, log=print) -> None:
    """Make the metrics.jsonl at ``path`` safe to append to: check every line
    (:func:`read_records`) and end the last one. A whole last record without its newline gets
    one; a cut-short last line (a kill mid-append) is dropped, with a line saying so: blanked
    in place (spaces, then a newline), not cut off, so the bytes after it start where a
    reader following the file by offset (the progress bar) expects the next line."""
    where = where or str(path)
    if not path.is_file():
        return
    _, end = read_records(path, where)
    with open(path, "r+b") as f:
        f.seek(end)
        tail = f.read()
        if not tail:
            return
        if _is_record(tail):
            f.write(b"\n")
            return
        f.seek(end)
        f.write(b" " * (len(tail) - 1) + b"\n")
        f.seek(0)
        number = f.read(end).count(b"\n") + 1
    log(
        f"trainer: {where}: line {number} was cut short ({len(tail)} bytes: the run was "
        "stopped while writing it); dropped, the run's log goes on after it"
    )


def check_run_dir(run_dir: ckpt.Location) -> None:
    """:class:`RunLogError` when the run directory's metrics.jsonl (a path or URI; none is
    fine) has a damaged line: what a driver checks before it starts workers, so that the
    error is one line here rather than a worker's failure. Reads only (a cut-short last line
    is left for rank 0 to drop)."""
    remote = ckpt.join(run_dir, METRICS)
    if not ckpt.is_uri(run_dir) and not isinstance(run_dir, tuple):
        if Path(remote).is_file():
            read_records(Path(remote))
        return
    with tempfile.TemporaryDirectory(prefix="runlog-") as tmp:
        if ckpt.download(remote, Path(tmp) / METRICS):
            read_records(Path(tmp) / METRICS, ckpt.describe(remote))


def _is_record(data: bytes) -> bool:
    try:
        _record(data, "", 0)
    except RunLogError:
        return False
    return True


class RunLog:
    """metrics.jsonl (one JSON object per line: "start", "step", "epoch" records) and
    TensorBoard event files under RUN_DIR/tensorboard (``run_dir``: the local working folder
    when the run directory is a URI; :meth:`publish` copies :attr:`FILES` there). Disabled
    (``enabled=False``, every rank but 0) it writes nothing. Enabled, it first checks the
    metrics.jsonl a resumed run left (:func:`drop_cut_line`: :class:`RunLogError` for a
    damaged one, before anything is written)."""

    FILES = [METRICS, "tensorboard"]

    def __init__(self, run_dir: Path, enabled: bool, log=print):
        self.enabled = enabled
        self.path = run_dir / METRICS
        self.tb = None
        if enabled:
            drop_cut_line(self.path, log=log)
            from tensorboardX import SummaryWriter

            self.tb = SummaryWriter(str(run_dir / "tensorboard"))

    def write(self, record: dict, step: int | None = None) -> None:
        if not self.enabled:
            return
        with open(self.path, "a", encoding="utf-8") as f:
            f.write(json.dumps(record) + "\n")
        if self.tb is not None and step is not None:
            kind = record["kind"]
            for k, v in record.items():
                if isinstance(v, (int, float)) and k not in ("epoch", "step"):
                    self.tb.add_scalar(f"{kind}/{k}", v, step)
            self.tb.flush()

    def publish(self, run_dir: ckpt.Location) -> None:
        """Copy the files to ``run_dir`` where it is a URI (small files, whole each time);
        a local run directory is where they are written already."""
        if self.enabled and ckpt.is_uri(run_dir):
            ckpt.publish(self.path.parent, run_dir, RunLog.FILES)

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()

    @staticmethod
    def pull(run_dir: str, work: Path, log=print) -> None:
        """Start ``work`` from the run directory's metrics.jsonl (a resume elsewhere keeps the
        history); local files of an earlier run there are dropped, the run directory's copy
        being the one that counts. Checked as it comes (:func:`drop_cut_line`), naming the run
        directory's file."""
        work.mkdir(parents=True, exist_ok=True)
        for n in RunLog.FILES:
            p = work / n
            if p.is_dir():
                shutil.rmtree(p)
            elif p.exists():
                p.unlink()
        remote = ckpt.join(run_dir, METRICS)
        if ckpt.download(remote, work / METRICS):
            drop_cut_line(work / METRICS, ckpt.describe(remote), log)


def epoch_line(record: dict) -> str:
    """The console line of an "epoch" record: train loss, validation loss (beside the
    zero-motion baseline's on the same clips), throughput in frame pairs/s over every rank, the
    share of time spent waiting for data, the epoch's wall time."""
    val = (
        f"  val loss {record['val_loss']:.4f} (zero motion {record['val_zero_motion_loss']:.4f})"
        if "val_loss" in record
        else ""
    )
    return (
        f"epoch {record['epoch']:3d}  train loss {record['train_loss']:.4f}{val}  "
        f"{record['pairs_per_s']:.1f} pairs/s  data wait {record['data_wait_fraction']:.0%}"
        f"  {record['seconds']:.1f} s"
    )


def scored_line(epoch: int | str, metrics: dict) -> str:
    """The console line of an epoch the eval service scored (``metrics``: what the validator
    returned, ``val_t_rel`` % and ``val_r_rel`` deg/100 m means over the validation sequences,
    ``gen_*`` those of the generalisation test)."""
    parts = [
        f"{name} t_rel {metrics[f'{p}_t_rel']:.2f} %  r_rel {metrics[f'{p}_r_rel']:.2f} deg/100 m"
        for p, name in (("val", "val"), ("gen", "generalisation"))
        if f"{p}_t_rel" in metrics
    ]
    scores = ";  ".join(parts) or "no validation score (see the eval database)"
    return f"epoch {epoch:>3}  {scores}  (eval service)"
