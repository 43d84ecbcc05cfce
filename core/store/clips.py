"""Clips for training: T consecutive frames of one sequence with their T-1 relative poses.

Augmentations (the paper's: random frame skipping, horizontal and temporal flips; all on the
fly and deterministic given (seed, epoch, clip index)) are registered in ``core.store.augment``,
which says in what order they draw and apply.

Frames are resampled from their sequence's calibration (the manifest's fx, fy, cx, cy) into
``ClipSpec.camera`` (``core.camera.resample``), or kept as stored when it is None.

Targets are 6-vectors (tx, ty, tz, rx, ry, rz) of T_rel_i = inv(P_i) @ P_{i+1}: metres and
radians in the camera frame of the earlier frame (the convention of ``core.geometry``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset, Sampler

from core import geometry
from core.camera import CameraError, Pinhole, canonical_frame, resamples_unchanged
from core.errors import ClipRangeError, StoreError
from core.store import (
    augment,
    augment_image,  # noqa: F401  (registers the image augmentations)
)
from core.store.augment import FRAMES, POSITIONS, ClipCut, Range
from core.store.reader import ClipStore

SPEC_RANGES = {
    "clip_length": Range(2, None, "frames a clip (2: one pair)"),
    "clip_stride": Range(1, None, "frames between clip starts"),
}
"""The valid values of ClipSpec's own fields; an augmentation's field is checked by the range
it registered (``core.store.augment``)."""


@dataclass(frozen=True)
class ClipSpec:
    """Which clips to cut and how to augment them."""

    clip_length: int = 11
    """T, frames per clip (T-1 frame pairs). The paper's example uses T = 11."""
    clip_stride: int = 10
    """Frames between the starts of consecutive clips (T-1: clips share one frame)."""
    max_skip: int = 1
    """Largest frame-skip factor drawn per clip; 1 disables frame skipping."""
    hflip_prob: float = 0.0
    """Probability of a horizontal flip of a clip."""
    tflip_prob: float = 0.0
    """Probability of a temporal flip of a clip."""
    camera: Pinhole | None = None
    """The model's canonical camera every frame is resampled into (``ModelConfig.camera``), or
    None to keep the frames as stored."""
    augment: dict[str, Any] = field(default_factory=dict, hash=False)
    """The strengths of the registered augmentations besides the three above, by field name
    (``core.store.augment``); one not given is off (its registered default)."""

    def __post_init__(self):
        object.__setattr__(self, "augment", dict(self.augment))  # the spec's own copy
        problem = spec_problem(self)
        if problem:
            raise StoreError(f"clip spec field {problem}")

    def strength(self, aug: augment.Augmentation) -> Any:
        """The value of ``aug``'s field: an attribute of the spec, or its ``augment`` entry."""
        return strength(self, aug)

    def unaugmented(self) -> ClipSpec:
        """The same clips with every augmentation off (validation's)."""
        own = {f.name for f in fields(self)}
        off = {a.field: a.default for a in augment.registered() if a.field in own}
        return dataclasses.replace(self, **off, augment={})


def strength(spec, aug: augment.Augmentation) -> Any:
    """The value of ``aug``'s field in ``spec``: a :class:`ClipSpec` or anything naming its
    fields alike (``trainer.config.DataConfig``): an attribute, else an ``augment`` entry."""
    if aug.field in _OWN_FIELDS:
        return getattr(spec, aug.field)
    return spec.augment.get(aug.field, aug.default)


def spec_problem(spec) -> str | None:
    """``"NAME is V; it must be ..."`` for the first field of ``spec`` (a :class:`ClipSpec`, or
    anything naming its fields alike: ``trainer.config.DataConfig``) outside its valid values,
    or an ``augment`` key no augmentation registered; None when all are valid. The one range
    check of a clip's settings: ClipSpec raises it as a StoreError, the trainer's config as a
    ConfigError before any work starts."""
    for name, valid in SPEC_RANGES.items():
        problem = valid.problem(getattr(spec, name))
        if problem:
            return f"{name} {problem}"
    for key in spec.augment:
        aug = augment.by_field(key)
        if key in _OWN_FIELDS:
            return f"augment.{key}: set {key} itself, not in the augment table"
        if aug is None:
            known = [a.field for a in augment.registered() if a.field not in _OWN_FIELDS]
            return (
                f"augment.{key} is the field of no registered augmentation (registered: "
                f"{', '.join(known) or 'none'}; see core.store.augment)"
            )
    for aug in augment.registered():
        problem = aug.valid.problem(strength(spec, aug))
        if problem:
            name = aug.field if aug.field in _OWN_FIELDS else f"augment.{aug.field}"
            return f"{name} {problem}"
    return None


