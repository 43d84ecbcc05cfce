"""The clip store on a real S3 server (moto's, on 127.0.0.1): written and read as ``s3://``,
poses from the index sidecars without image bytes, frames by range reads through the bounded
on-disk cache, and version-1 stores still read."""

import json

import numpy as np
import pyarrow as pa
import pytest
from factories import make_store

from core.errors import ChecksumError, StoreError
from core.store import ClipDataset, ClipSpec, ClipStore
from core.store.format import MANIFEST_NAME, SCHEMA
from core.store.remote import ShardCache, fetch_stats, reset_fetch_stats


def _image_bytes(store: ClipStore, sequence: str, positions) -> int:
    return sum(store.record(sequence, int(p)).image.size for p in positions)


def test_a_store_written_to_s3_reads_back_like_the_local_one(s3, tmp_path):
    local = ClipStore.open(make_store(tmp_path / "local", {"a": 30, "b": 21}))
    make_store(s3.uri("store"), {"a": 30, "b": 21})  # the same rows, written to the bucket
    keys = {o["Key"] for o in s3.client.list_objects_v2(Bucket=s3.bucket)["Contents"]}
    assert "store/manifest.json" in keys and any(k.startswith("store/index/a/") for k in keys)
    assert not any(k.endswith(".tmp") for k in keys)
    remote = ClipStore.open(s3.uri("store"))
    assert remote.sequences == ["a", "b"]
    for name in ("a", "b"):
        assert np.array_equal(remote.poses(name), local.poses(name))
        assert np.array_equal(remote.timestamps_ns(name), local.timestamps_ns(name))
        for pos in (0, 7, 8, local.num_frames(name) - 1):
            assert np.array_equal(remote.image(name, pos), local.image(name, pos))
    assert remote.verify() > 0


def test_building_the_dataset_fetches_no_image_bytes(s3, tmp_path):
    make_store(s3.uri("store"), {"a": 40, "b": 40}, width=64, height=32)
    local = ClipStore.open(make_store(tmp_path / "local", {"a": 40, "b": 40}, width=64, height=32))
    reset_fetch_stats()
    store = ClipStore.open(s3.uri("store"))
    ds = ClipDataset(store, ["a", "b"], ClipSpec(clip_length=5, clip_stride=4))
    assert len(ds) > 0
    indexes = sum(x.num_bytes for x in store.manifest.indexes.values())
    images = sum(s.num_bytes for s in store.manifest.shards)
    # The poses came from the index sidecars (read whole: they are small); no shard was read.
    assert fetch_stats()["requests"] == 0 and not store._open  # no shard was opened
    assert indexes < images / 20
    del local


def test_a_clip_fetches_its_frames_and_not_the_shard(s3, tmp_path):
    make_store(s3.uri("store"), {"a": 64}, width=64, height=32, frames_per_shard=32)
    store = ClipStore.open(s3.uri("store"), cache=ShardCache(tmp_path / "cache"))
    ds = ClipDataset(store, ["a"], ClipSpec(clip_length=5, clip_stride=4))
    reset_fetch_stats()
    clip = ds.clip("a", 10)
    fetched = fetch_stats()["fetched_bytes"]
    needed = _image_bytes(store, "a", clip["positions"])
    shard = store.manifest.shards[0].num_bytes
    # five frames' batches and one footer: within 1.2x of the image bytes plus the footer, and
    # far from the shard's 32 frames
    assert needed <= fetched < 1.2 * needed + 4096
    assert fetched < shard / 4
    # Read again, by a new reader on the same node: all from the cache, nothing fetched.
    reset_fetch_stats()
    again = ClipStore.open(s3.uri("store"), cache=ShardCache(tmp_path / "cache"))
    assert np.array_equal(
        ClipDataset(again, ["a"], ClipSpec(clip_length=5, clip_stride=4)).clip("a", 10)["frames"],
        clip["frames"],
    )
    assert fetch_stats()["fetched_bytes"] == 0 and fetch_stats()["cached_bytes"] >= needed


def test_the_cache_stays_within_its_bound(s3, tmp_path):
    make_store(s3.uri("store"), {"a": 64}, width=64, height=32)
    bound = 20_000
    cache = ShardCache(tmp_path / "cache", max_bytes=bound)
    store = ClipStore.open(s3.uri("store"), cache=cache)
    for pos in range(64):
        store.image("a", pos)
    assert 0 < cache.size() <= bound
    # evicted ranges are fetched again, and read right
    reset_fetch_stats()
    assert store.image("a", 0).shape == (32, 64, 3)


