"""Sequence slices: ``"08[3430:4071]"`` names store positions 3430 … 4070 of sequence 08.

Wherever a sequence name is taken (``data.train_sequences``, ``data.val_sequences``,
``data.test_sequences``, ``evaluate checkpoint --sequences``, the clip dataset, the reader), a
slice may stand instead: Python's half-open ``[start:stop]`` over the sequence's stored
positions (for a KITTI sequence, its frame numbers), either end optional. A slice behaves as a
sequence of its own: positions count from its first frame, its poses are the parent's rows, and
clips are cut inside it only, so a validation slice of a training sequence shares no clip and no
frame pair with the training slice beside it.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from core.errors import StoreError

_SLICE = re.compile(r"^(?P<name>[^\[\]]+)\[(?P<start>\d*):(?P<stop>\d*)\]$")


@dataclass(frozen=True)
class SequenceRef:
    """A whole sequence (``start`` 0, ``stop`` None) or a slice of one."""

    name: str
    start: int = 0
    stop: int | None = None

    @property
    def whole(self) -> bool:
        return self.start == 0 and self.stop is None

    def overlaps(self, other: SequenceRef) -> bool:
        if self.name != other.name:
            return False
        inf = float("inf")
        return max(self.start, other.start) < min(self.stop or inf, other.stop or inf)

    def __str__(self) -> str:
        if self.whole:
            return self.name
        return f"{self.name}[{self.start}:{'' if self.stop is None else self.stop}]"


def parse_sequence(spec: str) -> SequenceRef:
    """``"08"`` -> the whole of 08; ``"08[3430:4071]"``, ``"08[3430:]"``, ``"08[:3430]"``."""
    if "[" not in spec and "]" not in spec:
        return SequenceRef(spec)
    m = _SLICE.match(spec)
    if m is None:
        raise StoreError(
            f"sequence {spec!r}: expected NAME or NAME[START:STOP] (store positions, "
            "half-open, e.g. 08[3430:4071])"
        )
    start = int(m["start"]) if m["start"] else 0
    stop = int(m["stop"]) if m["stop"] else None
    if stop is not None and stop <= start:
        raise StoreError(f"sequence {spec!r}: the slice is empty (stop <= start)")
    return SequenceRef(m["name"], start, stop)


def file_stem(spec: str) -> str:
    """A file name for a sequence or slice: ``08[3430:4071]`` -> ``08_3430-4071``."""
    ref = parse_sequence(spec)
    if ref.whole:
        return ref.name
    return f"{ref.name}_{ref.start}-{'end' if ref.stop is None else ref.stop}"


def overlapping(a: list[str], b: list[str]) -> list[tuple[str, str]]:
    """Pairs (x in a, y in b) that share a frame."""
    ra, rb = [parse_sequence(s) for s in a], [parse_sequence(s) for s in b]
    return [(str(x), str(y)) for x in ra for y in rb if x.overlaps(y)]
