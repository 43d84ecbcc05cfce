"""The trainer in one process (world size 1, no Ray): config, variants, checkpoints, resume."""

import json
import shutil
from pathlib import Path

import pytest
import torch
from trainer_setup import records, tiny_config, tiny_store

from core.loss import consistency_loss, pose_loss
from core.model import VARIANTS, build_model
from trainer import checkpoint as ckpt
from trainer.config import ConfigError, config_to_dict, load_config, save_config
from trainer.loop import LocalContext, run
from trainer.main import main


def local(cfg, log=lambda s: None):
    return run(cfg, LocalContext(Path(cfg.run_dir)), log=log)


def test_paper_defaults_and_round_trip(tmp_path):
    cfg = load_config()
    assert cfg.optim.lr == 1e-4 and cfg.optim.amsgrad and cfg.optim.beta == 0.9
    assert cfg.optim.beta_reverse == 0.999 and cfg.model.image_width == 1280
    assert cfg.scaling.num_workers == 1 and not cfg.runtime.bf16
    save_config(cfg, tmp_path / "c.toml")
    assert config_to_dict(load_config(tmp_path / "c.toml")) == config_to_dict(cfg)


def test_shipped_configs_load():
    for name in ("paper", "cpu-demo"):
        load_config(f"configs/{name}.toml")


def test_overrides_and_errors(tmp_path):
    cfg = load_config(
        None, ["optim.lr=3e-4", "model.variant=onlyCNN-cons", "scaling.num_workers=4"]
    )
    assert cfg.optim.lr == 3e-4 and cfg.model.consistency and cfg.model.architecture == "onlyCNN"
    with pytest.raises(ConfigError, match=r"unknown key\(s\) in \[optim\]: 'nope'; known: amsgrad"):
        load_config(None, ["optim.nope=1"])
    with pytest.raises(ConfigError, match="config field epochs must be int, got 'ten'"):
        load_config(None, ["epochs=ten"])


def test_pose_loss_weights_rotation():
    pred, target = torch.zeros(2, 3, 6), torch.zeros(2, 3, 6)
    target[..., 0], target[..., 3] = 1.0, 2.0
    total, trans, rot = pose_loss(pred, target, beta=0.5)
    assert float(trans) == 1.0 and float(rot) == 4.0 and float(total) == 3.0


def test_consistency_loss_is_both_directions():
    """-cons = forward loss (beta1) + the reversed clip's loss (beta2) against reversed targets."""
    from core.geometry import reverse_relative_pose6_torch

    model = build_model(load_config(None, ["model.width=0.0625", "model.image_width=72", "model.image_height=72", "model.dropout=0.0"]).model)  # fmt: skip
    frames = torch.rand(2, 3, 3, 72, 72) - 0.5
    target = torch.randn(2, 2, 6) * 0.1
    total, _, _ = consistency_loss(model, frames, target, 0.9, 0.999)
    fwd, _ = model(frames)
    bwd, _ = model(frames.flip(1))
    expect = pose_loss(fwd, target, 0.9)[0] + pose_loss(bwd, reverse_relative_pose6_torch(target), 0.999)[0]  # fmt: skip
    torch.testing.assert_close(total, expect)


# PoseConvGRU-cons from scratch sits at zero motion for several epochs here; it is trained
# as the paper does, its encoder initialised from onlyCNN-cons (the two-stage recipe).
STAGE_ONE = {"PoseConvGRU-cons": "onlyCNN-cons"}


@pytest.mark.parametrize("variant", VARIANTS)
def test_each_variant_lowers_the_validation_loss(tmp_path, variant):
    store = tiny_store(tmp_path / "store", moving=True)  # "-cons" needs to see time's arrow
    extra = []
    if variant in STAGE_ONE:
        local(tiny_config(store, tmp_path / "one", f'model.variant="{STAGE_ONE[variant]}"', "epochs=3"))  # fmt: skip
        extra = [f"init_from={json.dumps(str(tmp_path / 'one' / 'epoch_0002'))}"]
    cfg = tiny_config(store, tmp_path / "run", f'model.variant="{variant}"', "epochs=3", *extra)
    local(cfg)
    epochs = records(tmp_path / "run", "epoch")
    assert [e["epoch"] for e in epochs] == [0, 1, 2]
    assert epochs[-1]["val_loss"] < epochs[0]["val_loss"]
    assert epochs[-1]["val_loss"] < epochs[-1]["val_zero_motion_loss"]
    steps = records(tmp_path / "run", "step")
    assert steps and {"loss", "trans", "rot", "lr", "pairs_per_s_worker"} <= set(steps[0])
    assert {"pairs_per_s", "data_wait_fraction", "train_trans", "train_rot"} <= set(epochs[0])
    assert list((tmp_path / "run" / "tensorboard").glob("events.out.tfevents.*"))


