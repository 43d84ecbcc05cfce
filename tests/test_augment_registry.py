"""The augmentation registry (core.store.augment): the paper's three draw and cut the clips they
always did, and a new augmentation is one function plus one field, registered here alone,
that a config turns on and training applies."""

import collections
import hashlib

import pytest
import torch
from factories import make_store
from trainer_setup import records, tiny_config

from core.camera import Pinhole
from core.errors import StoreError
from core.store import ClipDataset, ClipSpec, ClipStore, augment
from core.store.augment import Range, coin
from core.store.clips import collate_clips
from trainer.config import ConfigError, load_config, save_config
from trainer.loop import LocalContext, run

# ------------------------------------------------------------------------------------------
# The toy: one function and the registration of its field, nowhere else.

CALLS = collections.Counter()


def zero_red(cut: augment.ClipCut, on: bool) -> None:
    """With probability ``zero_red_prob``: the clip's red channel set to 0."""
    CALLS["drawn"] += 1
    if on:
        CALLS["applied"] += 1
        cut.frames[..., 0] = 0


@pytest.fixture
def toy():
    aug = augment.register(zero_red, "zero_red_prob", draw=coin, valid=Range(0.0, 1.0, "a probability"))  # fmt: skip
    CALLS.clear()
    yield aug
    augment.unregister(aug.name)


# ------------------------------------------------------------------------------------------


@pytest.fixture
def store(tmp_path):
    make_store(tmp_path / "s", {"a": 30, "b": 21}, width=40, height=24, encoding="raw")
    return ClipStore.open(tmp_path / "s")


AUGMENTED = dict(clip_length=4, clip_stride=3, max_skip=3, hflip_prob=0.5, tflip_prob=0.5)


def _digest(ds, epoch, keys=("frames", "poses", "positions")):
    ds.set_epoch(epoch)
    h = hashlib.sha256()
    for i in range(len(ds)):
        item = ds[i]
        for k in keys:
            h.update(item[k].numpy().tobytes())
        h.update(repr((item["sequence"], item["skip"], item["hflip"], item["tflip"])).encode())
    return h.hexdigest()


# sha256 of every clip of epochs 0 and 1 (seed 5), computed on the code before the registry
# (core/store/clips.py drawing skip, hflip, tflip inline): the registry's order and draws
# must give these bit for bit.
BEFORE = {
    None: (
        "13018ad34429823e0fcf1914a5eb373ad96ad4d136865b78ade5f69882b8ed56",
        "b56840dcdfd7cd422a2b27c18a6b5506687fa095840ff7b158a2f122aab8298c",
    ),
    (20, 12): (
        "51ceee8407f0c10cf8056bb83d22db8b889f3cf3d04a0d024411091e181008e5",
        "8d2f989bab80261bfcebfe315f1490fca74c48d97ef35f70f51548efa0c8d94c",
    ),
}


@pytest.mark.parametrize("camera", [None, (20, 12)])
def test_the_registry_cuts_the_clips_of_before(store, camera):
    cam = Pinhole.kitti(*camera) if camera else None
    ds = ClipDataset(store, spec=ClipSpec(**AUGMENTED, camera=cam), seed=5)
    assert (_digest(ds, 0), _digest(ds, 1)) == BEFORE[camera]


def test_the_paper_three_are_registered_in_the_order_they_draw():
    assert [(a.name, a.field, a.phase) for a in augment.registered()][:3] == [
        ("skip", "max_skip", augment.POSITIONS),
        ("hflip", "hflip_prob", augment.FRAMES),
        ("tflip", "tflip_prob", augment.POSITIONS),
    ]
    # then the image augmentations (core.store.augment_image), camera to sensor
    assert [a.name for a in augment.registered()][3:] == [
        "downscale", "crop", "blur", "gain", "gamma", "colour", "frame_gain", "noise",
    ]  # fmt: skip
    spec = ClipSpec()  # every augmentation off: ClipSpec's defaults are the registry's
    assert all(spec.strength(a) == a.default for a in augment.registered())


def test_one_range_check_for_the_clip_spec_and_the_config():
    with pytest.raises(StoreError) as spec_error:
        ClipSpec(hflip_prob=1.5)
    with pytest.raises(ConfigError) as config_error:
        load_config(None, ["data.hflip_prob=1.5"])
    problem = "hflip_prob is 1.5; it must be in [0, 1] (a probability)"
    assert str(spec_error.value) == f"clip spec field {problem}"
    assert str(config_error.value) == f"config field data.{problem}"
    with pytest.raises(ConfigError, match=r"data.clip_length is 1; it must be >= 2"):
        load_config(None, ["data.clip_length=1"])
    with pytest.raises(ConfigError, match=r"data.max_skip is 0; it must be >= 1"):
        load_config(None, ["data.max_skip=0"])


def test_the_config_makes_the_clip_specs_the_trainer_made():
    cfg = load_config("configs/cpu-demo.toml")
    d, cam = cfg.data, cfg.model.camera
    assert d.clip_spec(cam) == ClipSpec(
        d.clip_length, d.clip_stride, d.max_skip, d.hflip_prob, d.tflip_prob, cam
    )
    assert d.clip_spec(cam, augmented=False) == ClipSpec(
        d.clip_length, d.clip_stride, 1, 0.0, 0.0, cam
    )


