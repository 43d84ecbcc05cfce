"""The clip store: round trips, plain-pyarrow readability, random access, and damage."""

import json
import pickle

import numpy as np
import pyarrow as pa
import pytest
from factories import make_images, make_poses, make_store

from core.errors import ChecksumError, ClipRangeError, FormatVersionError, StoreError
from core.store import ClipStore, Manifest, SequenceMeta, StoreWriter
from core.store.codec import decode_image, encode_image
from core.store.manifest import write_manifest


@pytest.mark.parametrize("encoding", ["png", "raw", "jpeg"])
def test_round_trip(tmp_path, encoding):
    make_store(tmp_path, {"a": 19}, encoding=encoding, frames_per_shard=5)
    store = ClipStore.open(tmp_path, verify=True)
    assert store.sequences == ["a"]
    assert store.num_frames("a") == 19
    assert len(store.manifest.shards) == 4
    images = make_images(19)
    for k in range(19):
        rec = store.record("a", k)
        assert rec.frame == k and rec.timestamp_ns == k * 100_000_000
        img = store.image("a", k)
        if encoding == "jpeg":  # lossy: the store must hand back exactly what JPEG decodes to
            expected = decode_image(encode_image(images[k], "jpeg"), "jpeg", 32, 16)
        else:
            expected = images[k]
        np.testing.assert_array_equal(img, expected)
    np.testing.assert_allclose(store.poses("a"), make_poses(19), atol=0)
    np.testing.assert_array_equal(store.frame_ids("a"), np.arange(19))


def test_plain_pyarrow_reads_a_shard(tmp_path):
    make_store(tmp_path, {"a": 10})
    shard = ClipStore.open(tmp_path).manifest.shards[0]
    table = pa.ipc.open_file(pa.memory_map(str(tmp_path / shard.path))).read_all()
    assert table.column_names == [
        "sequence", "frame", "timestamp_ns", "image", "encoding", "width", "height", "pose"
    ]  # fmt: skip
    assert table.column("sequence")[0].as_py() == "a"
    pose = np.array(table.column("pose")[3].as_py()).reshape(3, 4)
    np.testing.assert_allclose(pose, make_poses(10)[3][:3])


def test_random_access_by_frame(tmp_path):
    make_store(tmp_path, {"a": 30}, frame_step=3, frames_per_shard=7)
    store = ClipStore.open(tmp_path)
    for pos in [0, 6, 7, 20, 29]:
        assert store.position_of("a", 3 * pos) == pos
        assert store.get("a", 3 * pos).frame == 3 * pos
    with pytest.raises(ClipRangeError, match="no frame 4"):
        store.position_of("a", 4)
    with pytest.raises(ClipRangeError, match="past its end"):
        store.record("a", 30)
    with pytest.raises(ClipRangeError, match="no sequence 'zz'"):
        store.num_frames("zz")


def test_dense_lookup_is_arithmetic(tmp_path):
    make_store(tmp_path, {"a": 40}, frames_per_shard=8)
    store = ClipStore.open(tmp_path)
    assert all(s.dense for s in store.manifest.shards)
    assert [store.position_of("a", f) for f in range(40)] == list(range(40))


def test_poses_unknown_are_nan(tmp_path):
    make_store(tmp_path, {"a": 6}, poses=False)
    store = ClipStore.open(tmp_path)
    assert np.isnan(store.poses("a")).all()
    assert store.record("a", 2).pose is None
    assert not store.has_poses("a")


def test_open_shards_are_bounded(tmp_path):
    make_store(tmp_path, {"a": 64}, frames_per_shard=4)
    store = ClipStore.open(tmp_path, max_open_shards=3)
    for k in range(64):
        store.image("a", k)
        assert len(store._open) <= 3


