"""The clip dataset: targets, augmentations, determinism and rank sharding."""

import itertools

import numpy as np
import pytest
import torch
from factories import make_images, make_poses, make_store
from torch.utils.data import DataLoader

from core import geometry
from core.errors import ClipRangeError, StoreError
from core.store import ClipDataset, ClipSampler, ClipSpec, ClipStore
from core.store.clips import collate_clips


@pytest.fixture
def store(tmp_path):
    make_store(tmp_path, {"a": 30, "b": 21}, encoding="raw")
    return ClipStore.open(tmp_path)


def test_clip_targets_are_relative_poses(store):
    ds = ClipDataset(store, spec=ClipSpec(clip_length=5, clip_stride=4))
    item = ds.clip("a", 3, skip=2)
    assert item["frames"].shape == (5, 16, 32, 3) and item["frames"].dtype == torch.uint8
    assert item["poses"].shape == (4, 6)
    positions = [3, 5, 7, 9, 11]
    assert item["positions"].tolist() == positions
    expected = geometry.matrix_to_pose6(geometry.relative_poses(make_poses(30)[positions]))
    np.testing.assert_allclose(item["poses"].numpy(), expected, rtol=1e-6, atol=1e-7)
    images = make_images(30)
    np.testing.assert_array_equal(item["frames"][2].numpy(), images[7])


def test_clip_index_covers_sequences(store):
    ds = ClipDataset(store, spec=ClipSpec(clip_length=5, clip_stride=4))
    # a: starts 0,4,...,24 (start+4 <= 29) -> 7; b: 0..16 -> 5
    assert len(ds) == 12
    for i in range(len(ds)):
        item = ds[i]
        assert item["positions"].max() < store.num_frames(item["sequence"])


def test_horizontal_flip(store):
    ds = ClipDataset(store, spec=ClipSpec(clip_length=4))
    plain, flipped = ds.clip("a", 2), ds.clip("a", 2, hflip=True)
    torch.testing.assert_close(flipped["frames"], plain["frames"].flip(-2))
    expected = geometry.mirror_x_pose6(plain["poses"].double().numpy())
    np.testing.assert_allclose(flipped["poses"].numpy(), expected, atol=1e-6)
    # a right turn becomes a left turn, forward stays forward
    assert torch.equal(flipped["poses"][:, 4].sign(), -plain["poses"][:, 4].sign())
    torch.testing.assert_close(flipped["poses"][:, 2], plain["poses"][:, 2])


def test_temporal_flip(store):
    ds = ClipDataset(store, spec=ClipSpec(clip_length=4))
    plain, rev = ds.clip("a", 2), ds.clip("a", 2, tflip=True)
    torch.testing.assert_close(rev["frames"], plain["frames"].flip(0))
    assert rev["positions"].tolist() == plain["positions"].tolist()[::-1]
    expected = geometry.reverse_relative_pose6(plain["poses"].double().numpy())
    np.testing.assert_allclose(rev["poses"].numpy(), expected, atol=1e-6)
    assert (rev["poses"][:, 2] < 0).all()  # driving backwards


def test_augmentation_is_deterministic_per_seed_and_epoch(store):
    spec = ClipSpec(clip_length=4, clip_stride=3, max_skip=3, hflip_prob=0.5, tflip_prob=0.5)

    def draws(seed, epoch):
        ds = ClipDataset(store, spec=spec, seed=seed)
        ds.set_epoch(epoch)
        return [(ds[i]["skip"], ds[i]["hflip"], ds[i]["tflip"]) for i in range(len(ds))]

    assert draws(0, 0) == draws(0, 0)
    assert draws(0, 0) != draws(0, 1)
    assert draws(0, 0) != draws(1, 0)
    flat = draws(0, 0) + draws(0, 1)
    assert {d[0] for d in flat} == {1, 2, 3}
    assert {d[1] for d in flat} == {True, False} and {d[2] for d in flat} == {True, False}


def test_frame_skip_never_passes_the_end(store):
    spec = ClipSpec(clip_length=6, clip_stride=1, max_skip=5)
    ds = ClipDataset(store, spec=spec)
    for epoch in range(3):
        ds.set_epoch(epoch)
        for i in range(len(ds)):
            item = ds[i]
            assert item["positions"].max() < store.num_frames(item["sequence"])
            assert torch.all(item["positions"].diff().abs() == item["skip"])


def test_clip_past_the_end(store):
    ds = ClipDataset(store, spec=ClipSpec(clip_length=5))
    with pytest.raises(ClipRangeError, match="sequence b has 21 frames"):
        ds.clip("b", 18)
    with pytest.raises(ClipRangeError, match="no sequence"):
        ds.clip("zz", 0)


def test_sequences_without_poses(tmp_path):
    make_store(tmp_path / "s", {"nopose": 10}, poses=False)
    make_store(tmp_path / "s", {"pose": 10})
    store = ClipStore.open(tmp_path / "s")
    ds = ClipDataset(store, spec=ClipSpec(clip_length=3, clip_stride=2))
    assert {ds[i]["sequence"] for i in range(len(ds))} == {"pose"}
    with pytest.raises(StoreError, match="has no poses"):
        ClipDataset(store, sequences=["nopose"])


def test_bad_spec():
    with pytest.raises(StoreError, match="clip spec field clip_length is 1; it must be >= 2"):
        ClipSpec(clip_length=1)
    with pytest.raises(StoreError, match=r"field hflip_prob is 2.0; it must be in \[0, 1\]"):
        ClipSpec(hflip_prob=2.0)


