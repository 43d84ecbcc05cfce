"""MCAP camera logs: write -> scan -> read round trips, real sample files, damage and salvage."""

from __future__ import annotations

import pickle
from pathlib import Path

import cv2
import numpy as np
import pytest
from factories import shared
from scipy.spatial.transform import Rotation

from core.geometry import interpolate_poses
from core.trajectory_io import write_kitti_poses, write_tum
from ingest.errors import IngestError
from ingest.mcap import (
    McapDamageError,
    associate_poses,
    list_topics,
    poses_from_file,
    read_frames,
    scan_camera_log,
    write_camera_log,
)
from ingest.mcap.decode import _BAYER_CODES
from ingest.mcap.poses import R_BODY_OPTICAL
from ingest.mcap.writer import bayer_mosaic

T0 = 1_700_000_000_000_000_000  # a realistic epoch in ns, to exercise precision
DT = 50_000_000  # 20 Hz


def frames(n: int, h: int = 24, w: int = 32, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w]
    out = []
    for i in range(n):
        base = np.stack([xx * 7 + i * 11, yy * 9 + i * 5, (xx + yy) * 3 + i], axis=-1)
        out.append(((base + rng.integers(0, 40, base.shape)) % 256).astype(np.uint8))
    return out


def random_poses(n: int, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    P = np.tile(np.eye(4), (n, 1, 1))
    P[:, :3, :3] = Rotation.from_rotvec(rng.normal(0, 0.5, (n, 3))).as_matrix()
    P[:, :3, 3] = rng.normal(0, 10, (n, 3))
    return P


def stamps(n: int) -> np.ndarray:
    return T0 + DT * np.arange(n, dtype=np.int64)


def decoded_jpeg_of(payload) -> np.ndarray:
    return cv2.cvtColor(
        cv2.imdecode(np.frombuffer(payload.encoded, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB
    )


# ------------------------------------------------------------------------------------------------
# Round trips


@pytest.mark.parametrize("encoding", ["protobuf", "ros2"])
@pytest.mark.parametrize(
    "image_format, raw_encoding",
    [
        ("jpeg", None),
        ("png", None),
        ("raw", "rgb8"),
        ("raw", "bgr8"),
        ("raw", "mono8"),
        ("raw", "bayer_rggb8"),
    ],
)
def test_round_trip_images(tmp_path, encoding, image_format, raw_encoding):
    n = 5
    imgs = frames(n)
    path = tmp_path / "log.mcap"
    write_camera_log(
        path,
        imgs,
        stamps(n),
        encoding=encoding,
        image_format=image_format,
        raw_encoding=raw_encoding or "rgb8",
    )
    log = scan_camera_log(path)
    assert log.camera_topic == "/camera/image"
    assert len(log) == n and log.damage == [] and log.indexed
    np.testing.assert_array_equal(log.log_times_ns, stamps(n))
    got = list(read_frames(log, 0, n - 1))
    assert [p.index for p in got] == list(range(n))
    for img, p in zip(imgs, got, strict=True):
        assert p.error is None and p.rgb.shape == img.shape and p.rgb.dtype == np.uint8
        if image_format == "jpeg":
            assert p.encoded_format == "jpeg" and p.encoded[:2] == b"\xff\xd8"
            np.testing.assert_array_equal(p.rgb, decoded_jpeg_of(p))
            assert np.abs(p.rgb.astype(int) - img).mean() < 20  # it is still the same picture
        elif image_format == "png":
            assert p.encoded_format == "png"
            np.testing.assert_array_equal(p.rgb, img)
        else:
            assert p.encoded is None and p.encoded_format is None
            if raw_encoding in ("rgb8", "bgr8"):
                np.testing.assert_array_equal(p.rgb, img)
            elif raw_encoding == "mono8":
                gray = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
                np.testing.assert_array_equal(p.rgb, np.repeat(gray[..., None], 3, axis=2))
            else:
                expect = cv2.cvtColor(bayer_mosaic(img, "rggb"), _BAYER_CODES["bayer_rggb8"])
                np.testing.assert_array_equal(p.rgb, expect)


def test_bayer_colours_and_row_padding(tmp_path):
    red = np.zeros((16, 20, 3), np.uint8)
    red[..., 0] = 200
    for pattern in ("rggb", "bggr", "gbrg", "grbg"):
        path = tmp_path / f"{pattern}.mcap"
        write_camera_log(
            path,
            [red],
            [T0],
            encoding="ros2",
            image_format="raw",
            raw_encoding=f"bayer_{pattern}8",
            row_padding=6,
        )
        (p,) = read_frames(scan_camera_log(path), 0, 0)
        np.testing.assert_array_equal(p.rgb[4:-4, 4:-4].reshape(-1, 3).mean(0), [200, 0, 0])
    img = frames(1, 16, 20)[0]
    for enc in ("protobuf", "ros2"):
        path = tmp_path / f"pad_{enc}.mcap"
        write_camera_log(
            path, [img], [T0], encoding=enc, image_format="raw", raw_encoding="bgr8", row_padding=5
        )
        (p,) = read_frames(scan_camera_log(path), 0, 0)
        np.testing.assert_array_equal(p.rgb, img)


@pytest.mark.parametrize("compression", ["zstd", "lz4", None])
@pytest.mark.parametrize("chunked", [True, False])
@pytest.mark.parametrize("index", [True, False])
def test_containers_and_sub_ranges(tmp_path, compression, chunked, index):
    n = 12
    imgs = frames(n)
    path = tmp_path / "log.mcap"
    # Small chunks so that a sub-range spans several of them.
    write_camera_log(
        path,
        imgs,
        stamps(n),
        image_format="png",
        compression=compression,
        chunked=chunked,
        index=index,
        chunk_size=4096,
    )
    log = scan_camera_log(path)
    assert log.indexed == (chunked and index)
    if chunked:
        assert len(set(log.frame_offsets.tolist())) > 2
    for first, last in [(0, n - 1), (3, 7), (5, 5), (n - 1, n - 1)]:
        got = list(read_frames(log, first, last))
        assert [p.index for p in got] == list(range(first, last + 1))
        for p in got:
            np.testing.assert_array_equal(p.rgb, imgs[p.index])
    with pytest.raises(IngestError, match="frames 4..12 requested"):
        list(read_frames(log, 4, n))


def test_scan_is_picklable_for_workers(tmp_path):
    path = tmp_path / "log.mcap"
    imgs = frames(4)
    write_camera_log(
        path,
        imgs,
        stamps(4),
        image_format="png",
        poses=random_poses(4),
        intrinsics=(100, 101, 16, 12),
    )
    log = pickle.loads(pickle.dumps(scan_camera_log(path)))
    (p,) = read_frames(log, 2, 2)
    np.testing.assert_array_equal(p.rgb, imgs[2])


def test_shared_log_times_keep_write_order(tmp_path):
    imgs = frames(7)
    ts = np.array([10, 10, 10, 20, 20, 30, 30], dtype=np.int64) + T0
    for chunk_size in (1 << 20, 1500):  # one chunk, and ties split across chunks
        path = tmp_path / f"ties_{chunk_size}.mcap"
        write_camera_log(path, imgs, ts, image_format="png", chunk_size=chunk_size)
        log = scan_camera_log(path)
        np.testing.assert_array_equal(log.log_times_ns, ts)
        for first, last in [(0, 6), (1, 3), (2, 2), (4, 5)]:
            got = list(read_frames(log, first, last))
            assert [p.index for p in got] == list(range(first, last + 1))
            for p in got:
                np.testing.assert_array_equal(p.rgb, imgs[p.index])


@pytest.mark.parametrize(
    "encoding, pose_schema",
    [
        ("protobuf", None),
        ("ros2", "geometry_msgs/msg/PoseStamped"),
        ("ros2", "nav_msgs/msg/Odometry"),
    ],
)
def test_stamps_poses_and_intrinsics(tmp_path, encoding, pose_schema):
    n = 6
    P = random_poses(n)
    ts = stamps(n)
    path = tmp_path / "log.mcap"
    write_camera_log(
        path,
        frames(n),
        ts,
        poses=P,
        encoding=encoding,
        pose_schema=pose_schema,
        intrinsics=(718.5, 719.0, 607.2, 185.1),
        header_offset_ns=777,
    )
    log = scan_camera_log(path)
    np.testing.assert_array_equal(log.log_times_ns, ts)
    np.testing.assert_array_equal(log.stamps_ns, ts + 777)  # header stamps, not log times
    assert log.intrinsics == (718.5, 719.0, 607.2, 185.1) and log.calibration_size == (32, 24)
    assert log.pose_topic == "/camera/pose"
    np.testing.assert_array_equal(log.pose_times_ns, ts + 777)
    np.testing.assert_allclose(log.poses, P, atol=1e-9)

    # Exact at the written stamps, slerp/linear between them.
    mid = log.stamps_ns[:-1] + DT // 2
    query = np.concatenate([log.stamps_ns, mid])
    got, report = associate_poses(query, log.pose_times_ns, log.poses, max_gap_ns=DT)
    np.testing.assert_allclose(got[:n], P, atol=1e-9)
    expect = interpolate_poses(
        (log.pose_times_ns - T0).astype(float), log.poses, (mid - T0).astype(float)
    )
    np.testing.assert_allclose(got[n:], expect, atol=1e-9)
    assert (
        report["exact"] == n
        and report["interpolated"] == n - 1
        and report["with_pose"] == 2 * n - 1
    )

    # body_to_optical right-multiplies the fixed rotation.
    body = scan_camera_log(path, body_to_optical=True)
    np.testing.assert_allclose(body.poses[:, :3, :3], P[:, :3, :3] @ R_BODY_OPTICAL, atol=1e-9)
    np.testing.assert_allclose(body.poses[:, :3, 3], P[:, :3, 3], atol=1e-9)


def test_zero_header_stamp_falls_back_to_log_time(tmp_path):
    path = tmp_path / "log.mcap"
    ts = np.array([1000, 2000, 3000], dtype=np.int64)
    write_camera_log(path, frames(3), ts, header_offset_ns=-1000)  # first header stamp is 0
    log = scan_camera_log(path)
    np.testing.assert_array_equal(log.stamps_ns, [1000, 1000, 2000])


def test_body_to_optical_axes():
    # The optical z (forward) axis is the body x axis; optical y (down) is body -z.
    np.testing.assert_allclose(R_BODY_OPTICAL @ [0, 0, 1], [1, 0, 0])
    np.testing.assert_allclose(R_BODY_OPTICAL @ [0, 1, 0], [0, 0, -1])
    np.testing.assert_allclose(R_BODY_OPTICAL @ [1, 0, 0], [0, -1, 0])
    assert np.isclose(np.linalg.det(R_BODY_OPTICAL), 1.0)


def test_topic_selection(tmp_path):
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from mcap_protobuf.writer import Writer

    path = tmp_path / "two.mcap"
    data = cv2.imencode(".png", frames(1)[0])[1].tobytes()
    with open(path, "wb") as f, Writer(f) as w:
        for i in range(3):
            for topic in ("/left/image", "/right/image"):
                w.write_message(
                    topic,
                    CompressedImage(data=data, format="png"),
                    log_time=T0 + i,
                    publish_time=T0 + i,
                )
    with pytest.raises(
        IngestError, match=r"2 camera topics: /left/image .*/right/image .*--camera-topic"
    ):
        scan_camera_log(path)
    assert len(scan_camera_log(path, camera_topic="/right/image")) == 3
    with pytest.raises(IngestError, match="'/nope' is not in the file"):
        scan_camera_log(path, camera_topic="/nope")
    roles = {t.topic: (t.role, t.message_count) for t in list_topics(path)}
    assert roles == {"/left/image": ("image", 3), "/right/image": ("image", 3)}


# ------------------------------------------------------------------------------------------------
# Real sample files (ROS 2, no images)


def sample_files() -> list[Path]:
    folder = shared("mcap")
    files = sorted(folder.glob("*.mcap"))
    if not files:
        pytest.skip(f"no .mcap files in {folder}")
    return files


def test_sample_files_list_topics_and_have_no_camera():
    for path in sample_files():
        topics = list_topics(path)
        assert topics, path
        for t in topics:
            assert t.schema_encoding == "ros2msg" and t.message_encoding == "cdr"
            assert t.message_count is not None
            if t.schema_name == "nav_msgs/msg/Odometry":
                assert t.role == "pose"
            elif t.schema_name == "tf2_msgs/msg/TFMessage":
                assert t.role == "tf"
            elif t.schema_name != "geometry_msgs/msg/PoseWithCovarianceStamped":
                assert t.role is None
        with pytest.raises(IngestError, match="no camera topic") as exc:
            scan_camera_log(path)
        assert topics[0].topic in str(exc.value)


def test_nav2_odom_is_a_pose_topic():
    path = shared("mcap/evo_nav2_turtlebot.mcap")
    topics = {t.topic: t for t in list_topics(path)}
    assert topics["/odom"].role == "pose" and topics["/odom"].message_count == 2639
    assert topics["/tf"].role == "tf" and topics["/tf_static"].role == "tf"


def test_list_topics_without_summary(tmp_path):
    path = tmp_path / "log.mcap"
    write_camera_log(path, frames(3), stamps(3), poses=random_poses(3), index=False)
    topics = {t.topic: (t.role, t.message_count) for t in list_topics(path)}
    assert topics == {"/camera/image": ("image", 3), "/camera/pose": ("pose", 3)}


# ------------------------------------------------------------------------------------------------
# Damage


def chunked_log(tmp_path, n=16, index=True, compression="zstd", name="log.mcap"):
    imgs = frames(n)
    path = tmp_path / name
    write_camera_log(
        path,
        imgs,
        stamps(n),
        image_format="png",
        compression=compression,
        chunk_size=3000,
        index=index,
        poses=random_poses(n),
    )
    return path, imgs


def chunk_layout(path):
    """((offset, length) of every top-level Chunk record, summary start or file size)."""
    data = path.read_bytes()
    pos, chunks = 8, []
    while pos < len(data) - 8:
        op, length = data[pos], int.from_bytes(data[pos + 1 : pos + 9], "little")
        if op == 0x06:
            chunks.append((pos, 9 + length))
        if op == 0x0F:  # DataEnd: the summary (if any) follows
            return chunks, pos + 9 + length
        pos += 9 + length
    raise AssertionError("no DataEnd record")


def test_truncated_file(tmp_path):
    path, imgs = chunked_log(tmp_path)
    clean = scan_camera_log(path)
    chunks, summary_start = chunk_layout(path)
    data = path.read_bytes()
    ends = {off: off + length for off, length in chunks}
    cuts = [
        chunks[1][0] + 5,
        (chunks[2][0] + ends[chunks[2][0]]) // 2,
        ends[chunks[3][0]],
        summary_start + 3,
        len(data) - 1,
    ]
    for cut in cuts:
        cut_path = tmp_path / f"cut_{cut}.mcap"
        cut_path.write_bytes(data[:cut])
        with pytest.raises(McapDamageError, match=r"truncated.*--salvage") as exc:
            scan_camera_log(cut_path)
        assert str(cut_path) in str(exc.value) and "byte" in str(exc.value)
        log = scan_camera_log(cut_path, salvage=True)
        assert len(log.damage) == 1 and "truncated" in log.damage[0] and not log.indexed
        # Every frame whose chunk is complete before the cut is kept, in order.
        kept = int(sum(ends[o] <= cut for o in clean.frame_offsets))
        assert len(log) == kept and kept < len(imgs) or cut >= summary_start
        np.testing.assert_array_equal(log.log_times_ns, clean.log_times_ns[:kept])
        if kept:
            for p in read_frames(log, 0, kept - 1):
                np.testing.assert_array_equal(p.rgb, imgs[p.index])
        np.testing.assert_array_equal(
            log.pose_times_ns, clean.pose_times_ns[: len(log.pose_times_ns)]
        )
        assert len(list_topics(cut_path)) >= 1


def flip_in_chunk(path, chunk_no, out):
    chunks, _ = chunk_layout(path)
    off, length = chunks[chunk_no]
    data = bytearray(path.read_bytes())
    pos = off + length - length // 3  # inside the chunk's (compressed) data
    data[pos] ^= 0x5A
    out.write_bytes(bytes(data))
    return off


@pytest.mark.parametrize("compression", [None, "zstd", "lz4"])
@pytest.mark.parametrize("index", [True, False])
def test_bit_flipped_chunk(tmp_path, compression, index):
    path, imgs = chunked_log(tmp_path, compression=compression, index=index)
    clean = scan_camera_log(path)
    bad = tmp_path / "bad.mcap"
    off = flip_in_chunk(path, 2, bad)
    with pytest.raises(McapDamageError, match=rf"chunk at byte {off} .*--salvage") as exc:
        scan_camera_log(bad)
    assert str(bad) in str(exc.value)
    if compression is None:
        assert "bad CRC" in str(exc.value)
    log = scan_camera_log(bad, salvage=True)
    assert len(log.damage) == 1 and f"chunk at byte {off}" in log.damage[0]
    assert log.indexed == index
    lost = clean.frame_offsets == off
    assert lost.sum() >= 1
    # Frames before and after the bad chunk survive (the chunk's framing is intact either way).
    np.testing.assert_array_equal(log.log_times_ns, clean.log_times_ns[~lost])
    if index:  # message indexes say what was lost
        assert f"{int(lost.sum())} on /camera/image" in log.damage[0]
    for p in read_frames(log, 0, len(log) - 1):
        np.testing.assert_array_equal(p.rgb, imgs[np.flatnonzero(~lost)[p.index]])


def test_damage_found_by_read_frames(tmp_path):
    path, imgs = chunked_log(tmp_path, compression=None)
    log = scan_camera_log(path)
    off = flip_in_chunk(path, 1, path)  # damaged after the scan, same size
    idx = np.flatnonzero(log.frame_offsets == off)
    with pytest.raises(McapDamageError, match=rf"chunk at byte {off}: bad CRC.*--salvage"):
        list(read_frames(log, 0, len(log) - 1))
    got = list(read_frames(log, 0, len(log) - 1, salvage=True))
    assert [p.index for p in got] == list(range(len(log)))
    for p in got:
        if p.index in idx:
            assert p.rgb is None and "/camera/image at log time" in p.error and "bad CRC" in p.error
        else:
            np.testing.assert_array_equal(p.rgb, imgs[p.index])


@pytest.mark.parametrize("salvage", [False, True])
def test_undecodable_jpeg(tmp_path, salvage):
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from mcap_protobuf.writer import Writer

    good = cv2.imencode(".jpg", frames(1)[0])[1].tobytes()
    path = tmp_path / "bad_jpeg.mcap"
    with open(path, "wb") as f, Writer(f) as w:
        for i, data in enumerate([good, good[: len(good) // 3], good]):
            w.write_message(
                "/camera/image",
                CompressedImage(data=data, format="jpeg"),
                log_time=1000 + i,
                publish_time=1000 + i,
            )
    log = scan_camera_log(path, salvage=salvage)
    assert len(log) == 3 and log.damage == []
    got = list(read_frames(log, 0, 2, salvage=salvage))
    assert got[0].error is None and got[2].error is None
    assert (
        got[1].rgb is None
        and got[1].error
        == f"/camera/image at log time 1001 ns: JPEG does not decode ({len(good) // 3} bytes)"
    )


# ------------------------------------------------------------------------------------------------
# Pose association and pose files


def test_associate_poses_gaps_and_range():
    P = random_poses(4)
    t = np.array([100, 200, 300, 1000], dtype=np.int64)
    q = np.array([50, 100, 150, 250, 300, 600, 1000, 1100], dtype=np.int64)
    got, report = associate_poses(q, t, P, max_gap_ns=150)
    assert report == {
        "frames": 8,
        "exact": 3,
        "interpolated": 2,
        "outside_range": 2,
        "gap_too_large": 1,
        "with_pose": 5,
    }
    assert np.isnan(got[[0, 5, 7]]).all()
    np.testing.assert_array_equal(got[[1, 4, 6]], P[[0, 2, 3]])
    np.testing.assert_allclose(got[2], interpolate_poses([100.0, 200.0], P[:2], [150.0])[0])
    # Exact matches count even across a large gap; with no poses nothing is associated.
    got, report = associate_poses([1000], t, P, max_gap_ns=1)
    assert report["exact"] == 1
    got, report = associate_poses([5, 6], [], np.zeros((0, 4, 4)), max_gap_ns=10)
    assert report["outside_range"] == 2 and np.isnan(got).all()


def test_poses_from_tum_and_kitti(tmp_path):
    n = 5
    P = random_poses(n)
    ts = stamps(n)
    tum = tmp_path / "traj.txt"
    q = Rotation.from_matrix(P[:, :3, :3]).as_quat()
    # Exact decimal stamps (as a recorder writes them): matched to the ns, not via float seconds.
    lines = [
        f"{t // 10**9}.{t % 10**9:09d} " + " ".join(f"{v:.12f}" for v in [*P[i, :3, 3], *q[i]])
        for i, t in enumerate(ts)
    ]
    tum.write_text("# timestamp tx ty tz qx qy qz qw\n" + "\n".join(lines) + "\n")
    query = np.concatenate([ts, ts[:-1] + DT // 2, [ts[-1] + 1]])
    got, report = poses_from_file(tum, query, fmt="tum", max_gap_ns=DT)
    assert report == {
        "frames": 2 * n,
        "exact": n,
        "interpolated": n - 1,
        "outside_range": 1,
        "gap_too_large": 0,
        "with_pose": 2 * n - 1,
    }
    np.testing.assert_allclose(got[:n], P, atol=1e-9)
    assert np.isnan(got[-1]).all()
    float_tum = tmp_path / "float.txt"
    write_tum(float_tum, ts / 1e9, P)  # float seconds: stamps move by < 1 us, poses still found
    got, report = poses_from_file(float_tum, ts[1:-1], fmt="tum", max_gap_ns=DT + 1000)
    assert report["with_pose"] == n - 2
    np.testing.assert_allclose(got[:, :3, 3], P[1:-1, :3, 3], atol=1e-3)
    kitti = tmp_path / "poses.txt"
    write_kitti_poses(kitti, P)
    got, report = poses_from_file(kitti, ts, fmt="kitti")
    np.testing.assert_allclose(got, P, atol=1e-6)
    with pytest.raises(
        IngestError, match=r"poses.txt: KITTI pose file has 5 poses but the camera log has 4 frames"
    ):
        poses_from_file(kitti, ts[:4], fmt="kitti")


@pytest.mark.parametrize("compression", ["zstd", "lz4"])
def test_corrupt_compressed_stream(tmp_path, compression):
    path, imgs = chunked_log(tmp_path, compression=compression)
    clean = scan_camera_log(path)
    chunks, _ = chunk_layout(path)
    off = chunks[1][0]
    data = bytearray(path.read_bytes())
    data_start = off + 9 + 8 + 8 + 8 + 4 + 4 + len(compression) + 8
    data[data_start : data_start + 4] = (
        b"\x00\x00\x00\x00"  # the frame magic: not a zstd/lz4 stream
    )
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    with pytest.raises(
        McapDamageError, match=rf"chunk at byte {off} .*{compression} data does not decompress"
    ):
        scan_camera_log(bad)
    log = scan_camera_log(bad, salvage=True)
    np.testing.assert_array_equal(log.log_times_ns, clean.log_times_ns[clean.frame_offsets != off])


def test_message_that_does_not_parse(tmp_path):
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from mcap.writer import Writer as McapWriter
    from mcap_protobuf.schema import register_schema

    png = cv2.imencode(".png", frames(1)[0])[1].tobytes()
    path = tmp_path / "garbage.mcap"
    w = McapWriter(str(path))
    w.start()
    channel = w.register_channel("/camera/image", "protobuf", register_schema(w, CompressedImage))
    for i, data in enumerate(
        [
            CompressedImage(data=png, format="png").SerializeToString(),
            b"\xff\xff\xff\xff",
            CompressedImage(data=png, format="png").SerializeToString(),
        ]
    ):
        w.add_message(channel, log_time=5000 + i, data=data, publish_time=5000 + i)
    w.finish()
    with pytest.raises(
        McapDamageError,
        match=r"message on /camera/image at log time 5001 ns .*does not parse.*--salvage",
    ):
        scan_camera_log(path)
    log = scan_camera_log(path, salvage=True)
    np.testing.assert_array_equal(log.log_times_ns, [5000, 5002])
    assert len(log.damage) == 1 and "log time 5001 ns" in log.damage[0]
    assert all(p.error is None for p in read_frames(log, 0, 1))