def test_checkpoint_holds_everything_and_resume_matches_an_uninterrupted_run(tmp_path):
    store = tiny_store(tmp_path / "store")
    whole = local(tiny_config(store, tmp_path / "whole", "epochs=3", "model.dropout=0.3"))
    local(tiny_config(store, tmp_path / "split", "epochs=1", "model.dropout=0.3"))  # stop after 0
    resumed = local(tiny_config(store, tmp_path / "split", "epochs=3", "model.dropout=0.3"))
    for k, v in whole.state_dict().items():
        assert torch.equal(v, resumed.state_dict()[k]), k  # dropout RNG restored too
    state = ckpt.load(tmp_path / "split" / "epoch_0002")
    assert {"model", "optimizer", "scheduler", "epoch", "step", "rng", "config"} <= set(state)
    assert state["config"]["model"]["dropout"] == 0.3 and state["epoch"] == 2
    starts = records(tmp_path / "split", "start")
    assert [s["start_epoch"] for s in starts] == [0, 1]


def test_corrupt_checkpoint_is_refused_and_resume_falls_back(tmp_path):
    store = tiny_store(tmp_path / "store")
    local(tiny_config(store, tmp_path / "run", "epochs=2"))
    state = tmp_path / "run" / "epoch_0001" / "state.pt"
    state.write_bytes(state.read_bytes()[: state.stat().st_size // 2])  # truncated
    with pytest.raises(ckpt.CheckpointError, match="truncated"):
        ckpt.load(state.parent)
    said = []
    local(tiny_config(store, tmp_path / "run", "epochs=3"), log=said.append)
    assert any("skipping checkpoint epoch_0001" in s for s in said)
    assert any("resuming after epoch 0" in s for s in said)
    # A checkpoint holding code (a pickled object) is refused by weights_only loading.
    evil = tmp_path / "evil"
    ckpt.save(evil, {"epoch": 0, "step": 0, "model": {"x": torch.zeros(1)}})
    torch.save({"epoch": 0, "step": 0, "payload": shutil.rmtree}, evil / "state.pt")
    meta = json.loads((evil / "meta.json").read_text())
    meta["sha256"], meta["bytes"] = ckpt.sha256_of(evil / "state.pt")
    (evil / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(
        ckpt.CheckpointError, match=r"refused.*shutil.rmtree.*Nothing of it was run"
    ) as e:
        ckpt.load(evil)
    # torch's own advice ("Re-running torch.load with weights_only set to False will likely
    # succeed") must not reach a user holding a file of unknown origin.
    assert "will likely succeed" not in str(e.value) and "safe_globals" not in str(e.value)


def test_init_from_onlycnn_loads_the_encoder_only(tmp_path):
    store = tiny_store(tmp_path / "store")
    local(tiny_config(store, tmp_path / "cnn", 'model.variant="onlyCNN"', "epochs=1"))
    said = []
    cfg = tiny_config(store, tmp_path / "gru", f"init_from={json.dumps(str(tmp_path / 'cnn' / 'epoch_0000'))}", "epochs=0")  # fmt: skip
    model = local(cfg, log=said.append)
    cnn = ckpt.load(tmp_path / "cnn" / "epoch_0000")["model"]
    enc = [k for k in cnn if k.startswith("encoder.")]
    assert enc and all(torch.equal(model.state_dict()[k], cnn[k]) for k in enc)
    assert any(f"initialised {len(enc)} encoder tensors" in s for s in said)


def test_bf16_and_channels_last_run_on_any_cpu(tmp_path):
    """runtime.precision = "bf16" (autocast, channels-last on a CPU) trains on any CPU, bf16
    matrix units or not (without them torch emulates bf16: slower, the same code path)."""
    import math

    store = tiny_store(tmp_path / "store")
    cfg = tiny_config(store, tmp_path / "run", "epochs=1", 'runtime.precision="bf16"', "runtime.channels_last=true")  # fmt: skip
    local(cfg)
    (epoch,) = records(tmp_path / "run", "epoch")
    assert math.isfinite(epoch["train_loss"]) and math.isfinite(epoch["val_loss"])
    assert epoch["val_loss"] > 0


def test_cli_bad_store(tmp_path, capsys):
    assert main(["--store", str(tmp_path / "none"), "--run-dir", str(tmp_path / "r")]) == 1
    assert "no store here" in capsys.readouterr().err


def test_cli_local_run(tmp_path):
    store = tiny_store(tmp_path / "store")
    cfg = tiny_config(store, tmp_path / "run", "epochs=1")
    save_config(cfg, tmp_path / "run.toml")
    assert main(["--config", str(tmp_path / "run.toml"), "--local", "-q"]) == 0
    assert (tmp_path / "run" / "epoch_0000" / "meta.json").is_file()
    assert (tmp_path / "run" / "config.toml").is_file()


def test_normalise_frames_moves_channels():
    from core.loss import normalise_frames

    frames = torch.randint(0, 256, (2, 3, 4, 5, 3), dtype=torch.uint8)
    out = normalise_frames(frames)
    assert out.shape == (2, 3, 3, 4, 5) and out.is_contiguous()
    torch.testing.assert_close(out, frames.permute(0, 1, 4, 2, 3).float() / 255 - 0.5)


def test_unknown_keys_suggest_and_sequences_are_checked_against_the_store(tmp_path):
    from factories import make_store

    from core.store import ClipStore
    from trainer.config import check_against_store

    with pytest.raises(
        ConfigError, match=r"in \[optim\]: 'lr_decay_evry' \(did you mean 'lr_decay_every'"
    ):
        load_config(None, ["optim.lr_decay_evry=3"])
    store = ClipStore.open(make_store(tmp_path / "s", {"00": 12, "01": 12}, width=32, height=16))
    ok = load_config(None, ['data.train_sequences=["00"]', 'data.val_sequences=["01[0:6]"]'])
    check_against_store(ok, store)
    bad = {
        'data.val_sequences=["011"]': r"data.val_sequences: '011' \(did you mean '01'\?\)",
        'data.test_sequences=["01[6:40]"]': "data.test_sequences: '01\\[6:40\\]'.*has 12 frames",
        'eval.sequences=["zz"]': r"eval.sequences: 'zz': .*no sequence 'zz'",
    }
    for override, message in bad.items():
        cfg = load_config(
            None, ['data.train_sequences=["00"]', 'data.val_sequences=["01[0:6]"]', override]
        )
        with pytest.raises(ConfigError, match=message):
            check_against_store(cfg, store)


@pytest.mark.parametrize(
    "override,message",
    [
        (
            "data.hflip_prob=1.5",
            r"data.hflip_prob is 1.5; it must be in \[0, 1\] \(a probability\)",
        ),
        ("optim.batch_size=0", r"optim.batch_size is 0; it must be >= 1"),
        ("data.clip_length=1", r"data.clip_length is 1; it must be >= 2 \(frames a clip"),
        ("optim.lr=-1e-4", r"optim.lr is -0.0001; it must be >= 1e-12 \(a learning rate\)"),
        ("scaling.cpus_per_worker=0", r"scaling.cpus_per_worker is 0.0; it must be >= 0.001"),
    ],
)
def test_values_out_of_range_are_refused(override, message):
    with pytest.raises(ConfigError, match=message):
        load_config(None, [override])


def test_validation_in_a_look_training_has_is_refused_or_warned(tmp_path):
    # Issue 26: selection follows generalisation only if validation's looks were never trained
    # on. `ingest synth` records each sequence's look; a pool gives many drives one look_seed.
    from factories import make_store

    from core.store import ClipStore
    from ingest.synth.randomise import draw_look
    from trainer import data
    from trainer.config import check_against_store
    from trainer.looks import look_of

    def synth(seed, looks=None):
        return {"synth": {"world": "train", "look": draw_look(seed, "train", looks).to_json()}}

    extras = {"t0": synth(0, 4), "t1": synth(5, 4), "vp": synth(9, 4), "vo": synth(2000)}
    store = ClipStore.open(make_store(tmp_path / "s", dict.fromkeys([*extras, "real"], 8),
                                      extras=extras))  # fmt: skip
    assert look_of(store, "vp") == ("train", 1) == look_of(store, "t1")  # 9 % 4 = 5 % 4
    assert look_of(store, "vo") == ("train", 2000) and look_of(store, "real") is None

    def cfg(val, strict):
        return load_config(None, ['data.train_sequences=["t0", "t1"]', f"data.val_sequences={val}",
                                  f"data.val_unseen_looks={str(strict).lower()}",
                                  "data.clip_length=3", "data.clip_stride=2"])  # fmt: skip

    def trainer_says(c):
        said = []
        c.data.store = str(tmp_path / "s")
        data.open_datasets(c, 1, said.append)
        return [s for s in said if "look" in s]

    assert trainer_says(cfg('["vo", "real"]', True)) == [
        "trainer: validation looks: none of them trained on"
    ]
    check_against_store(cfg('["vo", "real"]', True), store)
    with pytest.raises(ConfigError, match=r"data.val_unseen_looks: 1 of 2 validation .*"
                       r"validation vp and training t1: train look 1"):  # fmt: skip
        check_against_store(cfg('["vo", "vp"]', True), store)
    check_against_store(cfg('["vo", "vp"]', False), store)  # off: a warning, at training
    said = trainer_says(cfg('["vo", "vp"]', False))
    assert len(said) == 1 and said[0].startswith("trainer: warning: 1 of 2 validation")
