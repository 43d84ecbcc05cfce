"""Writing a store: shards first, then each sequence's index, the manifest last.

A process killed at any moment leaves either the previous complete store or files that no
manifest lists, which readers never see. Locally each file goes to a temporary name, is fsynced
and renamed; on object storage (a ``pyarrow.fs`` URI) each is uploaded to its final name, where
it appears only once whole (``core.store.location``). ``write_shard`` is a pure function so
that parallel ingest workers (processes or Ray tasks on other nodes) write, or upload, shards
independently and one process commits the manifest.
"""

from __future__ import annotations

import hashlib
import io
import os
import shutil
import tempfile
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pyarrow as pa

from core.errors import StoreError
from core.store.format import (
    ENCODINGS,
    FORMAT_VERSION,
    INDEX_DIR,
    INDEX_SCHEMA,
    INDEX_TEMPLATE,
    MANIFEST_NAME,
    ROWS_PER_BATCH,
    SCHEMA,
    SEQUENCE_NAME,
    SHARD_DIR,
    SHARD_TEMPLATE,
    TMP_SUFFIX,
    row_checksums,
)
from core.store.location import Location
from core.store.manifest import IndexInfo, Manifest, SequenceMeta, ShardInfo, write_manifest

# 64 frames (6 MB at 640x192 PNG, 50 MB at KITTI's 1241x376): a shard is also the ingest's unit
# of work, and with 256 the last few shards of a run left a worker idle (2 workers: 1.4x one;
# with 64: 1.5-1.9x), while the store reader does not slow down with more shards.
DEFAULT_FRAMES_PER_SHARD = 64


def check_sequence_name(name: str, what: str = "sequence name") -> str:
    """``name`` itself when it may name a sequence, else a :class:`StoreError` naming it.

    The one rule for every name a user gives that becomes part of a path: a sequence's
    ``shards/NAME/`` and ``index/NAME/`` folders and ``.ingest/NAME.json`` resume state, a
    trajectory ``NAME.txt``, a nightly run's or store's folder. 1-128 portable characters
    starting with a letter or digit, so no ``..``, no separator, no absolute path. Commands
    call it on their names before they write anything; ``what`` says which name it is in the
    message (``"config field data.val_sequences: sequence name"``, ``"nightly.toml:
    runs[0].name"``)."""
    # fullmatch: SEQUENCE_NAME's "$" also matches before a final newline ("a\n")
    if not isinstance(name, str) or not SEQUENCE_NAME.fullmatch(name):
        raise StoreError(
            f"{what} {name!r} is not allowed: use 1-128 characters from A-Z a-z 0-9 . _ - "
            "starting with a letter or digit"
        )
    return name


def write_shard(
    root: str | Path,
    sequence: str,
    rows: dict[str, list],
    span: tuple[int, int] | None = None,
    finish: bool = True,
) -> ShardInfo:
    """Write one shard of ``sequence`` and return its manifest entry; see
    :func:`write_indexed_shard`."""
    return write_indexed_shard(root, sequence, rows, span, finish)[0]


