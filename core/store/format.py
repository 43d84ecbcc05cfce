"""Constants of the clip-store format (version 1): schema, path templates, names.

A store is a directory (or a ``pyarrow.fs`` URI for reading)::

    STORE/manifest.json                              written last, atomically
    STORE/shards/{sequence}/{first:08d}-{last:08d}.arrow   Arrow IPC files, one per shard

One row per frame; a shard holds consecutive frames of one sequence, sorted by ``frame``.
"""

import re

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
