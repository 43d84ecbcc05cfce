"""``ingest kitti``: a KITTI odometry folder -> clip store, through the parallel ingest engine.

PNG frames kept at their size are stored byte for byte (after a decode that proves they are
readable); ``--resize`` or another ``--encoding`` decodes, resizes (area filter) and re-encodes.
Grayscale frames (``--camera image_0``) are stored as RGB, the channel repeated (the store and
the network take RGB); ``source_channels`` in the sequence's meta says they were gray.

The camera's intrinsics (the chosen camera's row of calib.txt, scaled with ``--resize``) go to
the manifest: training, evaluation and inference resample every frame from them into the
model's camera. A sequence without calib.txt is refused unless ``--fov DEG`` gives the
camera's horizontal field of view (square pixels, centred principal point); ``--fov`` is
refused for a sequence that has calib.txt, whose calibration is the camera's own.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from core.errors import StoreError
from core.out_path import check_out
from core.store.codec import encode_image
from core.store.writer import DEFAULT_FRAMES_PER_SHARD, check_sequence_name, empty_rows
from ingest.engine import IngestReport, SequencePlan, run_ingest
from ingest.errors import IngestError
from ingest.kitti import (
    KittiSequence,
    decode_frame,
    is_grayscale_png,
    list_sequences,
    open_sequence,
    read_frame,
)
from ingest.source_camera import check_fov, kitti_camera, sequence_meta

__all__ = ["IngestReport", "KittiChunk", "KittiSource", "ingest_kitti", "parse_size"]


def parse_size(text: str) -> tuple[int, int]:
    """'640x192' -> (640, 192)."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise IngestError(f"size {text!r}: expected WIDTHxHEIGHT, e.g. 640x192") from None
    if w < 1 or h < 1:
        raise IngestError(f"size {text!r}: width and height must be positive")
    return w, h


_OPENED: dict[tuple[str, str, str], KittiSequence] = {}


@dataclass
class KittiSource:
    """Sequences of a KITTI odometry folder; picklable, so workers can read chunks of it."""

    root: Path
    names: list[str] | None = None
    camera: str = "image_2"
    resize: tuple[int, int] | None = None
    encoding: str = "png"
    fov_deg: float | None = None
    """Horizontal field of view (degrees) for sequences without calib.txt; see the module."""

    def __post_init__(self):
        self.root = Path(self.root).resolve()
        check_fov(self.fov_deg)

    def _open(self, name: str) -> KittiSequence:
        return open_sequence(self.root, name, self.camera, require_calib=self.fov_deg is None)

    def _sequence(self, name: str) -> KittiSequence:
        # Workers get a fresh unpickled source with every chunk; the process-wide cache keeps
        # them from re-listing the folder and re-parsing the pose file for each one.
        key = (str(self.root), name, self.camera)
        if key not in _OPENED:
            _OPENED[key] = self._open(name)
        return _OPENED[key]

    def plan(self) -> list[SequencePlan]:
        available = list_sequences(self.root)
        names = self.names or available
        missing = [n for n in names if n not in available]
        if missing:
            raise IngestError(f"{self.root}: no sequence(s) {missing}; found {available}")
        for n in names:  # a folder name becomes the store's shards/NAME/ and .ingest/NAME.json
            _check_folder_name(self.root, n)
        plans = []
        for n in names:  # opened afresh each run (the folder may have changed since the last)
            _OPENED[(str(self.root), n, self.camera)] = seq = self._open(n)
            plans.append(self._plan(seq))
        return plans

    def _plan(self, seq: KittiSequence) -> SequencePlan:
        data, first = read_frame(seq.image_paths[0], rgb=False)
        height, width = first.shape[:2]
        # The camera: calib.txt's, or the --fov one (open_sequence refused a sequence with neither).
        cam = kitti_camera(seq, (width, height), self.fov_deg)
        # meta.json (e.g. the synthetic world's draw) rides along; it cannot override these.
        extra = {
            **seq.meta,
            "format": "kitti-odometry",
            "source_size": [width, height],
            "source_channels": 1 if is_grayscale_png(data) else 3,
            "intrinsics_from": "calib.txt" if self.fov_deg is None else f"--fov {self.fov_deg}",
        }  # fmt: skip
        meta = sequence_meta(str(self.root), seq.camera, cam, self.resize or (width, height), extra)
        return SequencePlan(
            name=seq.name,
            meta=meta,
            num_frames=len(seq),
            source_key=self._fingerprint(seq, (width, height)),
            frames_with_poses=0 if seq.poses is None else len(seq),
        )

    def _fingerprint(self, seq: KittiSequence, size) -> str:
        """Input files (names, sizes, mtimes) + poses + times + the options shaping the output."""
        h = hashlib.sha256()
        h.update(
            repr((str(self.root), seq.name, self.camera, self.resize, self.encoding, size)).encode()
        )
        if self.fov_deg is not None:  # only then: older fingerprints stay valid
            h.update(f"fov={self.fov_deg!r}".encode())
        for p in seq.image_paths:
            st = p.stat()
            h.update(f"{p.name}:{st.st_size}:{st.st_mtime_ns};".encode())
        h.update(seq.times_s.tobytes())
        if seq.poses is not None:
            h.update(seq.poses.tobytes())
        return h.hexdigest()

    def job(self, sequence: str, first: int, last: int, carry: bool = False):
        """Itself (a few paths: each local worker opens, and caches, the sequence); with
        ``carry``, a :class:`KittiChunk` holding the chunk's frame files, for a worker on
        another machine, which cannot see this folder."""
        if not carry:
            return self
        seq = self._sequence(sequence)
        paths = seq.image_paths[first : last + 1]
        data = []
        for path in paths:
            try:
                data.append(path.read_bytes())
            except OSError as exc:
                raise IngestError(f"{path}: cannot read image ({exc.strerror})") from None
        return KittiChunk(
            sequence,
            first,
            [str(p) for p in paths],
            data,
            seq.times_s[first : last + 1].copy(),
            None if seq.poses is None else seq.poses[first : last + 1].copy(),
            self.resize,
            self.encoding,
        )

    def read_chunk(self, sequence: str, first: int, last: int) -> dict[str, list]:
        seq = self._sequence(sequence)
        return _rows(
            (
                (i, *read_frame(path, rgb=not self._passthrough), seq.times_s[i])
                for i, path in zip(
                    range(first, last + 1), seq.image_paths[first : last + 1], strict=True
                )
            ),
            None if seq.poses is None else seq.poses[first : last + 1],
            self.resize,
            self.encoding,
        )

    @property
    def _passthrough(self) -> bool:
        return _passthrough(self.encoding, self.resize)


