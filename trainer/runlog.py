"""What a run says: rank 0's metrics.jsonl and TensorBoard files, and the console lines (one
per epoch from the trainer, one per scored epoch from the eval service)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from trainer import checkpoint as ckpt


class RunLog:
    """metrics.jsonl (one JSON object per line: "start", "step", "epoch" records) and
    TensorBoard event files under RUN_DIR/tensorboard (``run_dir``: the local working folder
    when the run directory is a URI; :meth:`publish` copies :attr:`FILES` there). Disabled
    (``enabled=False``, every rank but 0) it writes nothing."""

    FILES = ["metrics.jsonl", "tensorboard"]

    def __init__(self, run_dir: Path, enabled: bool):
        self.enabled = enabled
        self.path = run_dir / "metrics.jsonl"
        self.tb = None
        if enabled:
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
    def pull(run_dir: str, work: Path) -> None:
        """Start ``work`` from the run directory's metrics.jsonl (a resume elsewhere keeps the
        history); local files of an earlier run there are dropped, the run directory's copy
        being the one that counts."""
        work.mkdir(parents=True, exist_ok=True)
        for n in RunLog.FILES:
            p = work / n
            if p.is_dir():
                shutil.rmtree(p)
            elif p.exists():
                p.unlink()
        ckpt.download(ckpt.join(run_dir, "metrics.jsonl"), work / "metrics.jsonl")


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
