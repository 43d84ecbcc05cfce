"""Ray Train + DDP on CPU (gloo), real Ray processes: gradient sync, sharding, failure recovery.
(``ray job submit`` against a ``ray start --head`` cluster: test_trainer_job.py.)"""

import json
import math
import os
import sys
from pathlib import Path

import pytest
import torch
from trainer_setup import records, tiny_config, tiny_store

from trainer import checkpoint as ckpt
from trainer.launch import fit
from trainer.loop import LocalContext, run

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def ray_local():
    import ray
    import ray.cloudpickle

    # The worker functions below live in this test module, which Ray's workers cannot import:
    # ship them by value.
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


def _inspecting_worker(config):
    """The real per-worker function, plus a record of what this rank did: its clip indices per
    epoch and its final parameters."""
    import trainer.data
    import trainer.loop as loop
    from core.store import ClipSampler
    from trainer.config import config_from_dict

    cfg = config_from_dict(config["config"])
    ctx = loop.RayContext()

    class Recording(ClipSampler):
        def __iter__(self):
            idx = self.indices().tolist()
            if self.shuffle:  # the training sampler, not validation's
                out = Path(cfg.run_dir) / f"seen_rank{self.rank}_epoch{self.epoch}.json"
                out.write_text(json.dumps(idx))
            return iter(idx)

    trainer.data.ClipSampler = Recording  # the training sampler is built there
    model = loop.run(cfg, ctx, log=lambda s: None)
    torch.save(model.state_dict(), Path(cfg.run_dir) / f"final_rank{ctx.rank}.pt")


def test_two_workers_sync_gradients_and_match_one_process(ray_local, tmp_path):
    store = tiny_store(tmp_path / "store")
    # Two ranks of 4 clips each per step = one process with 8 clips per step (shares are
    # equal: 19 clips each), so DDP's averaged gradient equals the single process's.
    ddp = tiny_config(store, tmp_path / "ddp", "scaling.num_workers=2")
    result = fit(ddp, progress=False, log=lambda s: None, train_fn=_inspecting_worker)
    assert result.error is None
    r0 = torch.load(tmp_path / "ddp" / "final_rank0.pt", weights_only=True)
    r1 = torch.load(tmp_path / "ddp" / "final_rank1.pt", weights_only=True)
    for k in r0:
        assert torch.equal(r0[k], r1[k]), f"{k} differs between ranks"
    # One torch thread, as each 1-CPU Ray worker has: the same summation order in every
    # convolution whatever thread count the tests before this one left in the process
    # (AMSGrad turns a last-bit difference in a near-zero gradient into a step of ~lr).
    one = tiny_config(store, tmp_path / "one", "optim.batch_size=8", "runtime.threads=1")
    single = run(one, LocalContext(tmp_path / "one"), log=lambda s: None).state_dict()
    initial = tiny_config(store, tmp_path / "init", "epochs=0")
    start = run(initial, LocalContext(tmp_path / "init"), log=lambda s: None).state_dict()
    moved = sum(float((r0[k] - start[k]).abs().sum()) for k in r0)
    assert moved > 0  # training changed the weights
    # DDP's averaged gradient equals the whole batch's up to float summation order. AMSGrad
    # divides by the root of each gradient's running square, so a last-bit difference in a
    # near-zero gradient can move that one weight by ~lr: a handful of weights may differ (how
    # many depends on float state earlier tests leave, e.g. oneDNN's algorithm choices). A
    # gradient summed instead of averaged, or not synced, moves every weight: both measures
    # below then fail by orders of magnitude.
    total = sum(r0[k].numel() for k in r0)
    off = sum(int((~torch.isclose(r0[k], single[k], rtol=1e-4, atol=1e-6)).sum()) for k in r0)
    diff = sum(float((r0[k] - single[k]).abs().sum()) for k in r0)
    print(
        f"DDP vs one process: {off} of {total} weights off, L1 {diff:.3g} of movement {moved:.3g}"
    )
    assert off <= 1e-3 * total, (off, total)
    assert diff <= 1e-3 * moved, (diff, moved)
    # Every clip of every epoch was seen exactly once across the two ranks.
    n = records(tmp_path / "ddp", "start")[0]["train_clips"]
    for epoch in range(2):
        seen = []
        for rank in range(2):
            seen += json.loads(
                (tmp_path / "ddp" / f"seen_rank{rank}_epoch{epoch}.json").read_text()
            )
        assert sorted(seen) == list(range(n))
    # Checkpoints through Ray Train, one per epoch, with the config inside.
    state = ckpt.load(tmp_path / "ddp" / "epoch_0001")
    assert state["config"]["scaling"]["num_workers"] == 2 and len(state["rng"]) == 2
    for k in r0:
        assert torch.equal(state["model"][k], r0[k])