@pytest.mark.parametrize("n,world", [(12, 1), (12, 2), (13, 2), (13, 3), (5, 4), (3, 4)])
def test_sampler_shards_without_overlap_or_loss(n, world):
    for epoch in range(3):
        shares = []
        for rank in range(world):
            s = ClipSampler(n, rank=rank, world_size=world, seed=7)
            s.set_epoch(epoch)
            shares.append(list(s))
            assert len(s) == len(shares[-1])
        flat = [i for share in shares for i in share]
        assert sorted(flat) == list(range(n))
        assert max(map(len, shares)) - min(map(len, shares)) <= 1


def test_sampler_reshuffles_each_epoch():
    s = ClipSampler(50, seed=1)
    first = list(s)
    s.set_epoch(1)
    assert list(s) != first and sorted(list(s)) == sorted(first)


def test_dataloader_workers_give_the_same_clips(store):
    ds = ClipDataset(store, spec=ClipSpec(clip_length=4, max_skip=2, hflip_prob=0.5), seed=3)
    sampler = ClipSampler(len(ds), seed=3, shuffle=False)
    direct = collate_clips([ds[i] for i in sampler])
    loader = DataLoader(
        ds, batch_size=len(ds), sampler=sampler, num_workers=2, collate_fn=collate_clips
    )
    (batch,) = list(loader)
    torch.testing.assert_close(batch["frames"], direct["frames"])
    torch.testing.assert_close(batch["poses"], direct["poses"])


def test_persistent_workers_draw_each_epochs_augmentations(store):
    """The training loader's workers persist across epochs and never see set_epoch: the
    sampler says the epoch with each index, so epoch 1 through persistent workers is epoch 1
    as the dataset draws it in this process (and differs from epoch 0)."""
    spec = ClipSpec(clip_length=4, max_skip=3, hflip_prob=0.5, tflip_prob=0.5)
    ds = ClipDataset(store, spec=spec, seed=3)
    sampler = ClipSampler(len(ds), seed=3, with_epoch=True)
    loader = DataLoader(ds, batch_size=len(ds), sampler=sampler, num_workers=1,
                        collate_fn=collate_clips, persistent_workers=True)  # fmt: skip
    got = []
    for epoch in (0, 1):
        sampler.set_epoch(epoch)
        (batch,) = list(loader)
        ds.set_epoch(epoch)
        direct = collate_clips([ds[i] for _, i in sampler])
        torch.testing.assert_close(batch["poses"], direct["poses"])
        torch.testing.assert_close(batch["skip"], direct["skip"])
        got.append(batch)
    assert not torch.equal(got[0]["skip"], got[1]["skip"])  # other draws in another epoch


def _clip_as_before(ds, name, positions, hflip, tflip):
    """The clip as ClipDataset made it before frames were decoded into the clip's array and
    the poses checked once per sequence: np.stack of each image, the checked pose chain."""
    from core.store.clips import canonical_frame

    poses = ds.store.poses(name)
    rel = geometry.relative_poses(poses[positions])
    images = [ds.store.image(name, int(p)) for p in positions]
    if ds.spec.camera is not None:
        src = ds._cameras[name]
        images = [canonical_frame(img, src, ds.spec.camera, "") for img in images]
    if tflip:
        images, rel = images[::-1], geometry.reverse_relative(rel)
    if hflip:
        images, rel = [img[:, ::-1] for img in images], geometry.mirror_x(rel)
    return np.stack(images), geometry.matrix_to_pose6(rel).astype(np.float32)


@pytest.mark.parametrize(
    "encoding,camera",
    [("png", None), ("raw", None), ("png", "same"), ("jpeg", "other")],
)
def test_clips_are_bit_for_bit_what_stacking_the_images_gave(tmp_path, encoding, camera):
    from core.camera import Pinhole

    make_store(tmp_path, {"a": 30, "b": 21}, width=40, height=24, encoding=encoding)
    cam = {None: None, "same": Pinhole.kitti(40, 24), "other": Pinhole.kitti(20, 12)}[camera]
    ds = ClipDataset(
        ClipStore.open(tmp_path),
        spec=ClipSpec(clip_length=4, clip_stride=2, max_skip=2, camera=cam),
    )
    n = {name: ds.store.num_frames(name) for name in ("a", "b")}
    for (name, start), skip, hflip, tflip in itertools.product(
        ds._starts[::3], (1, 2), (False, True), (False, True)
    ):
        positions = start + skip * np.arange(4)
        if positions[-1] >= n[name]:
            continue
        got = ds.clip(name, start, skip=skip, hflip=hflip, tflip=tflip)
        frames, poses = _clip_as_before(ds, name, positions, hflip, tflip)
        assert got["frames"].is_contiguous() and got["poses"].is_contiguous()
        np.testing.assert_array_equal(got["frames"].numpy(), frames)
        np.testing.assert_array_equal(got["poses"].numpy(), poses)


def test_a_non_rigid_pose_names_its_position_when_a_clip_reads_it(tmp_path):
    make_store(tmp_path, {"a": 12}, encoding="raw")
    store = ClipStore.open(tmp_path)
    ds = ClipDataset(store, spec=ClipSpec(clip_length=3, clip_stride=2))
    poses, _ = ds._sequence_poses("a")
    bent = poses.copy()
    bent[5, :3, :3] *= 1.1  # scaled: not a rotation
    ds._poses["a"] = (bent, geometry.rigid_mask(bent))
    ds.clip("a", 0)  # clips without it still read
    with pytest.raises(StoreError, match="sequence a position 5: .*not a rigid transform"):
        ds.clip("a", 4)
