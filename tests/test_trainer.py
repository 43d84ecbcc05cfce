"""Single-process training: configs, the loss, and a short real run whose loss falls."""

import json

import pytest
import torch
from factories import make_store

from core.loss import pose_loss
from trainer.config import ConfigError, config_to_dict, load_config, save_config
from trainer.loop import train
from trainer.main import main


def test_paper_defaults_and_round_trip(tmp_path):
    cfg = load_config()
    assert (cfg.model.image_width, cfg.model.image_height, cfg.model.width) == (1280, 384, 1.0)
    assert cfg.optim.lr == 1e-4 and cfg.optim.amsgrad and cfg.data.train_sequences[0] == "00"
    save_config(cfg, tmp_path / "c.toml")
    assert config_to_dict(load_config(tmp_path / "c.toml")) == config_to_dict(cfg)


def test_shipped_configs_load():
    for name in ("paper", "cpu-demo"):
        load_config(f"configs/{name}.toml")


def test_overrides_and_errors(tmp_path):
    cfg = load_config(None, ["optim.lr=3e-4", "model.variant=onlyCNN", "data.store=/x/y"])
    assert cfg.optim.lr == 3e-4 and cfg.model.variant == "onlyCNN" and cfg.data.store == "/x/y"
    with pytest.raises(ConfigError, match=r"unknown config key\(s\) in \[optim\]: \['lrr'\]"):
        load_config(None, ["optim.lrr=1"])
    with pytest.raises(ConfigError, match="optim.batch_size must be int"):
        load_config(None, ["optim.batch_size=2.5"])
    (tmp_path / "bad.toml").write_text("[model\n")
    with pytest.raises(ConfigError, match="bad.toml: cannot read config"):
        load_config(tmp_path / "bad.toml")


def test_pose_loss_weights_rotation():
    pred, target = torch.zeros(2, 3, 6), torch.zeros(2, 3, 6)
    target[..., 0], target[..., 3] = 1.0, 2.0
    total, trans, rot = pose_loss(pred, target, beta=0.5)
    assert float(trans) == 1.0 and float(rot) == 4.0 and float(total) == 3.0


def test_short_training_lowers_the_loss(tmp_path):
    make_store(tmp_path / "store", {"a": 40, "b": 40, "v": 17}, width=72, height=72)
    overrides = [
        f"data.store={json.dumps(str(tmp_path / 'store'))}",
        f"run_dir={json.dumps(str(tmp_path / 'run'))}",
        'data.train_sequences=["a", "b"]',
        'data.val_sequences=["v"]',
        "data.clip_length=3",
        "data.clip_stride=2",
        "data.num_workers=0",
        "data.max_skip=1",  # random frames: only the mean forward motion is learnable, so
        "data.hflip_prob=0.0",  # no augmentation that makes that mean zero
        "data.tflip_prob=0.0",
        "model.width=0.0625",
        "model.image_width=72",
        "model.image_height=72",
        "model.dropout=0.0",
        "optim.lr=1e-3",
        "optim.batch_size=8",
        "epochs=4",
    ]
    history = train(load_config(None, overrides), log=lambda s: None)
    assert history[-1]["train_loss"] < 0.7 * history[0]["train_loss"]
    assert {"val_loss", "val_zero_motion_loss", "lr"} <= set(history[0])
    ckpt = torch.load(tmp_path / "run/checkpoints/epoch_0003.pt", weights_only=True)
    assert ckpt["epoch"] == 3 and ckpt["config"]["model"]["width"] == 0.0625
    lines = (tmp_path / "run/metrics.jsonl").read_text().splitlines()
    assert [json.loads(x)["epoch"] for x in lines] == [0, 1, 2, 3]
    assert (tmp_path / "run/config.toml").is_file()


def test_cli_bad_store(tmp_path, capsys):
    assert main(["--store", str(tmp_path / "none"), "--run-dir", str(tmp_path / "r")]) == 1
    assert "no store here" in capsys.readouterr().err


def test_normalise_frames_moves_channels():
    from core.loss import normalise_frames

    frames = torch.randint(0, 256, (2, 3, 4, 5, 3), dtype=torch.uint8)
    out = normalise_frames(frames)
    assert out.shape == (2, 3, 3, 4, 5) and out.is_contiguous()
    torch.testing.assert_close(out, frames.permute(0, 1, 4, 2, 3).float() / 255 - 0.5)