class KillAt:
    """A step hook (``trainer.steps.StepHook``): SIGKILL this rank's process before step
    ``step`` of ``epoch`` on rank ``rank``, once per run directory (a marker file there says
    it happened; the rank Ray starts again trains on)."""

    def __init__(self, run_dir: Path, rank: int, epoch: int, step: int):
        self.marker = Path(run_dir) / ".fault-injected"
        self.at = (rank, epoch, step)

    def __call__(self, rank: int, epoch: int, step: int) -> None:
        if (rank, epoch, step) == self.at and not self.marker.exists():
            self.marker.write_text(f"rank={rank},epoch={epoch},step={step}")
            os.kill(os.getpid(), 9)


def _worker_killed_once(config):
    """The real per-worker function with a :class:`KillAt` hook: rank 1 dies mid-epoch 1."""
    from trainer.loop import train_loop_per_worker

    run_dir = config["config"]["run_dir"]
    train_loop_per_worker(config, on_step=KillAt(run_dir, rank=1, epoch=1, step=2))


def test_killed_worker_is_replaced_and_the_run_ends_as_without_failure(ray_local, tmp_path):
    store = tiny_store(tmp_path / "store")
    clean = tiny_config(store, tmp_path / "clean", "scaling.num_workers=2", "epochs=3")
    assert fit(clean, progress=False, log=lambda s: None).error is None
    faulty = tiny_config(store, tmp_path / "faulty", "scaling.num_workers=2", "epochs=3")
    result = fit(faulty, progress=False, log=lambda s: None, train_fn=_worker_killed_once)
    assert result.error is None
    assert (tmp_path / "faulty" / ".fault-injected").is_file()
    starts = records(tmp_path / "faulty", "start")
    assert [s["start_epoch"] for s in starts] == [0, 1]  # restarted from epoch 0's checkpoint
    a = ckpt.load(tmp_path / "clean" / "epoch_0002")["model"]
    b = ckpt.load(tmp_path / "faulty" / "epoch_0002")["model"]
    for k in a:
        assert torch.equal(a[k], b[k]), k


def test_each_epoch_is_scored_during_training(ray_local, tmp_path):
    """Ray Train's ValidationConfig runs the eval service on every reported checkpoint."""
    from factories import make_store

    from core.evaldb import EvalDB
    from deploy.evaluate.service import serve

    store = make_store(tmp_path / "store", {"a": 40, "b": 40, "v": 130}, width=72, height=72)
    db = tmp_path / "eval.sqlite"
    cfg = tiny_config(store, tmp_path / "run", "scaling.num_workers=2", f'eval.db="{db}"')
    result = fit(cfg, progress=False, log=lambda s: None)
    assert result.error is None
    rows = EvalDB(db).scores("run")
    assert [(r["epoch"], r["sequence"]) for r in rows] == [(0, "v"), (1, "v")]
    assert all(0 < r["t_rel"] < math.inf for r in rows)  # NaN and inf fail
    # A service started afterwards finds nothing left to score.
    assert serve(tmp_path / "run", db, once=True, log=lambda s: None).scored == []


def test_more_cpus_than_the_private_instance_has_is_a_config_error(ray_local, tmp_path):
    from trainer.config import ConfigError

    store = tiny_store(tmp_path / "store")
    cfg = tiny_config(store, tmp_path / "run", "scaling.num_workers=2", "scaling.cpus_per_worker=2")
    with pytest.raises(ConfigError, match=r"need 4 CPUs; this machine's Ray instance has 2"):
        fit(cfg, progress=False, log=lambda s: None)  # instead of Ray Train waiting forever
