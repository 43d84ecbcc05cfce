"""``ingest kitti``: a KITTI odometry folder -> clip store.

PNG frames kept at their size are stored byte for byte (after a decode that proves they are
readable); ``--resize`` or another ``--encoding`` decodes, resizes (area filter) and re-encodes.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
from tqdm import tqdm

from core.store import SequenceMeta, StoreWriter
from core.store.codec import encode_image
from core.store.writer import DEFAULT_FRAMES_PER_SHARD
from ingest.errors import IngestError
from ingest.kitti import KittiSequence, list_sequences, open_sequence, read_frame


@dataclass
class IngestReport:
    """What an ingest wrote: per-sequence frame counts and totals."""

    store: str
    frames: dict[str, int] = field(default_factory=dict)
    with_poses: dict[str, bool] = field(default_factory=dict)
    bytes_read: int = 0
    seconds: float = 0.0

    @property
    def total_frames(self) -> int:
        return sum(self.frames.values())

    def summary(self) -> str:
        rate = self.total_frames / self.seconds if self.seconds > 0 else float("nan")
        seqs = ", ".join(
            f"{k} ({n} frames{'' if self.with_poses[k] else ', no poses'})"
            for k, n in self.frames.items()
        )
        return (
            f"wrote {self.total_frames} frames of {len(self.frames)} sequence(s) to {self.store} "
            f"in {self.seconds:.1f} s ({rate:.0f} frames/s): {seqs}"
        )


def parse_size(text: str) -> tuple[int, int]:
    """'640x192' -> (640, 192)."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise IngestError(f"size {text!r}: expected WIDTHxHEIGHT, e.g. 640x192") from None
    if w < 1 or h < 1:
        raise IngestError(f"size {text!r}: width and height must be positive")
    return w, h


def ingest_kitti(
    src: str | Path,
    out: str | Path,
    sequences: list[str] | None = None,
    resize: tuple[int, int] | None = None,
    encoding: str = "png",
    camera: str = "image_2",
    frames_per_shard: int = DEFAULT_FRAMES_PER_SHARD,
    overwrite: bool = False,
    progress: bool = True,
) -> IngestReport:
    """Ingest sequences of a KITTI odometry folder into the store at ``out``.

    Every requested sequence is validated (frame, time and pose counts) before anything is
    written; a failure part-way leaves the store as it was before the call.
    """
    available = list_sequences(src)
    names = sequences or available
    missing = [n for n in names if n not in available]
    if missing:
        raise IngestError(f"{src}: no sequence(s) {missing}; found {available}")
    seqs = [open_sequence(src, n, camera) for n in names]
    report = IngestReport(store=str(out))
    t0 = time.perf_counter()
    total = sum(len(s) for s in seqs)
    with (
        StoreWriter(out, frames_per_shard=frames_per_shard, replace=overwrite) as writer,
        tqdm(
            total=total, unit="frame", desc="ingest kitti", disable=None if progress else True
        ) as bar,
    ):
        for seq in seqs:
            report.bytes_read += _ingest_sequence(writer, seq, resize, encoding, bar)
            report.frames[seq.name] = len(seq)
            report.with_poses[seq.name] = seq.poses is not None
    report.seconds = time.perf_counter() - t0
    return report


def _ingest_sequence(writer, seq: KittiSequence, resize, encoding: str, bar) -> int:
    first = read_frame(seq.image_paths[0])[1]
    height, width = first.shape[:2]
    out_w, out_h = resize or (width, height)
    fx, fy, cx, cy = seq.intrinsics()
    sx, sy = out_w / width, out_h / height
    writer.begin_sequence(
        seq.name,
        SequenceMeta(
            source=str(seq.image_paths[0].parents[2].parent),
            camera=seq.camera,
            width=out_w,
            height=out_h,
            fx=fx * sx,
            fy=fy * sy,
            cx=(cx + 0.5) * sx - 0.5,  # pixel centres, not corners, scale
            cy=(cy + 0.5) * sy - 0.5,
            extra={"format": "kitti-odometry", "source_size": [width, height]},
        ),
    )
    passthrough = encoding == "png" and resize is None
    nbytes = 0
    for i, path in enumerate(seq.image_paths):
        data, rgb = read_frame(path, rgb=not passthrough)
        nbytes += len(data)
        if rgb.shape[:2] != (height, width):
            raise IngestError(
                f"{path}: image is {rgb.shape[1]}x{rgb.shape[0]}, the sequence's first frame is "
                f"{width}x{height}; a sequence must have one resolution"
            )
        if passthrough:
            blob = data
        else:
            if resize is not None:
                rgb = cv2.resize(rgb, (out_w, out_h), interpolation=cv2.INTER_AREA)
            blob = encode_image(rgb, encoding)
        writer.add_frame(
            frame=i,
            timestamp_ns=int(round(seq.times_s[i] * 1e9)),
            image=blob,
            encoding=encoding,
            width=out_w,
            height=out_h,
            pose=None if seq.poses is None else seq.poses[i],
        )
        bar.update(1)
    writer.end_sequence()
    return nbytes