def write_indexed_shard(
    root: str | Path,
    sequence: str,
    rows: dict[str, list],
    span: tuple[int, int] | None = None,
    finish: bool = True,
) -> tuple[ShardInfo, pa.Table]:
    """Write one shard of ``sequence``; return its manifest entry and its index rows (frame,
    timestamp_ns, pose: what :func:`write_index` gathers into the sequence's sidecar).

    The file is named for ``span`` (first, last) when given (a planned chunk, so a resumed
    ingest finds it whatever frames it turned out to hold), else for its first and last frame.
    With ``finish=False`` the shard stays at its temporary name until :func:`finish_shard`.

    ``rows`` maps each column of :data:`SCHEMA` except ``sequence`` to a list with one value per
    frame: ``frame`` (strictly increasing ints), ``timestamp_ns``, ``image`` (bytes),
    ``encoding``, ``width``, ``height`` and ``pose`` (12 floats or None).
    """
    check_sequence_name(sequence)
    frames = [int(f) for f in rows["frame"]]
    n = len(frames)
    if n == 0:
        raise StoreError(f"sequence {sequence}: a shard needs at least one frame")
    if any(b <= a for a, b in zip(frames, frames[1:], strict=False)):
        raise StoreError(f"sequence {sequence}: shard frames must be strictly increasing")
    for key in ("timestamp_ns", "image", "encoding", "width", "height", "pose"):
        if len(rows[key]) != n:
            raise StoreError(
                f"sequence {sequence}: column {key} has {len(rows[key])} values for {n}"
            )
    bad = sorted(set(rows["encoding"]) - set(ENCODINGS))
    if bad:
        raise StoreError(f"sequence {sequence}: unknown encodings {bad}; expected {ENCODINGS}")
    poses = [_pose_row(p, sequence, f) for p, f in zip(rows["pose"], frames, strict=True)]
    batch = pa.record_batch(
        [
            pa.array([sequence] * n, pa.string()),
            pa.array(frames, pa.int64()),
            pa.array(rows["timestamp_ns"], pa.int64()),
            _binary_array(rows["image"]),
            pa.array(rows["encoding"], pa.string()),
            pa.array(rows["width"], pa.int32()),
            pa.array(rows["height"], pa.int32()),
            pa.array(poses, SCHEMA.field("pose").type),
        ],
        schema=SCHEMA,
    )
    first, last = span if span is not None else (frames[0], frames[-1])
    rel = SHARD_TEMPLATE.format(sequence=sequence, first=first, last=last)
    loc = Location.of(root)
    if loc.local:
        final = loc.local_path(rel)
        final.parent.mkdir(parents=True, exist_ok=True)
        tmp = final.with_name(final.name + TMP_SUFFIX)
    else:  # staged on local disk, then uploaded by this process (no shared filesystem)
        fd, staged = tempfile.mkstemp(prefix="shard-", suffix=".arrow")
        os.close(fd)
        tmp = Path(staged)
    try:
        # The IPC stream goes straight to the file through a hashing wrapper: one pass, no
        # copy. One record batch a frame: a remote reader fetches a frame with one range read.
        with open(tmp, "wb") as f:
            hashing = _HashingWriter(f)
            with pa.ipc.new_file(pa.PythonFile(hashing, mode="w"), SCHEMA) as w:
                w.write_table(pa.Table.from_batches([batch]), max_chunksize=ROWS_PER_BATCH)
        if not loc.local:
            loc.put_file(tmp, rel)
    finally:
        if not loc.local:
            tmp.unlink(missing_ok=True)
    info = ShardInfo(
        path=rel,
        sequence=sequence,
        first_frame=frames[0],
        last_frame=frames[-1],
        num_rows=n,
        num_bytes=hashing.size,
        sha256=hashing.digest.hexdigest(),
        rows_crc32=row_checksums(batch),
        rows_per_batch=ROWS_PER_BATCH,
    )
    if finish:
        finish_shard(root, info)
    return info, _index_rows(pa.Table.from_batches([batch]))


def _index_rows(table: pa.Table) -> pa.Table:
    """The index columns of shard rows (a view: nothing is copied)."""
    return table.select(["frame", "timestamp_ns", "pose"]).cast(INDEX_SCHEMA)


def write_index(root, sequence: str, parts: list[pa.Table]) -> IndexInfo:
    """Write a sequence's index sidecar from its shards' index rows, in row order.
    Named for its sha256, so the index of a sequence being replaced stays until the manifest
    that lists the new one is committed."""
    table = pa.concat_tables(parts).combine_chunks() if parts else INDEX_SCHEMA.empty_table()
    sink = pa.BufferOutputStream()
    with pa.ipc.new_file(sink, INDEX_SCHEMA) as w:
        w.write_table(table)
    data = sink.getvalue().to_pybytes()
    digest = hashlib.sha256(data).hexdigest()
    rel = INDEX_TEMPLATE.format(sequence=sequence, digest=digest[:16])
    Location.of(root).put_bytes(rel, data)
    return IndexInfo(path=rel, num_rows=table.num_rows, num_bytes=len(data), sha256=digest)


def remove_unlisted_indexes(root, manifest: Manifest, sequences) -> None:
    """Delete index files of ``sequences`` that ``manifest`` does not list (replaced ones)."""
    loc = Location.of(root)
    listed = {x.path for x in manifest.indexes.values()}
    for name in sequences:
        for rel in loc.list(f"{INDEX_DIR}/{name}"):
            if rel not in listed:
                loc.delete(rel)


def finish_shard(root: str | Path, info: ShardInfo) -> None:
    """Make a shard written with ``finish=False`` durable (fsync) and visible (rename).

    Split from :func:`write_shard` so the ingest engine can wait for the disk on a thread of
    its own while workers decode the next chunk. On object storage there is nothing to do:
    the worker's upload made the shard whole and visible.
    """
    loc = Location.of(root)
    if not loc.local:
        return
    final = loc.local_path(info.path)
    tmp = final.with_name(final.name + TMP_SUFFIX)
    fd = os.open(tmp, os.O_RDONLY)
    try:
        os.fsync(fd)  # fsync flushes the file's pages whichever descriptor wrote them
    finally:
        os.close(fd)
    os.replace(tmp, final)


