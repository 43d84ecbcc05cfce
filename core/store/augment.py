"""The clip augmentations: one registry, in the order their random draws are made.

Each augmentation is one registered function and one field (its strength: a probability, a
largest skip factor...). For every clip, ``ClipDataset`` (``core.store.clips``):

1. draws one value per augmentation, in registry order, from the clip's generator
   ``np.random.default_rng([seed, epoch, clip index])`` (every augmentation draws for every
   clip, on or off, so turning one on never changes another's draws, and a new one, registered
   last, leaves the existing ones' values as they were);
2. applies the ``POSITIONS`` augmentations, in registry order, before any frame is read: they
   choose which stored frames the clip takes and in which order;
3. reads the frames, then applies the ``FRAMES`` augmentations, in registry order, to the
   pixels;
4. takes the targets of the clip's pairs (``positions[i]``, ``positions[i + 1]``), mirrored if a
   ``FRAMES`` augmentation mirrored the images (``ClipCut.mirrored``).

The paper's three, registered here in the order the clip's generator has always drawn them:
random frame skipping (``max_skip``), horizontal flip (``hflip_prob``), temporal flip
(``tflip_prob``). Their fields are ``ClipSpec`` / ``DataConfig`` attributes (the recipes name
them); the field of any other augmentation is a key of their ``augment`` table (``[data.augment]
NAME = value`` in a config, ``--set data.augment.NAME=value``), valid once it is registered and
at its ``default`` (off) when unset. Adding one is one function, registered with its field::

    @augmentation("grey_prob", draw=coin, valid=Range(0.0, 1.0, "a probability"))
    def grey(cut: ClipCut, on: bool) -> None:
        # with probability grey_prob: the clip in grey levels
        if on:
            cut.frames[:] = cut.frames.mean(axis=3, keepdims=True).astype(np.uint8)

and a config turns it on: ``[data.augment] grey_prob = 0.2``; clip items and batches carry its
drawn value as ``grey``.

A module registering an augmentation must be imported wherever clips are cut (DataLoader
workers forked from the trainer inherit the registry; spawned ones import ``core.store.clips``
only). Two helpers of ``core.store.clips`` reason about the paper's three exactly instead of
clip by clip, and know them by name: ``target_stats`` (the targets' moments under skipping and
flips) and ``ClipDataset.warm_cache`` (how far skipping reaches); an augmentation that only
changes pixels needs neither.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from core.errors import StoreError

POSITIONS = "positions"
"""Phase of an augmentation that chooses the clip's frames (before they are read)."""
FRAMES = "frames"
"""Phase of an augmentation that changes the clip's pixels (after they are read)."""

ITEM_KEYS = ("frames", "poses", "sequence", "positions")
"""The clip item's own keys: an augmentation's name (its item key) must be none of them."""


@dataclass
class ClipCut:
    """One clip while ``ClipDataset`` cuts it: what an augmentation reads and changes."""

    positions: np.ndarray
    """int64 [T]: the store positions the clip takes, in clip order; ``start, start + 1, ...``
    until a ``POSITIONS`` augmentation changes them. Pair i is (``positions[i]``,
    ``positions[i + 1]``), and its target is the relative pose of those two frames, so the
    targets follow the positions (which keep one step, +-skip, between frames)."""
    num_frames: int
    """Frames in the clip's sequence: every position must stay below it."""
    frames: np.ndarray | None = None
    """uint8 [T, H, W, 3] RGB in the model's camera, set before the ``FRAMES`` phase: the clip's
    own writable copy (a cached frame was copied), so it may be changed in place."""
    mirrored: bool = False
    """The images are mirrored left-right: the targets are conjugated by M = diag(-1, 1, 1)
    (``core.geometry.mirror_x``)."""


@dataclass(frozen=True)
class Range:
    """The valid values of a field: ``low <= value <= high`` (None: unbounded)."""

    low: float | None
    high: float | None
    what: str
    """What the value is, for the message ("a probability")."""

    def problem(self, value) -> str | None:
        """``"is V; it must be ..."`` for a value outside, or None."""
        if (self.low is not None and value < self.low) or (
            self.high is not None and value > self.high
        ):
            bounds = (
                f">= {self.low:g}" if self.high is None else f"in [{self.low:g}, {self.high:g}]"
            )
            return f"is {value!r}; it must be {bounds} ({self.what})"
        return None


Draw = Callable[[np.random.Generator, Any, ClipCut], Any]
"""``draw(rng, strength, cut)``: one clip's value of an augmentation, from its generator."""


