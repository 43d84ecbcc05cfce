"""Constants of the clip-store format (version 2): schema, path templates, names.

A store is a directory or a ``pyarrow.fs`` URI (``s3://bucket/store``)::

    STORE/manifest.json                              written last, atomically
    STORE/index/{sequence}/{sha256[:16]}.arrow       per-sequence frame, timestamp, pose (v2)
    STORE/shards/{sequence}/{first:08d}-{last:08d}.arrow   Arrow IPC files, one per shard

One row per frame; a shard holds consecutive frames of one sequence, sorted by ``frame``. In
version 2 each frame is its own record batch, so a reader on object storage fetches one frame
with one range read (the file footer says where each batch lies), and the index sidecar gives
a sequence's poses without touching image bytes. Version 1 stores (one batch per shard, no
index) are still read.
"""

import re
import zlib

import numpy as np
import pyarrow as pa

FORMAT_NAME = "poseconvgru-clip-store"
FORMAT_VERSION = 2

# Frames per record batch in a version-2 shard: one, so a remote read fetches what a clip needs
# and nothing more (~250 bytes of IPC framing a frame, against 30-600 KB of image).
ROWS_PER_BATCH = 1

MANIFEST_NAME = "manifest.json"
SHARD_DIR = "shards"
SHARD_TEMPLATE = SHARD_DIR + "/{sequence}/{first:08d}-{last:08d}.arrow"
INDEX_DIR = "index"
# Named for its content: a sequence being replaced keeps its old index (listed by the old
# manifest) until the new manifest lands, so a reader never sees a store that does not check.
INDEX_TEMPLATE = INDEX_DIR + "/{sequence}/{digest}.arrow"
TMP_SUFFIX = ".tmp"

ENCODINGS = ("png", "jpeg", "raw")

# Sequence names become directory names, so they are restricted to a portable alphabet.
SEQUENCE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")

SCHEMA = pa.schema(
    [
        pa.field("sequence", pa.string(), nullable=False),
        pa.field("frame", pa.int64(), nullable=False),  # index in the source sequence
        pa.field("timestamp_ns", pa.int64(), nullable=False),
        pa.field("image", pa.binary(), nullable=False),  # encoded bytes, see `encoding`
        pa.field("encoding", pa.string(), nullable=False),  # png | jpeg | raw (RGB8, row-major)
        pa.field("width", pa.int32(), nullable=False),
        pa.field("height", pa.int32(), nullable=False),
        # camera-to-world 3x4 [R|t], row-major, metres, KITTI camera axes; null where unknown
        pa.field("pose", pa.list_(pa.float64(), 12), nullable=True),
    ],
    metadata={"format": FORMAT_NAME, "format_version": str(FORMAT_VERSION)},
)

# The index sidecar of a sequence: the small columns of every stored row, in row order.
INDEX_SCHEMA = pa.schema(
    [SCHEMA.field("frame"), SCHEMA.field("timestamp_ns"), SCHEMA.field("pose")],
    metadata={"format": FORMAT_NAME + "-index", "format_version": str(FORMAT_VERSION)},
)

# The fixed-size part of a row as :func:`row_checksums` hashes it (little-endian, packed).
_ROW = np.dtype(
    [("frame", "<i8"), ("timestamp_ns", "<i8"), ("width", "<i4"), ("height", "<i4"),
     ("has_pose", "u1"), ("pose", "<f8", (12,))]
)  # fmt: skip


def row_checksums(batch: pa.RecordBatch) -> list[int]:
    """CRC-32 of every row's metadata: frame, timestamp, size, encoding, sequence and pose,
    everything but the image bytes (their decoders check those; PNG carries CRCs).

    Recorded per shard in the manifest at ingest (``ShardInfo.rows_crc32``) and checked by the
    reader when it opens the shard: a flipped byte in the pose column fails loudly, naming the
    frame, where it would otherwise train on a wrong pose. ~0.1 ms for a 64-frame shard.
    """
    n = batch.num_rows
    if n == 1:  # a batch a frame (format 2): scalars beat the column conversions 10 to 1
        return [_one_row_checksum(batch)]
    rows = np.zeros(n, _ROW)
    for name in ("frame", "timestamp_ns", "width", "height"):
        rows[name] = batch.column(name).to_numpy(zero_copy_only=False)
    pose = batch.column("pose")
    valid = _valid(pose)
    rows["has_pose"] = valid
    if n:
        values = np.asarray(pose.flatten().to_numpy(zero_copy_only=False), np.float64)
        rows["pose"][valid] = values.reshape(-1, 12)
    raw, size = rows.tobytes(), _ROW.itemsize
    text = [
        f"{s}\0{e}".encode()
        for s, e in zip(
            batch.column("sequence").to_pylist(), batch.column("encoding").to_pylist(), strict=True
        )
    ]
    return [zlib.crc32(text[i], zlib.crc32(raw[i * size : (i + 1) * size])) for i in range(n)]


def _valid(array: pa.Array) -> np.ndarray:
    """Which entries of ``array`` are not null, from its validity bitmap: ``is_null()`` goes
    through pyarrow.compute, whose first call in a process costs ~0.4 s (its registry)."""
    bitmap = array.buffers()[0]
    if bitmap is None or array.null_count == 0:
        return np.ones(len(array), bool)
    bits = np.unpackbits(np.frombuffer(bitmap, np.uint8), bitorder="little")
    return bits[array.offset : array.offset + len(array)].astype(bool)


def _one_row_checksum(batch: pa.RecordBatch) -> int:
    """:func:`row_checksums` of a one-row batch, the same bytes hashed."""
    row = np.zeros(1, _ROW)
    for name in ("frame", "timestamp_ns", "width", "height"):
        row[name] = batch.column(name)[0].as_py()
    pose = batch.column("pose")[0]
    if pose.is_valid:
        row["has_pose"] = 1
        row["pose"] = np.asarray(pose.values.to_numpy(zero_copy_only=False), np.float64)
    text = f"{batch.column('sequence')[0].as_py()}\0{batch.column('encoding')[0].as_py()}"
    return zlib.crc32(text.encode(), zlib.crc32(row.tobytes()))