def _check_folder_name(root: Path, name: str) -> None:
    """A sequence folder's name is the store's sequence name: refused, before anything is
    written, when the store could not hold it."""
    try:
        check_sequence_name(name)
    except StoreError as exc:
        raise IngestError(f"{root / 'sequences' / name}: {exc}; rename the folder") from None


def _passthrough(encoding: str, resize) -> bool:
    """PNG frames kept at their size are stored byte for byte (decoded only to prove them)."""
    return encoding == "png" and resize is None


@dataclass
class KittiChunk:
    """Frames ``first..first + len(data) - 1`` of one sequence with their files' bytes, times
    (s) and poses (camera-to-world, or None): what a Ray task on another node needs to write
    the chunk's shard without seeing the source folder. ``paths`` name the files in errors."""

    sequence: str
    first: int
    paths: list[str]
    data: list[bytes]
    times_s: np.ndarray
    poses: np.ndarray | None
    resize: tuple[int, int] | None
    encoding: str

    def read_chunk(self, sequence: str, first: int, last: int) -> dict[str, list]:
        a, b = first - self.first, last - self.first + 1
        if sequence != self.sequence or a < 0 or b > len(self.data):
            raise IngestError(
                f"chunk {sequence} {first}..{last} asked of the frames {self.sequence} "
                f"{self.first}..{self.first + len(self.data) - 1} carried"
            )
        rgb = not _passthrough(self.encoding, self.resize)
        return _rows(
            (
                (self.first + k, d, decode_frame(d, self.paths[k], rgb), t)
                for k, d, t in zip(range(a, b), self.data[a:b], self.times_s[a:b], strict=True)
            ),
            None if self.poses is None else self.poses[a:b],
            self.resize,
            self.encoding,
        )


def _rows(frames, poses, resize, encoding: str) -> dict[str, list]:
    """write_shard's columns for ``frames``: (frame index, file bytes, image decoded as
    :func:`read_frame` does for the options, time s) each; ``poses`` one per frame or None."""
    rows = empty_rows()
    passthrough = _passthrough(encoding, resize)
    for k, (i, data, img, t) in enumerate(frames):
        blob = data
        if passthrough and is_grayscale_png(data):
            # The store holds RGB frames (docs/store-format.md): a grayscale camera's PNG
            # (image_0 / image_1) is stored with its channel repeated, not as it came.
            blob = encode_image(cv2.cvtColor(img, cv2.COLOR_BGR2RGB), "png")
        elif not passthrough:
            if resize is not None:
                img = cv2.resize(img, resize, interpolation=cv2.INTER_AREA)
            blob = encode_image(img, encoding)
        h, w = img.shape[:2]
        rows["frame"].append(i)
        rows["timestamp_ns"].append(int(round(t * 1e9)))
        rows["image"].append(blob)
        rows["encoding"].append(encoding)
        rows["width"].append(w)
        rows["height"].append(h)
        rows["pose"].append(None if poses is None else poses[k])
    return rows


def ingest_kitti(
    src: str | Path,
    out: str | Path,
    sequences: list[str] | None = None,
    resize: tuple[int, int] | None = None,
    encoding: str = "png",
    camera: str = "image_2",
    fov_deg: float | None = None,
    frames_per_shard: int = DEFAULT_FRAMES_PER_SHARD,
    overwrite: bool = False,
    progress: bool = True,
    workers: int | None = 1,
    ray_address: str | None = None,
) -> IngestReport:
    """Ingest sequences of a KITTI odometry folder into the store at ``out``.

    Every requested sequence is validated (frame, time and pose counts, the calibration)
    before anything is written, as are the sequence names and ``out`` (not a file, not the
    KITTI folder or inside it: the next run would find the store among its sequences).
    ``fov_deg``: see the module docstring. Interrupted runs resume; see :mod:`ingest.engine`.
    """
    for name in sequences or ():
        check_sequence_name(name)
    check_out(out, "--out", [src])
    source = KittiSource(Path(src), sequences, camera, resize, encoding, fov_deg)
    return run_ingest(
        source,
        out,
        workers=workers,
        ray_address=ray_address,
        frames_per_shard=frames_per_shard,
        overwrite=overwrite,
        progress=progress,
        desc="ingest kitti",
    )