@dataclass(frozen=True)
class Augmentation:
    """One registered augmentation."""

    name: str
    """Its key in a clip item and a batch: the value drawn for the clip (``skip``, ``hflip``)."""
    field: str
    """The ``ClipSpec`` / ``DataConfig`` field of its strength (an attribute or an ``augment``
    table key)."""
    apply: Callable[[ClipCut, Any], None]
    """``apply(cut, value)``: changes the cut (at the value that means off: nothing)."""
    draw: Draw
    phase: str
    """``POSITIONS`` or ``FRAMES``."""
    valid: Range
    """The field's valid values."""
    default: Any
    """The field's value that turns it off (``ClipSpec``'s default; its type is the field's)."""
    off: Any
    """The value that changes nothing: a clip cut by hand (``ClipDataset.clip``) takes it unless
    told otherwise."""


_REGISTRY: dict[str, Augmentation] = {}


def register(
    apply: Callable[[ClipCut, Any], None],
    field: str,
    *,
    draw: Draw,
    valid: Range,
    default: Any = 0.0,
    off: Any = False,
    phase: str = FRAMES,
    name: str | None = None,
) -> Augmentation:
    """Register ``apply`` (named ``name``, else its function name) last in the registry."""
    name = name or apply.__name__
    if phase not in (POSITIONS, FRAMES):
        raise StoreError(f"augmentation {name}: phase must be {POSITIONS!r} or {FRAMES!r}")
    if name in ITEM_KEYS or name in _REGISTRY:
        raise StoreError(f"augmentation name {name!r} is taken")
    if any(a.field == field for a in _REGISTRY.values()):
        raise StoreError(f"augmentation field {field!r} is taken")
    aug = Augmentation(name, field, apply, draw, phase, valid, default, off)
    _REGISTRY[name] = aug
    return aug


def augmentation(field: str, **kwargs) -> Callable:
    """Decorator form of :func:`register`; returns the function unchanged."""

    def deco(apply):
        register(apply, field, **kwargs)
        return apply

    return deco


def unregister(name: str) -> None:
    """Take an augmentation out of the registry (tests)."""
    del _REGISTRY[name]


def registered() -> tuple[Augmentation, ...]:
    """Every augmentation, in registry order: the order of the draws and, per phase, of the
    applications."""
    return tuple(_REGISTRY.values())


def by_field(field: str) -> Augmentation | None:
    return next((a for a in _REGISTRY.values() if a.field == field), None)


def draw_values(strength: Callable[[Augmentation], Any], rng, cut: ClipCut) -> dict[str, Any]:
    """One clip's value of every augmentation, drawn in registry order; ``strength(aug)`` is
    the value of its field."""
    return {a.name: a.draw(rng, strength(a), cut) for a in _REGISTRY.values()}


def apply_phase(phase: str, cut: ClipCut, values: dict[str, Any]) -> None:
    """Apply the augmentations of ``phase`` in registry order at their ``values``."""
    for a in _REGISTRY.values():
        if a.phase == phase:
            a.apply(cut, values[a.name])


# ------------------------------------------------------------------------------------------
# Draws


def coin(rng: np.random.Generator, prob: float, cut: ClipCut) -> bool:
    """True with probability ``prob`` (one ``rng.random()``)."""
    return bool(rng.random() < prob)


def skip_factor(rng: np.random.Generator, max_skip: int, cut: ClipCut) -> int:
    """k uniform in 1..max_skip (one ``rng.integers``), cut short to the largest k whose clip
    still ends inside the sequence."""
    k = int(rng.integers(1, max_skip + 1))
    start, span = int(cut.positions[0]), len(cut.positions) - 1
    return max(1, min(k, (cut.num_frames - 1 - start) // span))


# ------------------------------------------------------------------------------------------
# The paper's three, in the order of their draws


@augmentation(
    "max_skip",
    name="skip",
    draw=skip_factor,
    valid=Range(1, None, "the largest frame skip"),
    default=1,
    off=1,
    phase=POSITIONS,
)
def skip(cut: ClipCut, k: int) -> None:
    """Random frame skipping: every k-th stored frame, which simulates faster driving."""
    cut.positions = cut.positions[0] + k * (cut.positions - cut.positions[0])


@augmentation("hflip_prob", draw=coin, valid=Range(0.0, 1.0, "a probability"))
def hflip(cut: ClipCut, on: bool) -> None:
    """Horizontal flip: every image mirrored left-right, every relative pose conjugated by M.
    The frames are already resampled into the model's canonical camera, whose principal point
    is centred: only then is the flipped image the mirrored scene seen by the same camera
    (``core.camera``)."""
    if on:
        for f in cut.frames:  # in place: the clip is copied once, when decoded
            cv2.flip(f, 1, dst=f)
        cut.mirrored = True


@augmentation("tflip_prob", draw=coin, valid=Range(0.0, 1.0, "a probability"), phase=POSITIONS)
def tflip(cut: ClipCut, on: bool) -> None:
    """Temporal flip: the frames in reverse order; the targets follow (reversed and inverted)."""
    if on:
        cut.positions = cut.positions[::-1]
