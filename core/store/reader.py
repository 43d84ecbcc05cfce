"""Reading a store: Arrow IPC shards, O(1) random access by (sequence, frame).

Opening checks the manifest's own checksum, its format version, and that every listed shard
exists with its recorded size (one ``stat`` each locally; one listing on object storage).
``verify=True`` (or :meth:`verify`) also re-hashes every shard; ``ingest verify`` does that.
Shards are opened lazily and kept in a small LRU, so resident memory is bounded by a few
shards, not the store's size. Local shards are memory-mapped. Remote shards (``s3://``...) are
read a record batch at a time by range reads through a bounded on-disk cache per node
(``core.store.remote``): a version-2 shard holds one frame per batch, so a clip fetches its
frames and nothing else. Poses, timestamps and frame numbers come from each sequence's index
sidecar (version 2) without touching image bytes.
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.fs as pafs

from core.errors import ChecksumError, ClipRangeError, FormatVersionError, StoreError
from core.store.codec import decode_image
from core.store.format import (
    FORMAT_VERSION,
    INDEX_SCHEMA,
    MANIFEST_NAME,
    SCHEMA,
    row_checksums,
)
from core.store.location import Location
from core.store.location import resolve as _resolve
from core.store.manifest import Manifest, SequenceMeta, ShardInfo
from core.store.remote import RangeFile, ShardCache
from core.store.slices import parse_sequence

# Shards kept open per reader (per DataLoader worker), bounded two ways. A local shard is a
# memory map, and the pages a process reads through a map count in its resident memory until
# the map closes: maps stay open while the bytes read through them since they opened add up to
# at most DEFAULT_MAPPED_BYTES. An open shard costs little else (a footer), and a reopen does
# (the map, the footer parsed again, the pages faulted in again): a bound of 16 shards, whatever
# they held, reopened a shard for 1 frame read in 9 in random clip order.
DEFAULT_OPEN_SHARDS = 64
DEFAULT_MAPPED_BYTES = 128 << 20
# The kernel maps up to this much of the cached file around a page a read faults on.
_FAULT_AROUND = 64 << 10


@dataclass(frozen=True)
class FrameRecord:
    """One stored frame; ``image`` is a zero-copy view of the encoded bytes."""

    sequence: str
    frame: int
    timestamp_ns: int
    encoding: str
    width: int
    height: int
    pose: np.ndarray | None  # (4, 4) camera-to-world, or None
    image: pa.Buffer


class _SequenceIndex:
    """Where each row of a sequence lives: shard boundaries as arrays for searchsorted."""

    def __init__(self, shards: list[ShardInfo]):
        self.shards = shards
        self.first_frames = np.array([s.first_frame for s in shards], dtype=np.int64)
        counts = np.array([s.num_rows for s in shards], dtype=np.int64)
        self.row_starts = np.concatenate([[0], np.cumsum(counts)])
        self.num_frames = int(self.row_starts[-1])

    def locate(self, pos: int) -> tuple[ShardInfo, int]:
        k = int(np.searchsorted(self.row_starts, pos, side="right")) - 1
        return self.shards[k], pos - int(self.row_starts[k])


class _OpenShard:
    """One opened shard. Local: every batch of the memory map (zero-copy), checked when opened.
    Remote: the IPC reader (footer parsed); each batch is fetched when a row of it is read and
    checked then."""

    def __init__(
        self,
        info: ShardInfo,
        path: str,
        reader: pa.ipc.RecordBatchFileReader | None = None,
        batches: list[pa.RecordBatch] | None = None,
        verified: bool = False,
    ):
        self.info, self.path, self.reader, self.batches = info, path, reader, batches
        self.verified = verified  # every row's checksum already compared in this process
        self.rows = info.rows_per_batch or info.num_rows  # rows per batch (v1: one batch)
        self.checked: set[int] = set()  # remote batches whose row checksums were compared
        # About what reading a row maps in: its share of the file and the fault-around. A
        # version-1 shard (one batch, read whole) counts whole.
        self.frame_bytes = info.num_bytes // max(info.num_rows, 1) + _FAULT_AROUND
        self.touched = 0 if batches is None else info.num_bytes  # mapped in since it opened

    def row(self, r: int) -> tuple[pa.RecordBatch, int]:
        k, i = divmod(r, self.rows)
        if self.batches is not None:
            return self.batches[k], i
        try:
            batch = self.reader.get_batch(k)
        except (OSError, pa.ArrowInvalid) as exc:
            raise StoreError(
                f"{self.path}: unreadable record batch {k} ({exc}); run `ingest verify`"
            ) from None
        if not self.verified and k not in self.checked:
            _check_rows(self.info, self.path, batch, k * self.rows)
            self.checked.add(k)
        return batch, i


class ClipStore:
    """A complete store, opened read-only. Safe to pickle into DataLoader workers.

    ``cache`` is the on-disk cache remote shards are read through (None: the default one,
    ``$POSECONVGRU_CACHE``; local stores use none)."""

    def __init__(
        self,
        uri: str,
        manifest: Manifest,
        max_open_shards: int = DEFAULT_OPEN_SHARDS,
        cache: ShardCache | None = None,
        max_mapped_bytes: int = DEFAULT_MAPPED_BYTES,
    ):
        self.uri = uri
        self.manifest = manifest
        self.max_open_shards = max_open_shards
        self.max_mapped_bytes = max_mapped_bytes
        self._fs, self._root = _resolve(uri)
        self._local = isinstance(self._fs, pafs.LocalFileSystem)
        self.cache = None if self._local else (cache or ShardCache())
        self._index = {n: _SequenceIndex(manifest.shards_of(n)) for n in manifest.sequences}
        self._open: OrderedDict[str, _OpenShard] = OrderedDict()
        self._mapped = 0  # bytes read through the open memory maps (``_OpenShard.touched``)
        self._verified: set[str] = set()  # local shards whose rows this process has checked
        self._columns: dict[str, dict[str, np.ndarray]] = {}

    # -- opening -------------------------------------------------------------------------------

    @classmethod
    def open(cls, uri: str | Path, verify: bool = False, **kwargs) -> ClipStore:
        """Open the store at a local path or ``pyarrow.fs`` URI (``file:///…``, ``s3://…``)."""
        uri = str(uri)
        fs, root = _resolve(uri)
        manifest_path = f"{root}/{MANIFEST_NAME}"
        info = fs.get_file_info(manifest_path)
        if info.type != pafs.FileType.File:
            what = (
                "no store here"
                if fs.get_file_info(root).type == pafs.FileType.NotFound
                else (
                    "no manifest.json: the store is incomplete (an ingest was interrupted or is "
                    "still running); re-run the ingest command to finish it"
                )
            )
            raise StoreError(f"{uri}: {what}")
        with fs.open_input_stream(manifest_path) as f:
            manifest = Manifest.from_json(f.read().decode("utf-8"), where=manifest_path)
        store = cls(uri, manifest, **kwargs)
        store._check_sizes()
        if verify:
            store.verify()
        return store

    def _check_sizes(self) -> None:
        files = [(s.path, s.num_bytes) for s in self.manifest.shards]
        files += [(x.path, x.num_bytes) for x in self.manifest.indexes.values()]
        sizes = self._sizes([p for p, _ in files])
        problems = []
        for path, num_bytes in files:
            size = sizes.get(path)
            if size is None:
                problems.append(f"{path}: missing")
            elif size != num_bytes:
                problems.append(f"{path}: {size} bytes, manifest says {num_bytes}")
        if problems:
            raise ChecksumError(
                f"{self.uri}: {len(problems)} shard(s) do not match the manifest: "
                + "; ".join(problems[:5])
                + ("; …" if len(problems) > 5 else "")
                + ". Re-run the ingest that wrote the store."
            )

    def _sizes(self, paths: list[str]) -> dict[str, int]:
        """Size of each present file of ``paths`` (relative to the root)."""
        if not paths:
            return {}
        if self._local:
            infos = self._fs.get_file_info([f"{self._root}/{p}" for p in paths])
            return {
                p: i.size for p, i in zip(paths, infos, strict=True) if i.type == pafs.FileType.File
            }
        # Object storage: one listing per top folder (a request per 1000 objects), not a HEAD
        # request per shard.
        loc, found = Location(self.uri), {}
        for top in sorted({p.split("/", 1)[0] for p in paths}):
            found.update(loc.list(top))
        return {p: found[p] for p in paths if p in found}

    def verify(self) -> int:
        """Re-hash every shard against the manifest; returns the bytes checked."""
        problems, total = [], 0
        for s in [*self.manifest.shards, *self.manifest.indexes.values()]:
            digest = hashlib.sha256()
            with self._fs.open_input_stream(f"{self._root}/{s.path}") as f:
                while chunk := f.read(1 << 22):
                    digest.update(chunk)
                    total += len(chunk)
            if digest.hexdigest() != s.sha256:
                problems.append(s.path)
        if problems:
            raise ChecksumError(
                f"{self.uri}: sha256 mismatch in {len(problems)} shard(s): "
                + ", ".join(problems[:5])
                + ". The files were modified or damaged; re-run the ingest that wrote them."
            )
        return total

    def __getstate__(self) -> dict:
        # Memory maps and remote files are per process: a worker reopens what it reads.
        return {
            "uri": self.uri,
            "manifest": self.manifest,
            "max_open": self.max_open_shards,
            "max_mapped": self.max_mapped_bytes,
            "cache": self.cache,
        }

    def __setstate__(self, state: dict) -> None:
        self.__init__(
            state["uri"],
            state["manifest"],
            state["max_open"],
            state.get("cache"),
            state.get("max_mapped", DEFAULT_MAPPED_BYTES),
        )

    # -- metadata ------------------------------------------------------------------------------

    @property
    def sequences(self) -> list[str]:
        return sorted(self.manifest.sequences)

    def meta(self, sequence: str) -> SequenceMeta:
        """The sequence's manifest entry (a slice's: its parent's)."""
        return self.manifest.sequences[self._span(sequence)[0]]

    def num_frames(self, sequence: str) -> int:
        _, start, stop = self._span(sequence)
        return stop - start

    def frame_ids(self, sequence: str) -> np.ndarray:
        """(N,) int64 source frame index of each stored row."""
        return self._small_column(sequence, "frame")

    def timestamps_ns(self, sequence: str) -> np.ndarray:
        """(N,) int64 timestamps in nanoseconds."""
        return self._small_column(sequence, "timestamp_ns")

    def poses(self, sequence: str) -> np.ndarray:
        """(N, 4, 4) float64 camera-to-world poses; NaN-filled where unknown."""
        return self._small_column(sequence, "pose")

    def has_poses(self, sequence: str) -> bool:
        return bool(np.all(np.isfinite(self.poses(sequence))))

    # -- frames --------------------------------------------------------------------------------

    def record(self, sequence: str, pos: int) -> FrameRecord:
        """The row at position ``pos`` (0 … N-1) of a sequence."""
        batch, row = self._row(sequence, pos)
        pose = batch.column(7)[row]
        return FrameRecord(
            sequence=sequence,
            frame=batch.column(1)[row].as_py(),
            timestamp_ns=batch.column(2)[row].as_py(),
            encoding=batch.column(4)[row].as_py(),
            width=batch.column(5)[row].as_py(),
            height=batch.column(6)[row].as_py(),
            pose=_to_matrix(pose.values.to_numpy()) if pose.is_valid else None,
            image=batch.column(3)[row].as_buffer(),
        )

    def image(self, sequence: str, pos: int) -> np.ndarray:
        """Decoded (H, W, 3) uint8 RGB image at position ``pos``."""
        batch, row = self._row(sequence, pos)
        encoding = batch.column(4)[row].as_py()
        img = decode_image(
            batch.column(3)[row].as_buffer(),
            encoding,
            batch.column(5)[row].as_py(),
            batch.column(6)[row].as_py(),
            where=f"{self.uri} sequence {sequence} position {pos}",
        )
        # raw images view the memory map; copy so evicting the shard cannot pull them away
        return img.copy() if encoding == "raw" else img

    def images(self, sequence: str, positions) -> np.ndarray:
        """The decoded images at ``positions``, in that order, as one (T, H, W, 3) uint8 RGB
        array: each decoded straight into its slot (what ``np.stack`` of :meth:`image` gives,
        one copy of the clip fewer). Every frame must have the first one's size."""
        out = None
        for k, pos in enumerate(positions):
            pos = int(pos)
            batch, row = self._row(sequence, pos)
            width, height = batch.column(5)[row].as_py(), batch.column(6)[row].as_py()
            if out is None:
                out = np.empty((len(positions), height, width, 3), np.uint8)
            decode_image(
                batch.column(3)[row].as_buffer(),
                batch.column(4)[row].as_py(),
                width,
                height,
                where=f"{self.uri} sequence {sequence} position {pos}",
                out=out[k],
            )
        if out is None:
            raise ClipRangeError(f"{self.uri}: sequence {sequence}: no positions asked for")
        return out

    def position_of(self, sequence: str, frame: int) -> int:
        """Position of source frame ``frame``: O(1) for dense shards (the usual case)."""
        name, start, stop = self._span(sequence)
        if start or stop != self._index[name].num_frames:
            pos = self.position_of(name, frame) - start
            if not 0 <= pos < stop - start:
                raise ClipRangeError(f"{self.uri}: sequence {sequence} has no frame {frame}")
            return pos
        idx = self._index[sequence]
        k = int(np.searchsorted(idx.first_frames, frame, side="right")) - 1
        if k >= 0 and frame <= idx.shards[k].last_frame:
            shard = idx.shards[k]
            if shard.dense:
                return int(idx.row_starts[k]) + frame - shard.first_frame
            ids = self.frame_ids(sequence)[idx.row_starts[k] : idx.row_starts[k + 1]]
            j = int(np.searchsorted(ids, frame))
            if j < len(ids) and ids[j] == frame:
                return int(idx.row_starts[k]) + j
        raise ClipRangeError(f"{self.uri}: sequence {sequence} has no frame {frame}")

    def get(self, sequence: str, frame: int) -> FrameRecord:
        """The record of source frame ``frame`` of a sequence."""
        return self.record(sequence, self.position_of(sequence, frame))

    # -- internals -----------------------------------------------------------------------------

    def _span(self, sequence: str) -> tuple[str, int, int]:
        """(stored sequence, first position, end position) of a sequence name or a slice
        ``NAME[START:STOP]`` (``core.store.slices``)."""
        if sequence in self._index:
            return sequence, 0, self._index[sequence].num_frames
        ref = parse_sequence(sequence)
        if ref.name not in self._index:
            raise ClipRangeError(
                f"{self.uri}: no sequence {ref.name!r}; the store holds {self.sequences}"
            )
        n = self._index[ref.name].num_frames
        stop = n if ref.stop is None else ref.stop
        if stop > n or ref.start >= n:
            raise ClipRangeError(
                f"{self.uri}: slice {sequence} asks for positions {ref.start}..{stop - 1}, but "
                f"sequence {ref.name} has {n} frames (0..{n - 1})"
            )
        return ref.name, ref.start, stop

    def _row(self, sequence: str, pos: int) -> tuple[pa.RecordBatch, int]:
        name, start, stop = self._span(sequence)
        idx = self._index[name]
        if not 0 <= pos < stop - start:
            raise ClipRangeError(
                f"{self.uri}: sequence {sequence} has {stop - start} frames; "
                f"position {pos} is past its end"
            )
        shard, row = idx.locate(pos + start)
        opened = self._shard(shard)
        got = opened.row(row)
        if self._local and opened.batches is None:
            opened.touched += opened.frame_bytes  # a repeated row counts again: an upper bound
            self._mapped += opened.frame_bytes
            if self._mapped > self.max_mapped_bytes:
                self._trim()
        return got

    def _shard(self, shard: ShardInfo) -> _OpenShard:
        opened = self._open.get(shard.path)
        if opened is not None:
            self._open.move_to_end(shard.path)
            return opened
        opened = self._open_shard(shard)
        self._open[shard.path] = opened
        if self._local:
            self._mapped += opened.touched
        self._trim()
        return opened

    def _trim(self) -> None:
        """Drop the least recently used shards (a memory map goes with its last reference)
        while too many are open or, locally, their maps hold too many bytes read; never the
        most recent one, which is being read."""
        while len(self._open) > 1 and (
            len(self._open) > self.max_open_shards or self._mapped > self.max_mapped_bytes
        ):
            _, dropped = self._open.popitem(last=False)
            if self._local:
                self._mapped -= dropped.touched

    def _open_shard(self, shard: ShardInfo) -> _OpenShard:
        path = f"{self._root}/{shard.path}"
        try:
            if self._local:
                source = pa.memory_map(path, "r")
            else:
                source = RangeFile(self._fs, path, shard.num_bytes, shard.sha256, self.cache)
            reader = pa.ipc.open_file(source)
            version = (reader.schema.metadata or {}).get(b"format_version", b"0")
            if int(version) > FORMAT_VERSION:
                raise FormatVersionError(f"{path}: shard of format version {version.decode()}")
            if not reader.schema.equals(SCHEMA):
                raise StoreError(
                    f"{path}: shard of schema {reader.schema.names}; expected {SCHEMA.names}"
                )
            batches = reader.num_record_batches
            if shard.rows_per_batch is not None:
                expected = -(-shard.num_rows // shard.rows_per_batch)
                if batches != expected:
                    raise StoreError(
                        f"{path}: shard holds {batches} record batches; the manifest says "
                        f"{shard.num_rows} rows of {shard.rows_per_batch} a batch"
                    )
                if not self._local:
                    return _OpenShard(shard, path, reader=reader)
                if shard.path in self._verified:
                    # Reopened after the LRU dropped it: its rows were checked when this
                    # process first opened it, so only the footer is read (as bare pyarrow
                    # does); a batch is parsed when one of its rows is read.
                    return _OpenShard(shard, path, reader=reader, verified=True)
                # First open in this process: every row checked, through a map that is closed
                # afterwards (reading every batch header maps the pages around each, ~4 MiB of
                # a 64-frame shard); reads go through a fresh map, footer only.
                table = reader.read_all()  # batches view the memory map: nothing is copied
                if table.num_rows != shard.num_rows:
                    raise StoreError(
                        f"{path}: shard holds {table.num_rows} rows; manifest says {shard.num_rows}"
                    )
                _check_rows(
                    shard, path, table.drop_columns(["image"]).combine_chunks().to_batches()[0], 0
                )
                del table, reader, source
                self._verified.add(shard.path)
                reader = pa.ipc.open_file(pa.memory_map(path, "r"))
                return _OpenShard(shard, path, reader=reader, verified=True)
            else:  # version 1: one batch for the whole shard (read whole: it is all one range)
                table = reader.read_all()
                parts = (
                    [table.combine_chunks().to_batches()[0]] if batches > 1 else table.to_batches()
                )
        except (OSError, pa.ArrowInvalid) as exc:
            raise StoreError(f"{path}: unreadable shard ({exc}); run `ingest verify`") from None
        if table.num_rows != shard.num_rows:
            raise StoreError(
                f"{path}: shard holds {table.num_rows} rows; manifest says {shard.num_rows}"
            )
        # every row's metadata checked once, when the shard opens (~0.1 ms for 64 rows)
        small = table.drop_columns(["image"]).combine_chunks().to_batches()[0]
        _check_rows(shard, path, small, 0)
        self._verified.add(shard.path)
        return _OpenShard(shard, path, batches=parts)

    def _small_column(self, sequence: str, name: str) -> np.ndarray:
        base, start, stop = self._span(sequence)
        if base != sequence:
            return self._small_column(base, name)[start:stop]
        cached = self._columns.get(sequence)
        if cached is None:
            cached = self._columns[sequence] = self._read_small_columns(sequence)
        return cached[name]

    def _read_small_columns(self, sequence: str) -> dict[str, np.ndarray]:
        """frame, timestamp_ns and pose of every row: from the index sidecar (version 2), else
        (a version-1 sequence) from the shards themselves."""
        info = self.manifest.indexes.get(sequence)
        if info is None:
            shards = [self._shard(s) for s in self._index[sequence].shards]
            batches = [sh.row(r)[0] for sh in shards for r in range(0, sh.info.num_rows, sh.rows)]
            table = pa.Table.from_batches(batches, SCHEMA)
        else:
            table = self._read_index(sequence, info)
        return {
            "frame": table.column("frame").to_numpy(),
            "timestamp_ns": table.column("timestamp_ns").to_numpy(),
            "pose": _poses_to_array(table.column("pose").combine_chunks()),
        }

    def _read_index(self, sequence: str, info) -> pa.Table:
        path = f"{self._root}/{info.path}"
        try:
            with self._fs.open_input_stream(path) as f:
                data = f.read()
        except OSError as exc:
            raise StoreError(f"{path}: unreadable index ({exc}); run `ingest verify`") from None
        if hashlib.sha256(data).hexdigest() != info.sha256:
            raise ChecksumError(
                f"{path}: the index of sequence {sequence} does not match its sha256 in the "
                "manifest: it changed after ingest. Run `ingest verify` and ingest the sequence "
                "again"
            )
        table = pa.ipc.open_file(pa.py_buffer(data)).read_all()
        if table.num_rows != info.num_rows or not table.schema.equals(INDEX_SCHEMA):
            raise StoreError(
                f"{path}: index holds {table.num_rows} rows of {table.schema.names}; the "
                f"manifest says {info.num_rows} rows of {INDEX_SCHEMA.names}"
            )
        return table


def _check_rows(shard: ShardInfo, path: str, rows: pa.RecordBatch, first: int) -> None:
    """Compare rows ``first``... of ``shard`` (those of ``rows``: a batch, the image column
    optional) with their ingest checksums."""
    if shard.rows_crc32 is None:  # stores written before these checksums have none
        return
    got = row_checksums(rows)
    want = shard.rows_crc32[first : first + len(got)]
    bad = [first + i for i, (a, b) in enumerate(zip(got, want, strict=True)) if a != b]
    if bad:
        raise ChecksumError(
            f"{path}: frame {shard.first_frame + bad[0] if shard.dense else '?'} (row "
            f"{bad[0]}{f' and {len(bad) - 1} more' if len(bad) > 1 else ''}): its pose, "
            "timestamp or frame number differ from what was written at ingest: the "
            "shard's bytes changed on disk. Run `ingest verify` on the store and "
            "ingest the sequence again"
        )


def _to_matrix(values: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :] = values.reshape(3, 4)
    return T


def _poses_to_array(column: pa.FixedSizeListArray) -> np.ndarray:
    # A fixed-size list keeps 12 child slots for every row, null rows included, so the child
    # values reshape straight to (n, 12); null rows are then masked to NaN.
    n = len(column)
    flat = column.values.slice(column.offset * 12, n * 12).to_numpy(zero_copy_only=False)
    out = np.full((n, 4, 4), np.nan)
    out[:, :3, :] = flat.reshape(n, 3, 4)
    out[:, 3, :] = [0.0, 0.0, 0.0, 1.0]
    if column.null_count:
        out[~column.is_valid().to_numpy(zero_copy_only=False)] = np.nan
    return out
