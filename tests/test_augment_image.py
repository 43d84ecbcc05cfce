"""The image augmentations (core.store.augment_image): off by default, each switched on alone
by its field, each doing what it says to the pixels and nothing to the targets; the camera
ones keep every pixel's ray (a frame a narrower or coarser camera would have given, resampled
into the canonical camera, checked against the renderer drawing through that camera)."""

import cv2
import numpy as np
import pytest
import torch
from factories import make_store
from trainer_setup import records, tiny_config

from core.camera import FILL, Pinhole, resample
from core.store import ClipDataset, ClipSpec, ClipStore, augment
from core.store.augment_image import crop_window
from core.store.clips import collate_clips
from trainer.config import ConfigError, load_config
from trainer.loop import LocalContext, run

NAMES = ("downscale", "crop", "blur", "gain", "gamma", "colour", "frame_gain", "noise")
ON = {
    "downscale_max": 0.5,
    "crop_max": 0.3,
    "blur_max": 1.5,
    "gain_range": 0.3,
    "gamma_range": 0.3,
    "colour_range": 0.1,
    "frame_gain_range": 0.1,
    "noise_max": 3.0,
}
FIELD = dict(zip(NAMES, ON, strict=True))
CLIPS = dict(clip_length=4, clip_stride=3, max_skip=2, hflip_prob=0.5, tflip_prob=0.5)


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    root = tmp_path_factory.mktemp("s") / "s"
    make_store(root, {"a": 30, "b": 21}, width=64, height=32, encoding="raw", moving=True)
    return ClipStore.open(root)


def _items(store, **augment_table):
    ds = ClipDataset(store, spec=ClipSpec(**CLIPS, augment=augment_table), seed=3)
    return [ds[i] for i in range(len(ds))]


def test_off_by_default_and_each_one_alone_changes_only_its_own(store):
    plain = _items(store)
    assert all(it["downscale"] == 1.0 and it["noise"] == (0.0, it["noise"][1]) for it in plain)
    for name, field in FIELD.items():
        on = _items(store, **{field: ON[field]})
        changed = 0
        for it, was in zip(on, plain, strict=True):
            # drawn for every clip, on or off: every other value is as it was
            assert all(it[n] == was[n] for n in NAMES + ("skip", "hflip", "tflip") if n != name)
            assert torch.equal(it["poses"], was["poses"])  # the targets stand
            assert torch.equal(it["positions"], was["positions"])
            changed += not torch.equal(it["frames"], was["frames"])
        assert changed > 0.5 * len(on), name
        again = _items(store, **{field: ON[field]})  # the same clip every time it is cut
        assert all(torch.equal(a["frames"], b["frames"]) for a, b in zip(on, again, strict=True))
    batch = collate_clips(_items(store, **ON)[:4])
    assert batch["colour"].shape == (4, 3) and batch["frame_gain"].shape == (
        4,
        CLIPS["clip_length"],
    )


def _clip(store, **values):
    ds = ClipDataset(store, spec=ClipSpec(clip_length=3, clip_stride=2), seed=0)
    return ds.clip("a", 4, **values)["frames"].numpy()


def test_the_photometric_ones_do_what_they_say(store):
    base = _clip(store).astype(np.float64)
    g = _clip(store, gain=1.2).astype(np.float64)
    lit = base < 200  # not clipped at 255
    assert np.allclose(g[lit], base[lit] * 1.2, atol=0.51)
    gam = _clip(store, gamma=2.0).astype(np.float64)
    assert np.allclose(gam, np.rint(255 * (base / 255) ** 2.0), atol=0.51)
    c = _clip(store, colour=(1.0, 0.9, 1.1)).astype(np.float64)
    assert np.array_equal(c[..., 0], base[..., 0]) and np.allclose(
        c[..., 1], base[..., 1] * 0.9, atol=0.51
    )
    f = _clip(store, frame_gain=(1.0, 0.8, 1.1)).astype(np.float64)
    assert np.array_equal(f[0], base[0]) and np.allclose(f[1], base[1] * 0.8, atol=0.51)
    n = _clip(store, noise=(3.0, 7)).astype(np.float64) - base
    assert 2.7 < n[(base > 15) & (base < 240)].std() < 3.3 and abs(n.mean()) < 0.1
    b = _clip(store, blur=1.5).astype(np.float64)
    lap = lambda x: np.abs(cv2.Laplacian(x[0], cv2.CV_64F)).mean()  # noqa: E731
    assert lap(b) < 0.6 * lap(base) and abs(b.mean() - base.mean()) < 2.0


