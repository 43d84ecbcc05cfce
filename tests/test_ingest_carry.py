"""A chunk's job with its input bytes carried (``Source.job(..., carry=True)``, what ``--ray``
sends to a task): once pickled, it reads the same rows after the source files are gone, as a
task on a node that cannot see the source folder or the log must."""

import pickle
import shutil

import numpy as np
import pytest
from factories import make_kitti, make_kitti_gray, make_poses
from test_ingest_mcap import smooth_frames, stamps

from ingest.errors import IngestError
from ingest.from_kitti import KittiSource
from ingest.from_mcap import McapOptions, McapSource
from ingest.mcap.errors import McapDamageError
from ingest.mcap.writer import write_camera_log


def assert_same_rows(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for key in a:
        if key == "pose":
            assert [p is None for p in a[key]] == [p is None for p in b[key]]
            for p, q in zip(a[key], b[key], strict=True):
                if p is not None:
                    np.testing.assert_array_equal(p, q)
        else:
            assert a[key] == b[key], key


def carried_after_removal(source, sequence: str, first: int, last: int, remove) -> object:
    """The carried job as a task gets it: pickled, then unpickled once the source is gone."""
    blob = pickle.dumps(source.job(sequence, first, last, carry=True))
    remove()
    return pickle.loads(blob)


@pytest.mark.parametrize(
    "camera,resize,encoding",
    [("image_2", None, "png"), ("image_0", None, "png"), ("image_2", (24, 12), "jpeg")],
)
def test_a_carried_kitti_chunk_reads_the_same_rows_without_the_folder(
    tmp_path, camera, resize, encoding
):
    if camera == "image_0":
        make_kitti_gray(tmp_path / "kitti", n=9, width=40, height=20)
        src = tmp_path / "kitti"
    else:
        src = make_kitti(tmp_path / "kitti", {"00": 9})
    source = KittiSource(src, camera=camera, resize=resize, encoding=encoding)
    source.plan()
    want = source.read_chunk("00", 3, 7)
    job = carried_after_removal(source, "00", 3, 7, lambda: shutil.rmtree(src))
    assert not src.exists()
    assert_same_rows(job.read_chunk("00", 3, 7), want)
    assert_same_rows(job.read_chunk("00", 4, 5), {k: v[1:3] for k, v in want.items()})
    with pytest.raises(IngestError, match=r"00 2\.\.7 asked of the frames 00 3\.\.7"):
        job.read_chunk("00", 2, 7)


def test_a_carried_kitti_frame_that_does_not_decode_names_its_file(tmp_path):
    src = make_kitti(tmp_path / "kitti", {"00": 4})
    source = KittiSource(src)
    source.plan()
    bad = src / "sequences" / "00" / "image_2" / "000002.png"
    bad.write_bytes(bad.read_bytes()[:40])  # truncated after planning
    job = carried_after_removal(source, "00", 0, 3, lambda: shutil.rmtree(src))
    with pytest.raises(IngestError, match=r"000002\.png: not a decodable image"):
        job.read_chunk("00", 0, 3)


@pytest.mark.parametrize("image_format", ["png", "raw"])
def test_a_carried_mcap_chunk_reads_the_same_rows_without_the_log(tmp_path, image_format):
    log = tmp_path / "drive.mcap"
    write_camera_log(log, smooth_frames(30), stamps(30), poses=make_poses(30),
                     encoding="ros2", image_format=image_format, chunk_size=20_000)  # fmt: skip
    source = McapSource([log])
    (plan,) = source.plan()
    want = source.job(plan.name, 5, 21).read_chunk(plan.name, 5, 21)
    size = log.stat().st_size
    job = carried_after_removal(source, plan.name, 5, 21, log.unlink)
    # only the chunks the frames are in: several, and less than the log
    carried = job.logs[plan.name].carried
    assert 1 < len(carried) and sum(map(len, carried.values())) < size
    assert_same_rows(job.read_chunk(plan.name, 5, 21), want)


def test_a_carried_damaged_mcap_chunk_fails_and_salvages_as_the_log_does(tmp_path):
    log = tmp_path / "flip.mcap"
    write_camera_log(log, smooth_frames(30), stamps(30), encoding="ros2", image_format="png",
                     chunk_size=20_000)  # fmt: skip
    source = McapSource([log], McapOptions(salvage=True))
    (plan,) = source.plan()
    # damaged after the scan, at the same size: a chunk in the middle no longer reads
    data = bytearray(log.read_bytes())
    data[len(data) // 2] ^= 0x40
    log.write_bytes(bytes(data))
    first, last = 0, plan.num_frames - 1
    want = source.job(plan.name, first, last).read_chunk(plan.name, first, last)
    assert want["notes"] and len(want["frame"]) < plan.num_frames
    source.options = McapOptions(salvage=False)
    with pytest.raises(McapDamageError) as here:
        source.job(plan.name, first, last).read_chunk(plan.name, first, last)
    for salvage in (True, False):
        source.options = McapOptions(salvage=salvage)
        blob = pickle.dumps(source.job(plan.name, first, last, carry=True))
        job = pickle.loads(blob)
        assert sum(map(len, job.logs[plan.name].carried.values())) < len(data)
        log.rename(tmp_path / "away.mcap")
        try:
            if salvage:
                assert_same_rows(job.read_chunk(plan.name, first, last), want)
            else:
                with pytest.raises(McapDamageError) as there:
                    job.read_chunk(plan.name, first, last)
                assert str(there.value) == str(here.value)
        finally:
            (tmp_path / "away.mcap").rename(log)


def test_a_record_cut_by_the_end_of_the_file_is_carried_as_far_as_the_file_goes(tmp_path):
    log = tmp_path / "cut.mcap"
    write_camera_log(log, smooth_frames(30), stamps(30), encoding="ros2", image_format="png",
                     chunk_size=20_000)  # fmt: skip
    source = McapSource([log], McapOptions(salvage=True))
    (plan,) = source.plan()
    scan = source.logs[plan.name]
    last_chunk = int(scan.frame_offsets.max())
    data = log.read_bytes()
    # The last chunk's length field now claims 1 TB: the carried record stops at the file's
    # end (not a 1 TB read), and reading it fails as the file does.
    import struct

    forged = bytearray(data)
    struct.pack_into("<Q", forged, last_chunk + 1, 1 << 40)
    log.write_bytes(bytes(forged))
    k = int(np.flatnonzero(scan.frame_offsets == last_chunk)[0])
    job = source.job(plan.name, k, plan.num_frames - 1, carry=True)
    assert len(job.logs[plan.name].carried[last_chunk]) == len(data) - last_chunk
    source.options = job.options = McapOptions(salvage=False)
    with pytest.raises(McapDamageError, match=f"chunk at byte {last_chunk}: .*file ends"):
        job.read_chunk(plan.name, k, plan.num_frames - 1)
