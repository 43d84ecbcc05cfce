"""The sharded Arrow clip store: format, manifest, writer, reader and the clip dataset.

See ``docs/store-format.md`` for the on-disk layout. Typical use::

    from core.store import ClipStore, StoreWriter, ClipDataset

    with StoreWriter("shards/") as w:
        w.begin_sequence("00", SequenceMeta(...))
        w.add_frame(frame=0, timestamp_ns=0, image=png_bytes, encoding="png", ...)
    store = ClipStore.open("shards/")
"""

from core.store.format import FORMAT_NAME, FORMAT_VERSION, SCHEMA
from core.store.manifest import Manifest, SequenceMeta, ShardInfo
from core.store.reader import ClipStore
from core.store.writer import StoreWriter, write_shard

_CLIPS = ("ClipDataset", "ClipSampler", "ClipSpec")


def __getattr__(name):
    # The clip dataset needs torch; readers and writers (ingest workers) do not.
    if name in _CLIPS:
        from core.store import clips

        return getattr(clips, name)
    raise AttributeError(f"module 'core.store' has no attribute {name!r}")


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