class _HashingWriter(io.RawIOBase):
    def __init__(self, f):
        self.f, self.digest, self.size = f, hashlib.sha256(), 0

    def writable(self) -> bool:
        return True

    def write(self, b) -> int:
        self.digest.update(b)
        self.size += len(b)
        return self.f.write(b)


def _binary_array(blobs: list[bytes]) -> pa.Array:
    # pa.array() on a list of large bytes objects is ~4x slower than one join + offsets.
    offsets = np.zeros(len(blobs) + 1, dtype=np.int64)
    np.cumsum([len(b) for b in blobs], out=offsets[1:])
    if offsets[-1] >= 2**31:
        raise StoreError("a shard's images exceed 2 GiB; use fewer --frames-per-shard")
    data = pa.py_buffer(b"".join(blobs))
    return pa.BinaryArray.from_buffers(
        pa.binary(), len(blobs), [None, pa.py_buffer(offsets.astype(np.int32)), data]
    )


def _pose_row(pose, sequence: str, frame: int) -> list[float] | None:
    if pose is None:
        return None
    arr = np.asarray(pose, dtype=np.float64)
    if arr.shape == (4, 4):
        arr = arr[:3]
    arr = arr.reshape(-1)
    if arr.size != 12 or not np.all(np.isfinite(arr)):
        raise StoreError(
            f"sequence {sequence} frame {frame}: a pose must be 12 finite numbers (3x4 [R|t])"
        )
    return arr.tolist()


def shard_info_from_file(root, rel: str, sequence: str) -> tuple[ShardInfo, pa.Table]:
    """Rebuild the manifest entry and index rows of a shard already written (a resumed ingest
    reuses it). A version-2 shard (one batch a frame) is recognised by its batches."""
    data = Location.of(root).read_bytes(rel)
    if data is None:
        raise FileNotFoundError(rel)
    reader = pa.ipc.open_file(pa.py_buffer(data))
    table = reader.read_all()
    frames = table.column("frame").to_numpy()
    per_batch = ROWS_PER_BATCH if reader.num_record_batches == table.num_rows else None
    info = ShardInfo(
        path=rel,
        sequence=sequence,
        first_frame=int(frames[0]),
        last_frame=int(frames[-1]),
        num_rows=table.num_rows,
        num_bytes=len(data),
        sha256=hashlib.sha256(data).hexdigest(),
        rows_crc32=row_checksums(table.combine_chunks().to_batches()[0]),
        rows_per_batch=per_batch,
    )
    return info, _index_rows(table)


def commit_sequences(
    root,
    sequences: dict[str, SequenceMeta],
    shards: list[ShardInfo],
    indexes: dict[str, IndexInfo] | None = None,
) -> Manifest:
    """Add (or replace) whole sequences, with their index files, in the manifest, atomically;
    then delete the index files the replaced sequences no longer use."""
    loc = Location.of(root)
    manifest = load_existing(loc)
    manifest.shards = [s for s in manifest.shards if s.sequence not in sequences] + shards
    manifest.sequences.update(sequences)
    for name in sequences:
        manifest.indexes.pop(name, None)
    manifest.indexes.update(indexes or {})
    write_manifest(loc, manifest)
    remove_unlisted_indexes(loc, manifest, sequences)
    return manifest


def load_existing(root) -> Manifest:
    """The manifest of a store being extended (a version-1 store becomes version 2: its
    sequences keep one batch a shard and no index, which readers still read), or an empty one
    for a new store."""
    loc = Location.of(root)
    text = loc.read_bytes(MANIFEST_NAME)
    if text is None:
        return Manifest()
    manifest = Manifest.from_json(text.decode("utf-8"), where=loc.path(MANIFEST_NAME))
    manifest.format_version = FORMAT_VERSION
    return manifest


