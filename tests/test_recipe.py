"""The training recipe that makes runs hold up: checkpoint retention that keeps the best, the
train / validation / test split (slices of one sequence included), target normalisation,
weight averaging and the learning-rate schedule (all resumable), the shipped two-stage configs."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from factories import make_store
from trainer_setup import records, tiny_config, tiny_store

from core import geometry
from core.errors import ClipRangeError, StoreError
from core.evaldb import EvalDB
from core.store import ClipDataset, ClipSpec, ClipStore
from core.store.clips import target_stats
from core.store.slices import file_stem, overlapping, parse_sequence
from trainer import checkpoint as ckpt
from trainer.config import ConfigError, load_config
from trainer.loop import LocalContext, apply_retention, lr_factor, run

ROOT = Path(__file__).resolve().parents[1]


def local(cfg, log=lambda s: None):
    return run(cfg, LocalContext(cfg.run_dir), log=log)


def _epochs(run_dir: Path) -> list[int]:
    return sorted(int(d.name[6:]) for d in run_dir.glob("epoch_*") if (d / "meta.json").exists())


# ------------------------------------------------------------------------------------------
# Retention


def test_retained_keeps_newest_best_score_best_loss_and_pending():
    losses = {0: 0.1, 1: 0.5, 2: 0.4, 3: 0.3, 4: 0.6, 5: 0.7}
    assert ckpt.retained(losses, 2) == {4, 5, 0}  # best loss is the oldest
    assert ckpt.retained(losses, 2, {0: 50.0, 1: 20.0, 2: 30.0}) == {4, 5, 1, 0}
    assert ckpt.retained(losses, 2, {1: 20.0}, pending={2}) == {4, 5, 1, 0, 2}
    assert ckpt.retained(losses, 0) == set(losses)  # keep 0: everything
    assert ckpt.retained({0: None, 1: None, 2: None}, 1) == {2}  # no loss, no score: newest


def _fake_run(run_dir: Path, losses: dict[int, float]) -> None:
    for e, v in losses.items():
        ckpt.save(run_dir / ckpt.dir_name(e), {"epoch": e, "step": e, "w": torch.tensor([float(e)])},
                  {"val_loss": v, "epoch": e})  # fmt: skip


def test_prune_keeps_the_best_scored_epoch_older_than_the_newest(tmp_path):
    run_dir = tmp_path / "run"
    _fake_run(run_dir, {0: 0.9, 1: 0.2, 2: 0.8, 3: 0.7, 4: 0.6})
    db = EvalDB(tmp_path / "eval.sqlite")
    for e, t in ((0, 12.0), (1, 40.0), (2, 30.0), (3, 35.0)):
        sha = ckpt.read_meta(run_dir / ckpt.dir_name(e))["sha256"]
        assert db.claim("run", e, sha, str(run_dir / ckpt.dir_name(e)))
        db.record("run", e, sha, [{"sequence": "v", "t_rel": t, "r_rel": 1.0, "segments": 3}])
    db.close()
    cfg = load_config(None, [f"run_dir={json.dumps(str(run_dir))}", "checkpoint.keep=1",
                             f"eval.db={json.dumps(str(tmp_path / 'eval.sqlite'))}"])  # fmt: skip
    gone = apply_retention(cfg, log=lambda s: None)
    # newest (4, not scored yet: pending anyway), best score (0), best val loss (1)
    assert _epochs(run_dir) == [0, 1, 4] and gone == [2, 3]
    # The best epoch the report, export and nightly name is one that exists.
    db = EvalDB(tmp_path / "eval.sqlite")
    assert db.best_epoch("run")[0] == 0 and (run_dir / "epoch_0000" / "state.pt").is_file()
    ckpt.load(run_dir / "epoch_0000")


def test_a_training_run_keeps_its_best_epoch_beyond_the_newest(tmp_path):
    store = tiny_store(tmp_path / "store")
    cfg = tiny_config(store, tmp_path / "run", "epochs=4", "checkpoint.keep=1")
    local(cfg)
    losses = {r["epoch"]: r["val_loss"] for r in records(tmp_path / "run", "epoch")}
    best = min(losses, key=lambda e: (losses[e], e))
    assert _epochs(tmp_path / "run") == sorted({3, best})
    # keep = 0 keeps every epoch
    local(tiny_config(store, tmp_path / "all", "epochs=3", "checkpoint.keep=0"))
    assert _epochs(tmp_path / "all") == [0, 1, 2]


def test_prune_leaves_incomplete_checkpoints_and_deletes_meta_first(tmp_path):
    run_dir = tmp_path / "run"
    _fake_run(run_dir, {0: 0.5, 1: 0.1, 2: 0.3})
    (run_dir / "epoch_0003").mkdir()  # being written: no meta.json yet
    assert ckpt.prune(run_dir, 1) == [0]
    assert sorted(p.name for p in run_dir.iterdir()) == ["epoch_0001", "epoch_0002", "epoch_0003"]


# ------------------------------------------------------------------------------------------
# The split


def test_slice_names_parse_and_overlap():
    r = parse_sequence("08[3430:4071]")
    assert (r.name, r.start, r.stop, r.whole) == ("08", 3430, 4071, False)
    r = parse_sequence("08[3430:]")
    assert (r.name, r.start, r.stop) == ("08", 3430, None)
    assert str(parse_sequence("08[:10]")) == "08[0:10]" and parse_sequence("08").whole
    assert file_stem("08[3430:4071]") == "08_3430-4071" and file_stem("05") == "05"
    assert overlapping(["08"], ["08[3430:4071]"]) == [("08", "08[3430:4071]")]
    assert overlapping(["08[0:3430]"], ["08[3430:4071]"]) == []
    for bad, what in (
        ("08[5:5]", r"the slice is empty \(stop <= start\)"),
        ("08[a:b]", r"expected NAME or NAME\[START:STOP\]"),
        ("08[3:", r"expected NAME or NAME\[START:STOP\]"),
    ):
        with pytest.raises(StoreError, match=f"^sequence {re.escape(repr(bad))}: {what}"):
            parse_sequence(bad)


def test_config_refuses_a_split_that_shares_frames():
    with pytest.raises(ConfigError, match="validation sequence 08\\[3000:4071\\] shares frames"):
        load_config(None, ['data.train_sequences=["00", "08"]',
                           'data.val_sequences=["08[3000:4071]"]'])  # fmt: skip
    with pytest.raises(ConfigError, match="test sequence 03 shares frames"):
        load_config(None, ['data.val_sequences=["03"]', 'data.test_sequences=["03"]'])
    with pytest.raises(ConfigError, match="NAME\\[START:STOP\\]"):
        load_config(None, ['data.val_sequences=["08[x]"]'])
    cfg = load_config(ROOT / "configs" / "paper.toml")
    assert cfg.data.val_sequences == ["08[3430:4071]"]
    assert "08[0:3430]" in cfg.data.train_sequences
    assert cfg.data.test_sequences == ["03", "04", "05", "06", "07", "10"]
    assert not set(cfg.data.test_sequences) & set(cfg.data.val_sequences)


def test_a_validation_slice_shares_no_pair_with_the_training_slice(tmp_path):
    store = ClipStore.open(make_store(tmp_path / "s", {"08": 60}, width=16, height=16))
    spec = ClipSpec(clip_length=4, clip_stride=3, max_skip=3, hflip_prob=0.5, tflip_prob=0.5)
    train = ClipDataset(store, ["08[0:40]"], spec, seed=1)
    val = ClipDataset(store, ["08[40:60]"], spec, seed=1)
    base = store.poses("08")
    seen_train, seen_val = set(), set()
    for ds, seen, lo, hi in ((train, seen_train, 0, 40), (val, seen_val, 40, 60)):
        for epoch in range(3):
            ds.set_epoch(epoch)
            for i in range(len(ds)):
                item = ds[i]
                pos = np.sort(item["positions"].numpy()) + lo  # positions count in the slice
                assert lo <= pos.min() and pos.max() < hi
                seen.update(zip(pos[:-1], pos[1:], strict=True))
                if not item["hflip"] and not item["tflip"]:  # targets are the parent's poses
                    want = geometry.matrix_to_pose6(geometry.relative_poses(base[pos]))
                    np.testing.assert_allclose(item["poses"].numpy(), want, atol=1e-5)
    assert seen_train and seen_val and not seen_train & seen_val
    assert store.num_frames("08[40:60]") == 20 and store.frame_ids("08[40:60]")[0] == 40
    np.testing.assert_array_equal(store.image("08[40:60]", 0), store.image("08", 40))
    with pytest.raises(ClipRangeError, match=r"slice 08\[50:70\] asks for positions 50\.\.69, but sequence 08 has 60 frames \(0\.\.59\)"):  # fmt: skip
        store.num_frames("08[50:70]")


# ------------------------------------------------------------------------------------------
# Target normalisation, weight averaging, schedule


def test_target_stats_are_the_moments_of_the_augmented_targets(tmp_path):
    store = ClipStore.open(make_store(tmp_path / "s", {"a": 30, "b": 25}, width=16, height=16))
    spec = ClipSpec(clip_length=3, clip_stride=2, max_skip=2, hflip_prob=0.5)
    ds = ClipDataset(store, ["a", "b"], spec, seed=0)
    mean, std = target_stats(ds)
    # A sample of what the dataset yields has about those moments.
    ys = []
    for e in range(8):
        ds.set_epoch(e)
        ys += [ds[i]["poses"].numpy() for i in range(len(ds))]
    ys = np.concatenate(ys)
    mean, std = np.array(mean), np.array(std)
    assert np.all(np.abs(ys.mean(0) - mean) <= 0.35 * std + 1e-6), (ys.mean(0), mean)
    floor = 1e-3 * std.max()  # a component that hardly varies is given this spread
    assert np.all(np.abs(np.maximum(ys.std(0), floor) / std - 1) <= 0.35), (ys.std(0), std)
    assert abs(mean[0]) < 0.2 * std[0]  # horizontal flips centre the lateral motion


def test_normalised_model_returns_metres_and_radians(tmp_path):
    store = tiny_store(tmp_path / "store")
    cfg = tiny_config(store, tmp_path / "run", "optim.normalise_targets=true", "epochs=1")
    model = local(cfg).eval()
    state = ckpt.load(tmp_path / "run" / "epoch_0000")
    mean, std = state["config"]["model"]["pose_mean"], state["config"]["model"]["pose_std"]
    assert std != [1.0] * 6 and all(s > 0 for s in std)
    x = torch.rand(1, 3, 3, 72, 72) - 0.5
    raw = model.head.fc2.bias.detach()
    with torch.no_grad():
        model.head.fc2.weight.zero_()
        model.head.fc2.bias.zero_()
        pred, _ = model(x)
    torch.testing.assert_close(pred[0, 0], torch.tensor(mean, dtype=torch.float32))
    assert raw.shape == (6,)


def test_lr_schedule_warmup_cosine_and_step():
    cfg = load_config(None, ["optim.warmup_steps=10", 'optim.schedule="cosine"', "epochs=4",
                             "optim.min_lr_ratio=0.1"])  # fmt: skip
    f = [lr_factor(cfg, e, i, 10) for e in range(4) for i in range(10)]
    assert f[0] == pytest.approx(0.1) and f[9] == pytest.approx(1.0, abs=0.01)
    assert f[-1] == pytest.approx(0.1) and all(a >= b for a, b in zip(f[9:], f[10:], strict=False))
    step = load_config(None, ["optim.lr_decay_every=2", "optim.lr_decay_gamma=0.5"])
    assert [lr_factor(step, e, 0, 10) for e in range(5)] == [1, 1, 0.5, 0.5, 0.25]
    with pytest.raises(ConfigError, match="optim.schedule"):
        load_config(None, ['optim.schedule="linear"'])


def test_the_full_recipe_resumes_to_the_weights_of_an_uninterrupted_run(tmp_path):
    store = tiny_store(tmp_path / "store")
    recipe = ("optim.ema_decay=0.9", "optim.warmup_steps=5", 'optim.schedule="cosine"',
              "optim.normalise_targets=true", "runtime.threads=1")  # fmt: skip
    threads = torch.get_num_threads()
    local(tiny_config(store, tmp_path / "whole", "epochs=3", "checkpoint.keep=0", *recipe))
    assert torch.get_num_threads() == threads  # runtime.threads does not outlive the run
    # The same run stopped after epoch 0 (the cosine schedule depends on the planned epochs,
    # so the stopped run must have planned 3 too): its directory with epoch 0 alone.
    shutil.copytree(tmp_path / "whole", tmp_path / "split")
    for e in (1, 2):
        shutil.rmtree(tmp_path / "split" / ckpt.dir_name(e))
    local(tiny_config(store, tmp_path / "split", "epochs=3", "checkpoint.keep=0", *recipe))
    a = ckpt.load(tmp_path / "whole" / "epoch_0002")
    b = ckpt.load(tmp_path / "split" / "epoch_0002")
    for key in ("model", "train_model"):
        for k, v in a[key].items():
            assert torch.equal(v, b[key][k]), (key, k)
    # The averaged weights are what is saved as "model" (validated, evaluated, exported).
    assert any(not torch.equal(v, a["train_model"][k]) for k, v in a["model"].items())
    ema = [r["val_loss"] for r in records(tmp_path / "whole", "epoch")]
    assert all(np.isfinite(ema))


# ------------------------------------------------------------------------------------------
# The shipped two-stage recipe


def test_stage_two_config_loads_stage_one_encoder(tmp_path):
    store = tiny_store(tmp_path / "store")
    small = [f"data.store={json.dumps(str(store))}", 'data.train_sequences=["a", "b"]',
             'data.val_sequences=["v"]', "data.test_sequences=[]", "data.clip_length=3",
             "data.clip_stride=2", "data.num_workers=0", "model.width=0.0625",
             "model.image_width=72", "model.image_height=72", "epochs=1",
             # the shipped configs' eval.db is runs/eval.sqlite, relative: in the checkout
             f"eval.db={json.dumps(str(tmp_path / 'eval.sqlite'))}"]  # fmt: skip
    one = load_config(ROOT / "configs" / "paper-onlycnn.toml",
                      [*small, f"run_dir={json.dumps(str(tmp_path / 'one'))}"])  # fmt: skip
    assert one.model.variant == "onlyCNN"
    local(one)
    two = load_config(ROOT / "configs" / "paper.toml",
                      [*small, f"run_dir={json.dumps(str(tmp_path / 'two'))}", "epochs=0",
                       f"init_from={json.dumps(str(tmp_path / 'one' / 'epoch_0000'))}"])  # fmt: skip
    assert two.model.variant == "PoseConvGRU"
    model = local(two)
    enc = {k: v for k, v in ckpt.load(tmp_path / "one" / "epoch_0000")["model"].items()
           if k.startswith("encoder.")}  # fmt: skip
    assert enc and all(torch.equal(model.state_dict()[k], v) for k, v in enc.items())
    for name in ("paper-cons.toml", "paper-onlycnn-cons.toml"):
        cfg = load_config(ROOT / "configs" / name)
        assert cfg.model.variant.endswith("-cons")