def test_crop_keeps_the_window_as_it_was_and_sees_nothing_outside(store):
    base = _clip(store)
    value = (0.7, 0.25, 0.8)
    x0, y0, w, h = crop_window(64, 32, value)
    out = _clip(store, crop=value)
    inside = np.zeros((32, 64), bool)
    inside[y0 : y0 + h, x0 : x0 + w] = True
    assert np.array_equal(out[:, inside], base[:, inside])
    assert (out[:, ~inside] == FILL).all() and 0.4 < inside.mean() < 0.55


def test_downscale_is_a_coarser_sensor_resampled_into_the_camera(store):
    base = _clip(store)
    out = _clip(store, downscale=0.5)
    small = cv2.resize(base[1], (32, 16), interpolation=cv2.INTER_AREA)
    cam = Pinhole.kitti(64, 32)
    assert np.array_equal(out[1], resample(small, cam.scaled(32, 16), cam))
    assert np.abs(out.astype(int) - base).mean() > 1.0


def test_the_camera_ones_are_the_frames_another_camera_renders():
    # The claim behind "intrinsics updated, resampling exact": a crop (a narrower lens) and a
    # downscale (a coarser sensor) of the canonical frame are what the renderer draws through
    # that camera, resampled into the canonical one; a zoom, or a principal point off by a
    # pixel, is further from it. (No vignetting: it darkens by distance from each image's
    # own centre, a property of the sensor, not of the rays.)
    from ingest.synth import Renderer, World, generate_motion
    from ingest.synth.sensor import Sensor

    poses = generate_motion(12, seed=2)
    world = World.build(poses, seed=2)
    W, H = 192, 64
    cam, flat = Pinhole.kitti(W, H), Sensor(vignette=0.0)

    def drawn(camera):
        img = Renderer(world, camera.width, camera.height, camera.intrinsics, flat).render(poses[6])
        return resample(img, camera, cam).astype(int)

    def augmented(field, value):
        cut = augment.ClipCut(np.arange(1), 1, frames=drawn(cam).astype(np.uint8)[None].copy())
        augment.by_field(field).apply(cut, value)
        return cut.frames[0].astype(int)

    value = (0.6, 0.3, 0.5)
    x0, y0, w, h = crop_window(W, H, value)
    win = np.s_[y0 : y0 + h, x0 : x0 + w]
    got = augmented("crop_max", value)[win]
    err = {
        dx: np.abs(
            got - drawn(Pinhole(cam.fx, cam.fy, cam.cx - x0 + dx, cam.cy - y0, w, h))[win]
        ).mean()
        for dx in (-1, 0, 1)
    }
    assert err[0] < 1.0 and err[0] < 0.5 * min(err[-1], err[1]), err
    got = augmented("downscale_max", 0.5)
    coarse = cam.scaled(W // 2, H // 2)
    near = np.abs(got - drawn(coarse)).mean()
    zoomed = Pinhole(coarse.fx * 1.03, coarse.fy * 1.03, coarse.cx, coarse.cy, W // 2, H // 2)
    far = np.abs(got - drawn(zoomed)).mean()
    assert near < 0.5 * far, (near, far)  # (the renderer samples its textures per pixel)


def test_the_fields_are_config_keys_with_ranges_and_validation_is_never_augmented():
    cfg = load_config(None, [f"data.augment.{k}={v}" for k, v in ON.items()])
    assert cfg.data.augment == ON
    assert cfg.data.clip_spec(None, augmented=False).augment == {}
    for bad, msg in (("crop_max=0.95", r"in \[0, 0.9\]"), ("noise_max=-1", r"in \[0, 25\]")):
        with pytest.raises(ConfigError, match=rf"data.augment.{bad.split('=')[0]} is .*{msg}"):
            load_config(None, [f"data.augment.{bad}"])


def test_training_runs_with_every_one_on(tmp_path):
    store = make_store(tmp_path / "store", {"a": 12, "b": 12, "v": 7}, width=72, height=72)
    cfg = tiny_config(store, tmp_path / "on", "epochs=1",
                      *[f"data.augment.{k}={v}" for k, v in ON.items()])  # fmt: skip
    run(cfg, LocalContext(tmp_path / "on"), log=lambda s: None)
    losses = [r["loss"] for r in records(tmp_path / "on", "step")]
    assert len(losses) == 3 and np.isfinite(losses).all()