_OWN_FIELDS = frozenset(f.name for f in fields(ClipSpec)) - {"augment"}


class ClipDataset(Dataset):
    """Clips from the sequences of a store; item i is deterministic given (seed, epoch, i).

    Each item is a dict: ``frames`` uint8 [T, H, W, 3] (RGB, as decoded: the layout change to
    the model's [T, 3, H, W] happens in ``core.loss.normalise_frames``, in the training process
    or on the GPU, not in the loader workers), ``poses`` float32 [T-1, 6],
    ``sequence`` (str), ``positions`` int64 [T] (store positions, in clip order), and each
    registered augmentation's value under its name (``skip``, ``hflip``, ``tflip``, ...:
    ``core.store.augment``).
    """

    def __init__(
        self,
        store: ClipStore,
        sequences: list[str] | None = None,
        spec: ClipSpec | None = None,
        seed: int = 0,
        cache_bytes: int = 0,
    ):
        self.store = store
        self.cache = FrameCache(cache_bytes)
        self.spec = spec or ClipSpec()
        self.seed = seed
        self.epoch = 0
        names = sequences if sequences is not None else store.sequences
        self.sequences = list(names)
        starts = []
        for name in self.sequences:
            poses = store.poses(name)  # raises for unknown sequences
            if not np.isfinite(poses).any():
                if sequences is not None:
                    raise StoreError(
                        f"{store.uri}: sequence {name} has no poses; training clips need poses"
                    )
                continue
            starts += [(name, s) for s in self._valid_starts(poses, store.frame_ids(name))]
        self._starts = starts
        self._poses = {}
        self._targets: dict[tuple, np.ndarray] = {}
        for n in sorted({s[0] for s in starts}):
            self._sequence_poses(n)
        # Every sequence's calibration is checked here, before any worker starts reading.
        self._cameras = {}
        if self.spec.camera is not None:
            self._cameras = {n: sequence_camera(store, n) for n in sorted(self._poses)}

    def _valid_starts(self, poses: np.ndarray, frame_ids: np.ndarray) -> list[int]:
        span = self.spec.clip_length - 1
        known = np.isfinite(poses).all(axis=(1, 2))
        # A clip is cut only where every frame it could use (at skip 1) has a pose, and not
        # across frames missing from the store (a salvaged log's lost chunk): a step between
        # frame ids larger than the sequence's usual one.
        bad_before = np.concatenate([[0], np.cumsum(~known)])
        steps = np.diff(frame_ids)
        usual = np.median(steps) if len(steps) else 1
        gap_before = np.concatenate([[0], np.cumsum(steps > usual)])
        starts = np.arange(0, len(poses) - span, self.spec.clip_stride)
        ok = (bad_before[starts + span + 1] - bad_before[starts] == 0) & (
            gap_before[starts + span] - gap_before[starts] == 0
        )
        return starts[ok].tolist()

    def set_epoch(self, epoch: int) -> None:
        """Choose the epoch: it changes every clip's augmentation draws."""
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self._starts)

    def __getitem__(self, index: int | tuple[int, int]) -> dict:
        """Clip ``index`` of the current epoch, or ``(epoch, index)``: a :class:`ClipSampler`
        made with ``with_epoch=True`` says the epoch with each index, so persistent DataLoader
        workers (whose copies of the dataset never see :meth:`set_epoch`) draw that epoch's
        augmentations."""
        epoch = self.epoch
        if isinstance(index, tuple):
            epoch, index = index
        if not 0 <= index < len(self._starts):
            raise IndexError(f"clip {index} of {len(self._starts)}")
        name, start = self._starts[index]
        rng = np.random.default_rng([self.seed, epoch, index])
        cut = self._cut(name, start)
        values = augment.draw_values(self.spec.strength, rng, cut)
        return self._make(name, cut, values)

    def clip(self, sequence: str, start: int, **values) -> dict:
        """One clip by hand: T frames from position ``start``, augmented by the values given
        by augmentation name (``skip=2``: every 2nd frame; ``hflip=True``...); the others are
        off."""
        cut = self._cut(sequence, start)
        names = [a.name for a in augment.registered()]
        unknown = set(values) - set(names)
        if unknown:
            raise TypeError(f"no augmentation {sorted(unknown)}; registered: {names}")
        values = {a.name: values.get(a.name, a.off) for a in augment.registered()}
        return self._make(sequence, cut, values)

    def _cut(self, name: str, start: int) -> ClipCut:
        """The clip of T frames from ``start`` before any augmentation."""
        n = self.store.num_frames(name)
        return ClipCut(start + np.arange(self.spec.clip_length), n)

    def _make(self, name: str, cut: ClipCut, values: dict[str, Any]) -> dict:
        """The item of ``cut`` augmented at ``values`` (by augmentation name), in the phases
        of ``core.store.augment``."""
        augment.apply_phase(POSITIONS, cut, values)
        positions = cut.positions
        step = self._check_positions(name, cut, values)
        cut.frames = self._frames(name, positions)
        augment.apply_phase(FRAMES, cut, values)
        # pair i is (positions[i], positions[i + 1]): the table's pair (j, j + skip) at its
        # earlier position j, inverted where the clip runs backwards
        table = self._pair_targets(name, abs(step), step < 0, cut.mirrored)
        targets = table[np.minimum(positions[:-1], positions[1:])]
        return {
            "frames": torch.from_numpy(np.ascontiguousarray(cut.frames)),
            "poses": torch.from_numpy(np.ascontiguousarray(targets)),
            "sequence": name,
            "positions": torch.from_numpy(np.ascontiguousarray(positions, dtype=np.int64)),
            **values,
        }

    def _check_positions(self, name: str, cut: ClipCut, values: dict[str, Any]) -> int:
        """The step between the clip's positions (+-skip), once they are checked: inside the
        sequence, one step apart, each with a rigid pose."""
        positions = cut.positions
        steps = np.diff(positions)
        if (
            positions.min() < 0
            or positions.max() >= cut.num_frames
            or steps[0] == 0
            or (steps != steps[0]).any()
        ):
            raise ClipRangeError(
                f"{self.store.uri}: sequence {name} has {cut.num_frames} frames; a clip of "
                f"{self.spec.clip_length} frames from {positions[0]} ({values}) needs positions "
                f"{positions.tolist()}, inside it and one step apart"
            )
        ok = self._sequence_poses(name)[1][positions]
        if not ok.all():
            bad = int(positions[~ok].min())
            raise StoreError(
                f"{self.store.uri}: sequence {name} position {bad}: no pose, or a pose that is "
                f"not a rigid transform (within {geometry.INPUT_TOLERANCE}); a clip needs a "
                "rigid pose at every frame (check the source's poses, re-ingest)"
            )
        return int(steps[0])

    def _sequence_poses(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """The sequence's (N, 4, 4) poses and which are usable (finite and rigid), checked
        once per sequence here instead of clip by clip."""
        got = self._poses.get(name)
        if got is None:
            poses = self.store.poses(name)
            got = self._poses[name] = (poses, geometry.rigid_mask(poses))
        return got

    def _pair_targets(self, name: str, skip: int, invert: bool, mirror: bool) -> np.ndarray:
        """``(N - skip, 6)`` float32 targets of every pair (j, j + skip) of the sequence,
        inverted and/or mirrored (NaN where a pose is unusable): computed once per sequence
        and augmentation, vectorised, where clip by clip the pose math cost ~2 % of reading
        the clip (``bench/store.py``). A clip's targets index it (see ``_make``), equal bit
        for bit to :func:`core.geometry.relative_pose6` of the clip's poses."""
        key = (name, skip, invert, mirror)
        table = self._targets.get(key)
        if table is None:
            poses, usable = self._sequence_poses(name)
            n = max(len(poses) - skip, 0)
            ok = usable[:n] & usable[skip : skip + n]
            table = np.full((n, 6), np.nan, np.float32)
            if ok.any():
                table[ok] = geometry.pair_pose6(
                    poses[:n][ok], poses[skip : skip + n][ok], invert=invert, mirror=mirror
                )
            table = self._targets[key] = table
        return table

    def warm_cache(self) -> int:
        """Decode every frame a clip of this dataset can read into the cache, once, up to its
        capacity (random frame skipping reaches a new frame in every epoch otherwise, so a
        cache filled on demand kept missing for several epochs); returns the frames added.
        Called before training starts: DataLoader workers forked after it share the frames."""
        if self.cache.capacity <= 0:
            return 0
        added = 0
        reach = self.spec.max_skip * (self.spec.clip_length - 1)
        for name in sorted({n for n, _ in self._starts}):
            starts = [s for n, s in self._starts if n == name]
            last = min(self.store.num_frames(name) - 1, max(starts) + reach)
            for pos in range(min(starts), last + 1):
                if self.cache.used >= self.cache.capacity:
                    return added
                before = self.cache.misses
                self.cache.get((name, pos), self._image)
                added += self.cache.misses - before
        return added

    def _frames(self, name: str, positions) -> np.ndarray:
        """The clip's (T, H, W, 3) uint8 frames in the model's camera, C-contiguous. Frames
        already in it (or kept as stored) are decoded straight into the clip's array; with a
        cache, each frame is decoded and resampled once per process and copied after that."""
        if self.cache.capacity > 0:
            return np.stack([self.cache.get((name, int(p)), self._image) for p in positions])
        camera = self.spec.camera
        if camera is None:
            return self.store.images(name, positions)
        src = self._cameras.get(name)
        if src is None:
            src = self._cameras[name] = sequence_camera(self.store, name)
        if resamples_unchanged(src, camera):
            frames = self.store.images(name, positions)
            if frames.shape[1:3] == (camera.height, camera.width):
                return frames
        return np.stack([self._image(name, int(p)) for p in positions])

    def _image(self, name: str, pos: int) -> np.ndarray:
        img = self.store.image(name, pos)
        if self.spec.camera is None:
            return img
        src = self._cameras.get(name)
        if src is None:
            src = self._cameras[name] = sequence_camera(self.store, name)
        return canonical_frame(
            img, src, self.spec.camera, f"{self.store.uri} sequence {name} position {pos}"
        )


class FrameCache:
    """Frames as the model sees them (decoded, resampled into its camera, before any flip),
    kept in this process's memory up to ``capacity`` bytes; past that, frames are decoded as
    before (nothing is evicted: a clip order is random, so any resident set is as good, and
    keeping the first ones costs no bookkeeping). A store that fits is decoded once per
    process instead of once per epoch: what decoding and resampling cost then leaves the
    training threads' cores after the first epoch. A DataLoader worker has a cache of its own
    (persistent workers keep theirs across epochs)."""

    def __init__(self, capacity: int = 0):
        self.capacity = int(capacity)
        self.used = 0
        self._frames: dict[tuple[str, int], np.ndarray] = {}
        self.hits = self.misses = 0

    def get(self, key: tuple[str, int], load) -> np.ndarray:
        """The frame of ``key`` = (sequence, position), from ``load(sequence, position)`` the
        first time; a read-only array (the clip copies it before flipping)."""
        img = self._frames.get(key)
        if img is not None:
            self.hits += 1
            return img
        self.misses += 1
        img = load(*key)
        if self.used + img.nbytes <= self.capacity:
            img = np.ascontiguousarray(img)
            img.setflags(write=False)
            self._frames[key] = img
            self.used += img.nbytes
        return img


def sequence_camera(store: ClipStore, sequence: str) -> Pinhole:
    """The calibration of a store sequence (a slice: its parent's) at the stored resolution,
    with its lens distortion (``SequenceMeta.distortion``; none in stores written before), or
    :class:`CameraError` naming the store and sequence when ingest recorded none or the lens
    model is one :class:`Pinhole` cannot undo."""
    meta = store.meta(sequence)
    if None in (meta.fx, meta.fy, meta.cx, meta.cy):
        raise CameraError(
            f"{store.uri}: sequence {sequence} has no camera calibration (fx, fy, cx, cy), so "
            "its frames cannot be resampled into the model's camera; re-ingest it with "
            "--fov DEG (the camera's horizontal field of view in degrees)"
        )
    width, height = meta.width, meta.height
    if not width or not height:  # a store written before the size was recorded
        img = store.image(sequence, 0)
        width, height = img.shape[1], img.shape[0]
    try:
        return Pinhole(
            meta.fx,
            meta.fy,
            meta.cx,
            meta.cy,
            width,
            height,
            meta.distortion,
            tuple(meta.distortion_coeffs or ()),
        )
    except CameraError as exc:
        raise CameraError(f"{store.uri}: sequence {sequence}: {exc}") from None


class ClipSampler(Sampler[int]):
    """This rank's share of an epoch's clips: a (seed, epoch) permutation, every world_size-th.

    Across ranks every clip appears exactly once per epoch (no padding, no overlap), so rank
    shares differ in length by at most one; the trainer evens out the steps. With
    ``with_epoch=True`` it yields ``(epoch, index)`` pairs (see :meth:`ClipDataset.__getitem__`).
    """

    def __init__(
        self,
        num_clips: int,
        rank: int = 0,
        world_size: int = 1,
        shuffle: bool = True,
        seed: int = 0,
        with_epoch: bool = False,
    ):
        if world_size < 1 or not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} is not in a world of size {world_size}")
        self.num_clips, self.rank, self.world_size = num_clips, rank, world_size
        self.shuffle, self.seed, self.epoch = shuffle, seed, 0
        self.with_epoch = with_epoch

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def indices(self) -> np.ndarray:
        if self.shuffle:
            order = np.random.default_rng([self.seed, self.epoch]).permutation(self.num_clips)
        else:
            order = np.arange(self.num_clips)
        return order[self.rank :: self.world_size]

    def __iter__(self):
        if self.with_epoch:
            return iter([(self.epoch, i) for i in self.indices().tolist()])
        return iter(self.indices().tolist())

    def __len__(self) -> int:
        return len(range(self.rank, self.num_clips, self.world_size))