def test_an_unregistered_field_is_refused():
    with pytest.raises(StoreError, match="augment.zero_red_prob is the field of no registered"):
        ClipSpec(augment={"zero_red_prob": 1.0})
    with pytest.raises(ConfigError, match="data.augment.zero_red_prob is the field of no"):
        load_config(None, ["data.augment.zero_red_prob=1"])
    with pytest.raises(ConfigError, match="augment.max_skip: set max_skip itself"):
        load_config(None, ["data.augment.max_skip=2"])


def test_a_name_or_field_is_registered_once(toy):
    with pytest.raises(StoreError, match="name 'zero_red' is taken"):
        augment.register(zero_red, "other_prob", draw=coin, valid=toy.valid)
    with pytest.raises(StoreError, match="field 'hflip_prob' is taken"):
        augment.register(zero_red, "hflip_prob", draw=coin, valid=toy.valid, name="z2")
    with pytest.raises(StoreError, match="name 'frames' is taken"):
        augment.register(zero_red, "z_prob", draw=coin, valid=toy.valid, name="frames")


def test_the_toy_is_applied_by_the_dataset_when_its_field_is_on(store, toy):
    plain = ClipDataset(store, spec=ClipSpec(**AUGMENTED), seed=5)
    before = [plain[i] for i in range(len(plain))]
    ds = ClipDataset(store, spec=ClipSpec(**AUGMENTED, augment={"zero_red_prob": 1.0}), seed=5)
    items = [ds[i] for i in range(len(ds))]
    assert CALLS["applied"] == len(ds) and all(it["zero_red"] for it in items)
    for it, was in zip(items, before, strict=True):
        assert (it["frames"][..., 0] == 0).all()
        assert torch.equal(it["frames"][..., 1:], was["frames"][..., 1:])
        # drawn after the paper's three: their values (and so the clips) are as before
        assert (it["skip"], it["hflip"], it["tflip"]) == (was["skip"], was["hflip"], was["tflip"])
        assert torch.equal(it["poses"], was["poses"])
        assert torch.equal(it["positions"], was["positions"])
    assert collate_clips(items)["zero_red"].all()
    # by hand: off unless asked for; an unknown name is refused
    assert not ds.clip("a", 0)["zero_red"] and (ds.clip("a", 0, zero_red=True)["frames"][..., 0] == 0).all()  # fmt: skip
    with pytest.raises(TypeError, match="no augmentation"):
        ds.clip("a", 0, zero_blue=True)


def test_the_toy_field_is_set_by_the_config_and_round_trips(tmp_path, toy):
    cfg = load_config(None, ["data.augment.zero_red_prob=1"])
    assert cfg.data.augment == {"zero_red_prob": 1.0}  # an int is a probability's float
    save_config(cfg, tmp_path / "c.toml")
    assert load_config(tmp_path / "c.toml").data.augment == {"zero_red_prob": 1.0}
    assert cfg.data.clip_spec(None).augment == {"zero_red_prob": 1.0}
    assert cfg.data.clip_spec(None, augmented=False).augment == {}
    with pytest.raises(ConfigError, match=r"data.augment.zero_red_prob is 1.5; it must be in \[0, 1\]"):  # fmt: skip
        load_config(None, ["data.augment.zero_red_prob=1.5"])
    with pytest.raises(ConfigError, match="data.augment.zero_red_prob must be float"):
        load_config(None, ['data.augment.zero_red_prob="often"'])


def _train(tmp_path, name, *extra):
    store = tmp_path / "store"
    if not store.exists():  # 5 + 5 training clips of 3: three steps an epoch
        make_store(store, {"a": 12, "b": 12, "v": 7}, width=72, height=72)
    cfg = tiny_config(store, tmp_path / name, "epochs=1", *extra)
    run(cfg, LocalContext(tmp_path / name), log=lambda s: None)
    return [r["loss"] for r in records(tmp_path / name, "step")]


def test_training_applies_the_toy_when_its_field_is_on(tmp_path):
    without = _train(tmp_path, "without")  # the toy not registered: training as it was
    augment.register(zero_red, "zero_red_prob", draw=coin, valid=Range(0.0, 1.0, "a probability"))  # fmt: skip
    try:
        CALLS.clear()
        on = _train(tmp_path, "on", "data.augment.zero_red_prob=1.0")
        applied_on = CALLS["applied"]
        CALLS.clear()
        off = _train(tmp_path, "off")
        drawn_off, applied_off = CALLS["drawn"], CALLS["applied"]
    finally:
        augment.unregister("zero_red")
    assert applied_on == 10, "the training clips (10 an epoch) were not given the toy"
    assert applied_off == 0 and drawn_off > 0  # off: drawn for every clip, applied to none
    assert on != without  # red zeroed: other inputs, other losses
    assert off == without  # off, it takes nothing in or out: training bit for bit as before