def test_memory_maps_are_bounded_by_the_bytes_read_through_them(tmp_path):
    """Locally, a shard stays open while the bytes read through the open maps (a frame's share
    of its file plus the kernel's 64 KiB fault-around, each read) stay under the bound: the
    resident memory of a reader does not grow with the store."""
    from core.store.reader import _FAULT_AROUND

    make_store(tmp_path, {"a": 64}, frames_per_shard=4)
    store = ClipStore.open(tmp_path)
    per_read = store.manifest.shards[0].num_bytes // 4 + _FAULT_AROUND
    bound = 10 * per_read
    store = ClipStore.open(tmp_path, max_mapped_bytes=bound)
    for k in list(range(64)) * 2:
        store.image("a", k)
        assert sum(o.touched for o in store._open.values()) <= bound + per_read
    assert len(store._open) <= 3  # 10 reads' worth: two shards read whole and one begun
    roomy = ClipStore.open(tmp_path)  # the default bounds: every shard of this store
    for k in range(64):
        roomy.image("a", k)
    assert len(roomy._open) == 16
    assert pickle.loads(pickle.dumps(store)).max_mapped_bytes == bound


def test_pickle_and_uri(tmp_path):
    make_store(tmp_path)
    store = pickle.loads(pickle.dumps(ClipStore.open(f"file://{tmp_path}")))
    assert store.num_frames("b") == 21
    np.testing.assert_array_equal(store.image("b", 4), make_images(21, seed=1)[4])


def test_add_sequence_to_existing_store(tmp_path):
    make_store(tmp_path, {"a": 5})
    make_store(tmp_path, {"b": 7})
    store = ClipStore.open(tmp_path, verify=True)
    assert store.sequences == ["a", "b"]
    with pytest.raises(StoreError, match="already holds sequence a"):
        make_store(tmp_path, {"a": 3})
    with StoreWriter(tmp_path, replace=True) as w:
        w.begin_sequence("a", SequenceMeta())
        img = encode_image(make_images(1)[0], "png")
        w.add_frame(0, 0, img, "png", 32, 16)
        w.add_frame(1, 1, img, "png", 32, 16)
    store = ClipStore.open(tmp_path, verify=True)
    assert store.num_frames("a") == 2 and store.num_frames("b") == 7
    assert len(list((tmp_path / "shards" / "a").iterdir())) == 1


def test_failed_write_leaves_previous_store(tmp_path):
    make_store(tmp_path, {"a": 5})
    before = (tmp_path / "manifest.json").read_text()
    with pytest.raises(RuntimeError, match="^crash mid-sequence$"):  # ours, not the writer's
        with StoreWriter(tmp_path, frames_per_shard=2) as w:
            w.begin_sequence("b", SequenceMeta())
            for k in range(5):
                w.add_frame(k, k, b"x", "png", 1, 1)
            raise RuntimeError("crash mid-sequence")
    assert (tmp_path / "manifest.json").read_text() == before
    assert not list((tmp_path / "shards").glob("b/*"))
    assert ClipStore.open(tmp_path).sequences == ["a"]


def test_incomplete_store_is_visible(tmp_path):
    make_store(tmp_path)
    (tmp_path / "manifest.json").unlink()
    with pytest.raises(StoreError, match="incomplete"):
        ClipStore.open(tmp_path)
    with pytest.raises(StoreError, match="no store here"):
        ClipStore.open(tmp_path / "nothing")


def test_tampered_manifest(tmp_path):
    make_store(tmp_path)
    path = tmp_path / "manifest.json"
    body = json.loads(path.read_text())
    body["shards"][0]["num_rows"] += 1
    path.write_text(json.dumps(body))
    with pytest.raises(ChecksumError, match="manifest checksum mismatch"):
        ClipStore.open(tmp_path)
    path.write_text("{not json")
    with pytest.raises(StoreError, match="not valid JSON"):
        ClipStore.open(tmp_path)


def test_damaged_shard(tmp_path):
    make_store(tmp_path)
    shard = tmp_path / ClipStore.open(tmp_path).manifest.shards[2].path
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0xFF
    shard.write_bytes(bytes(data))
    ClipStore.open(tmp_path)  # same size: only a full verify sees it
    with pytest.raises(ChecksumError, match=f"sha256 mismatch in 1 shard\\(s\\): shards/a/{shard.name}"):  # fmt: skip
        ClipStore.open(tmp_path, verify=True)
    shard.write_bytes(bytes(data[:-10]))
    with pytest.raises(ChecksumError, match="bytes, manifest says"):
        ClipStore.open(tmp_path)
    shard.unlink()
    with pytest.raises(ChecksumError, match="missing"):
        ClipStore.open(tmp_path)