def test_a_damaged_remote_shard_is_named(s3, tmp_path):
    make_store(s3.uri("store"), {"a": 16}, frames_per_shard=8)
    store = ClipStore.open(s3.uri("store"), cache=ShardCache(tmp_path / "cache"))
    shard = store.manifest.shards[1]
    key = f"store/{shard.path}"
    body = bytearray(s3.client.get_object(Bucket=s3.bucket, Key=key)["Body"].read())
    truth = store.poses("a")[9]
    at = bytes(body).find(np.float64(truth[0, 3]).tobytes())
    body[at + 3] ^= 0x10
    s3.client.put_object(Bucket=s3.bucket, Key=key, Body=bytes(body))  # same size
    reopened = ClipStore.open(s3.uri("store"), cache=ShardCache(tmp_path / "other-cache"))
    with pytest.raises(ChecksumError, match=r"00000008-00000015.arrow: frame 9 \(row 1\)"):
        reopened.image("a", 9)
    s3.client.put_object(Bucket=s3.bucket, Key=key, Body=bytes(body[:-10]))  # cut short
    with pytest.raises(ChecksumError, match="do not match the manifest"):
        ClipStore.open(s3.uri("store"))


def test_a_missing_store_on_s3_says_so(s3):
    with pytest.raises(StoreError, match="no store here"):
        ClipStore.open(s3.uri("nothing"))


def _as_version_1(root):
    """Rewrite a (version-2) store as version 1 wrote it: one batch a shard, no index."""
    manifest = json.loads((root / MANIFEST_NAME).read_text())
    import hashlib

    from core.store.manifest import Manifest, ShardInfo, write_manifest

    m = Manifest.from_json((root / MANIFEST_NAME).read_text())
    shards = []
    for s in m.shards:
        path = root / s.path
        table = pa.ipc.open_file(pa.memory_map(str(path))).read_all().combine_chunks()
        with pa.OSFile(str(path), "wb") as f, pa.ipc.new_file(f, SCHEMA) as w:
            w.write_table(table)  # one batch
        data = path.read_bytes()
        shards.append(
            ShardInfo(**{**s.__dict__, "num_bytes": len(data),
                         "sha256": hashlib.sha256(data).hexdigest(), "rows_per_batch": None})
        )  # fmt: skip
    for x in m.indexes.values():
        (root / x.path).unlink()
    m.shards, m.indexes, m.format_version = shards, {}, 1
    write_manifest(root, m)
    assert "indexes" not in json.loads((root / MANIFEST_NAME).read_text())
    del manifest


def test_a_version_1_store_still_reads_locally_and_from_s3(s3, tmp_path):
    from pyarrow import fs as pafs

    expected = ClipStore.open(make_store(tmp_path / "v2", {"a": 20}))
    root = make_store(tmp_path / "v1", {"a": 20})
    _as_version_1(root)
    for uri in (str(root), s3.uri("v1")):
        if uri.startswith("s3://"):
            s3fs, _ = pafs.FileSystem.from_uri(uri)
            pafs.copy_files(str(root), f"{s3.bucket}/v1", destination_filesystem=s3fs)
        store = ClipStore.open(uri, verify=True)
        assert store.manifest.format_version == 1 and not store.manifest.indexes
        assert np.array_equal(store.poses("a"), expected.poses("a"))
        assert np.array_equal(store.image("a", 13), expected.image("a", 13))


def test_a_default_cache_sent_to_another_node_is_that_nodes_own(s3, tmp_path, monkeypatch):
    """The driver's store reaches the workers pickled: a worker on another node must use its
    node's cache folder ($POSECONVGRU_CACHE there), not the driver's."""
    import pickle

    make_store(s3.uri("store"), {"a": 8})
    store = ClipStore.open(s3.uri("store"))
    assert store.cache.root == tmp_path / "shard-cache"  # the s3 fixture's, for this process
    monkeypatch.setenv("POSECONVGRU_CACHE", str(tmp_path / "other-node"))
    assert pickle.loads(pickle.dumps(store)).cache.root == tmp_path / "other-node"
    given = ClipStore.open(s3.uri("store"), cache=ShardCache(tmp_path / "mine", 1000))
    again = pickle.loads(pickle.dumps(given)).cache
    assert (again.root, again.max_bytes) == (tmp_path / "mine", 1000)  # an explicit one stays
