"""The sharded Arrow clip store: format, manifest, writer, reader and the clip dataset.

See ``docs/store-format.md`` for the on-disk layout. Typical use::

    from core.store import ClipStore, StoreWriter, ClipDataset

    with StoreWriter("shards/") as w:
        w.begin_sequence("00", SequenceMeta(...))
        w.add_frame(frame=0, timestamp_ns=0, image=png_bytes, encoding="png", ...)
    store = ClipStore.open("shards/")
"""

from core.store.clips import ClipDataset, ClipSampler, ClipSpec
from core.store.format import FORMAT_NAME, FORMAT_VERSION, SCHEMA
from core.store.manifest import Manifest, SequenceMeta, ShardInfo
from core.store.reader import ClipStore
from core.store.writer import StoreWriter, write_shard

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "SCHEMA",
    "ClipDataset",
    "ClipSampler",
    "ClipSpec",
    "ClipStore",
    "Manifest",
    "SequenceMeta",
    "ShardInfo",
    "StoreWriter",
    "write_shard",
]