def test_a_flipped_pose_byte_fails_loudly_naming_the_frame(tmp_path):
    """Image bytes have their decoder's checks; the pose column had none: training would have
    learnt from a wrong pose. The reader checks each row against the CRC written at ingest."""
    make_store(tmp_path, {"a": 30})
    store = ClipStore.open(tmp_path)
    info = store.manifest.shards[1]  # frames 8..15
    truth = store.poses("a")[11]
    shard = tmp_path / info.path
    data = bytearray(shard.read_bytes())
    at = bytes(data).find(np.float64(truth[0, 3]).tobytes())  # frame 11's x, as stored
    assert at > 0
    data[at + 3] ^= 0x10  # a plausible wrong number, not a NaN: nothing else would notice
    shard.write_bytes(bytes(data))
    with pytest.raises(ChecksumError, match=rf"{shard.name}: frame 11 \(row 3\).*ingest verify"):
        ClipStore.open(tmp_path).image("a", 11)
    reopened = ClipStore.open(tmp_path)
    reopened.image("a", 0)  # other shards still read
    # Training takes its poses from the sequence's index sidecar, which has a checksum of its
    # own: the wrong number in the shard never reaches a target.
    assert np.array_equal(reopened.poses("a")[11], truth)


def test_a_changed_index_fails_loudly_naming_it(tmp_path):
    make_store(tmp_path, {"a": 30})
    index = tmp_path / ClipStore.open(tmp_path).manifest.indexes["a"].path
    data = bytearray(index.read_bytes())
    data[len(data) // 2] ^= 0x10
    index.write_bytes(bytes(data))
    with pytest.raises(
        ChecksumError, match=rf"{index.name}: the index of sequence a .*ingest verify"
    ):
        ClipStore.open(tmp_path).poses("a")


def test_newer_format_version(tmp_path):
    make_store(tmp_path)
    manifest = ClipStore.open(tmp_path).manifest
    manifest.format_version = 99
    write_manifest(tmp_path, manifest)
    with pytest.raises(FormatVersionError, match="version 99"):
        ClipStore.open(tmp_path)


def test_manifest_round_trip():
    m = Manifest(sequences={"x": SequenceMeta(source="s", width=3, height=2, fx=1.5)})
    again = Manifest.from_json(m.to_json())
    assert again.sequences == m.sequences


def test_writer_rejects_bad_rows(tmp_path):
    with pytest.raises(StoreError, match="not allowed"):
        StoreWriter(tmp_path).begin_sequence("../evil", SequenceMeta())
    w = StoreWriter(tmp_path)
    w.begin_sequence("a", SequenceMeta())
    w.add_frame(0, 0, b"x", "gif", 1, 1)
    with pytest.raises(StoreError, match="unknown encodings"):
        w.end_sequence()
    w = StoreWriter(tmp_path)
    w.begin_sequence("a", SequenceMeta())
    w.add_frame(0, 0, b"x", "png", 1, 1, pose=np.full((3, 4), np.nan))
    with pytest.raises(StoreError, match="12 finite numbers"):
        w.end_sequence()
    w = StoreWriter(tmp_path)
    w.begin_sequence("a", SequenceMeta())
    with pytest.raises(StoreError, match="no frames"):
        w.end_sequence()


def test_codec_rejects_garbage():
    with pytest.raises(StoreError, match="do not decode"):
        decode_image(b"garbage", "png", 2, 2, where="here")
    with pytest.raises(StoreError, match="raw image holds"):
        decode_image(b"abc", "raw", 2, 2)


def test_one_row_checksums_are_those_of_the_whole_batch(tmp_path):
    """A remote shard's rows are checked a batch (a frame) at a time, through a scalar fast
    path: the same CRCs as the column path over the rows together (which ingest records), with
    and without poses."""
    import pyarrow as pa

    from core.store.format import row_checksums

    make_store(tmp_path / "p", {"a": 16}, encoding="raw")
    make_store(tmp_path / "n", {"b": 16}, poses=False)
    for root in (tmp_path / "p", tmp_path / "n"):
        store = ClipStore.open(root)
        for info in store.manifest.shards:
            table = pa.ipc.open_file(pa.memory_map(str(root / info.path))).read_all()
            whole = table.combine_chunks().to_batches()[0]
            assert whole.num_rows > 1
            assert row_checksums(whole) == info.rows_crc32
            assert [row_checksums(whole.slice(i, 1))[0] for i in range(whole.num_rows)] == (
                info.rows_crc32
            )