class StoreWriter:
    """Append sequences to a store (a local folder or a URI), frame by frame, cutting shards of
    ``frames_per_shard``; each sequence's index is written when it ends.

    Use as a context manager: the manifest is committed on a clean exit only. Adding a sequence
    that the store already holds raises unless ``replace=True``.
    """

    def __init__(
        self,
        root: str | Path,
        frames_per_shard: int = DEFAULT_FRAMES_PER_SHARD,
        replace: bool = False,
    ):
        if frames_per_shard < 1:
            raise StoreError(f"frames_per_shard must be >= 1, got {frames_per_shard}")
        self.root = Location(root)
        self.root.ensure_root()
        self.frames_per_shard = frames_per_shard
        self.replace = replace
        self.manifest = load_existing(self.root)
        self._sequence: str | None = None
        self._rows: dict[str, list] = empty_rows()
        self._new_shards: list[ShardInfo] = []
        self._index_parts: list[pa.Table] = []
        self._new_indexes: dict[str, IndexInfo] = {}
        # Shards are encoded, hashed, written and fsynced on one background thread (all of it
        # releases the GIL) while the caller decodes the next frames; at most two shards wait.
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="shard-writer")
        self._pending: deque[Future] = deque()

    def __enter__(self) -> StoreWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.commit()
        else:
            self.abort()

    def abort(self) -> None:
        """Forget everything since the last commit: unlisted files are deleted, the manifest
        (the last complete state of the store) is left as it was."""
        while self._pending:
            try:
                self._new_shards.append(self._pending.popleft().result()[0])
            except Exception:  # noqa: BLE001 - aborting anyway; the original error propagates
                pass
        for shard in self._new_shards:
            self.root.delete(shard.path)
        for index in self._new_indexes.values():
            self.root.delete(index.path)
        self._new_shards, self._new_indexes, self._index_parts = [], {}, []
        self._rows = empty_rows()
        self._sequence = None

    def begin_sequence(self, name: str, meta: SequenceMeta) -> None:
        check_sequence_name(name)
        if self._sequence is not None:
            self.end_sequence()
        if name in self.manifest.sequences:
            if not self.replace:
                raise StoreError(
                    f"{self.root}: the store already holds sequence {name}; "
                    "choose another name or replace it (--overwrite)"
                )
            # Drop the old sequence from the manifest first (atomically), so an interruption
            # from here on leaves a complete store without it, never a mix of old and new.
            del self.manifest.sequences[name]
            self.manifest.shards = [s for s in self.manifest.shards if s.sequence != name]
            self.manifest.indexes.pop(name, None)
            write_manifest(self.root, self.manifest)
        # Whatever lies in the sequence's folders now is listed by no manifest: leftovers of an
        # interrupted run, or the replaced sequence's files.
        if self.root.local:
            shutil.rmtree(self.root.local_path(f"{SHARD_DIR}/{name}"), ignore_errors=True)
            shutil.rmtree(self.root.local_path(f"{INDEX_DIR}/{name}"), ignore_errors=True)
        else:
            self.root.delete_dir(f"{SHARD_DIR}/{name}")
            self.root.delete_dir(f"{INDEX_DIR}/{name}")
        self.manifest.sequences[name] = meta
        self._sequence = name
        self._index_parts = []

    def add_frame(
        self,
        frame: int,
        timestamp_ns: int,
        image: bytes,
        encoding: str,
        width: int,
        height: int,
        pose=None,
    ) -> None:
        """Append one frame; ``pose`` is a 4x4 or 3x4 camera-to-world matrix, or None."""
        if self._sequence is None:
            raise StoreError("add_frame before begin_sequence")
        r = self._rows
        r["frame"].append(frame)
        r["timestamp_ns"].append(timestamp_ns)
        r["image"].append(image)
        r["encoding"].append(encoding)
        r["width"].append(width)
        r["height"].append(height)
        r["pose"].append(pose)
        if len(r["frame"]) >= self.frames_per_shard:
            self._flush()

    def end_sequence(self) -> None:
        self._flush()
        self._drain()
        name = self._sequence
        self._sequence = None
        if name is None:
            return
        if not any(s.sequence == name for s in self._new_shards):
            raise StoreError(f"sequence {name}: no frames were written")
        self._new_indexes[name] = write_index(self.root, name, self._index_parts)
        self._index_parts = []

    def commit(self) -> Manifest:
        """Write the manifest listing every shard; the store is complete after this returns."""
        if self._sequence is not None:
            self.end_sequence()
        self.manifest.shards = self.manifest.shards + self._new_shards
        self.manifest.indexes.update(self._new_indexes)
        written = list(self._new_indexes)
        self._new_shards, self._new_indexes = [], {}
        write_manifest(self.root, self.manifest)
        remove_unlisted_indexes(self.root, self.manifest, written)
        return self.manifest

    def _flush(self) -> None:
        if self._rows["frame"]:
            while len(self._pending) >= 2:
                self._collect(self._pending.popleft())
            self._pending.append(
                self._pool.submit(write_indexed_shard, self.root, self._sequence, self._rows)
            )
            self._rows = empty_rows()

    def _collect(self, future: Future) -> None:
        info, index = future.result()
        self._new_shards.append(info)
        self._index_parts.append(index)

    def _drain(self) -> None:
        while self._pending:
            self._collect(self._pending.popleft())


def empty_rows() -> dict[str, list]:
    """An empty ``rows`` dict for :func:`write_shard`: one list per column but ``sequence``."""
    return {
        k: [] for k in ("frame", "timestamp_ns", "image", "encoding", "width", "height", "pose")
    }
