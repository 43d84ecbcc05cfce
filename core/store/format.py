"""Constants of the clip-store format (version 1): schema, path templates, names.

A store is a directory (or a ``pyarrow.fs`` URI for reading)::

    STORE/manifest.json                              written last, atomically
    STORE/shards/{sequence}/{first:08d}-{last:08d}.arrow   Arrow IPC files, one per shard

One row per frame; a shard holds consecutive frames of one sequence, sorted by ``frame``.
"""

import re
import zlib

import numpy as np
import pyarrow as pa

FORMAT_NAME = "poseconvgru-clip-store"
FORMAT_VERSION = 1

MANIFEST_NAME = "manifest.json"
SHARD_DIR = "shards"
SHARD_TEMPLATE = SHARD_DIR + "/{sequence}/{first:08d}-{last:08d}.arrow"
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
    rows = np.zeros(n, _ROW)
    for name in ("frame", "timestamp_ns", "width", "height"):
        rows[name] = batch.column(name).to_numpy(zero_copy_only=False)
    pose = batch.column("pose")
    valid = ~np.asarray(pose.is_null().to_numpy(zero_copy_only=False), dtype=bool)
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