def collate_clips(items: list[dict]) -> dict:
    """Stack a list of clip dicts into a batch (frames [B, T, H, W, 3], poses [B, T-1, 6], each
    augmentation's values [B])."""
    return {
        "frames": torch.stack([it["frames"] for it in items]),
        "poses": torch.stack([it["poses"] for it in items]),
        "positions": torch.stack([it["positions"] for it in items]),
        "sequence": [it["sequence"] for it in items],
        **{a.name: torch.tensor([it[a.name] for it in items]) for a in augment.registered()},
    }


def target_stats(ds: ClipDataset) -> tuple[list[float], list[float]]:
    """Per-component mean and standard deviation of the targets ``ds`` yields, (tx, ty, tz) in
    metres and (rx, ry, rz) in radians: every pair of the dataset's clips at every skip factor
    1..max_skip (equally likely, as drawn), mirrored with the horizontal-flip probability and
    reversed with the temporal-flip probability. Exact weighted moments, no sampling, so the
    same data gives the same normalisation on every rank and machine."""
    spec = ds.spec
    values, weights = [], []
    for name in sorted({n for n, _ in ds._starts}):
        poses = ds._sequence_poses(name)[0]
        starts = np.array([s for n, s in ds._starts if n == name])
        span = spec.clip_length - 1
        for k in range(1, spec.max_skip + 1):
            # the pairs of every clip at skip k (first frames start + k*j, j < T-1)
            firsts = (starts[:, None] + k * np.arange(span)[None]).ravel()
            firsts = np.unique(firsts[firsts + k < len(poses)])
            rel = np.linalg.inv(poses[firsts]) @ poses[firsts + k]
            rel = rel[np.isfinite(rel).all(axis=(1, 2))]
            if not len(rel):
                continue
            for flip, pf in ((False, 1 - spec.hflip_prob), (True, spec.hflip_prob)):
                for rev, pr in ((False, 1 - spec.tflip_prob), (True, spec.tflip_prob)):
                    if pf * pr == 0:
                        continue
                    r = np.linalg.inv(rel) if rev else rel
                    r = geometry.mirror_x(r) if flip else r
                    values.append(geometry.matrix_to_pose6(r))
                    weights.append(np.full(len(r), pf * pr / spec.max_skip / len(r)))
    if not values:
        raise StoreError(f"{ds.store.uri}: no training pairs to compute target statistics from")
    v, w = np.concatenate(values), np.concatenate(weights)
    mean = np.average(v, axis=0, weights=w)
    std = np.sqrt(np.average((v - mean) ** 2, axis=0, weights=w))
    # a component that never varies (a flat world's ty) must not divide by ~0
    std = np.maximum(std, 1e-3 * max(float(std.max()), 1e-6))
    return mean.tolist(), std.tolist()
