"""The robot-recording factory (tests/robot_bags.py) writes what ``ros2 bag record`` writes.

Checked with readers that know ROS (rosbags, mcap_ros2), not with the project's own ingest.
"""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("rosbags", reason="rosbags (PyPI) reads and converts the test bags")

import cv2  # noqa: E402
import robot_bags as rb  # noqa: E402
import yaml  # noqa: E402
from mcap.reader import make_reader  # noqa: E402
from rosbags.highlevel import AnyReader  # noqa: E402
from rosbags.rosbag2 import Reader, ReaderError  # noqa: E402
from scipy.spatial.transform import Rotation, Slerp  # noqa: E402

SIZE = (64, 40)
TOPICS = {
    "/tf_static": "tf2_msgs/msg/TFMessage",
    "/tf": "tf2_msgs/msg/TFMessage",
    "/odom": "nav_msgs/msg/Odometry",
    "/camera/camera_info": "sensor_msgs/msg/CameraInfo",
    "/camera/image_raw/compressed": "sensor_msgs/msg/CompressedImage",
}


@pytest.fixture(scope="module")
def bag(tmp_path_factory):
    """The default recording, smaller: plumb_bob lens, JPEG, two splits."""
    return rb.write_robot_bag(tmp_path_factory.mktemp("bags"), frames=8, size=SIZE)


@pytest.fixture(scope="module")
def decoded(bag):
    """topic -> [(log time, message)] read back with rosbags."""
    out = {t: [] for t in TOPICS}
    with AnyReader([bag.path]) as reader:
        for conn, t, raw in reader.messages():
            out[conn.topic].append((t, reader.deserialize(raw, conn.msgtype)))
    return out


def _matrix(transform) -> np.ndarray:
    q, t = transform.rotation, transform.translation
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
    T[:3, 3] = t.x, t.y, t.z
    return T


def _stamp(header) -> int:
    return header.stamp.sec * 1_000_000_000 + header.stamp.nanosec


def _static_tree(decoded) -> dict[str, tuple[str, np.ndarray]]:
    """child -> (parent, T_parent_child) from /tf_static."""
    [(_, msg)] = decoded["/tf_static"]
    return {tf.child_frame_id: (tf.header.frame_id, _matrix(tf.transform)) for tf in msg.transforms}


def _to_root(tree, frame) -> tuple[str, np.ndarray]:
    T = np.eye(4)
    while frame in tree:
        frame, T_parent_child = tree[frame]
        T = T_parent_child @ T
    return frame, T


def test_folder_and_metadata_are_rosbag2(bag):
    assert bag.path.name == "drive" and sorted(p.name for p in bag.path.iterdir()) == [
        "drive_0.mcap",
        "drive_1.mcap",
        "metadata.yaml",
    ]
    meta = yaml.safe_load((bag.path / "metadata.yaml").read_text())
    info = meta["rosbag2_bagfile_information"]
    assert info["version"] == 5 and info["storage_identifier"] == "mcap"
    assert info["relative_file_paths"] == ["drive_0.mcap", "drive_1.mcap"]
    assert info["compression_format"] == "" and info["compression_mode"] == ""
    topics = {t["topic_metadata"]["name"]: t for t in info["topics_with_message_count"]}
    assert {n: t["topic_metadata"]["type"] for n, t in topics.items()} == TOPICS
    assert all(t["topic_metadata"]["serialization_format"] == "cdr" for t in topics.values())
    assert {n: t["message_count"] for n, t in topics.items()} == bag.counts
    assert "durability: 1" in topics["/tf_static"]["topic_metadata"]["offered_qos_profiles"]
    times = []
    for entry, path in zip(info["files"], bag.files, strict=True):
        with open(path, "rb") as f:
            t = [m.log_time for _, _, m in make_reader(f).iter_messages()]
        assert entry["path"] == path.name and entry["message_count"] == len(t)
        assert entry["starting_time"]["nanoseconds_since_epoch"] == min(t)
        assert entry["duration"]["nanoseconds"] == max(t) - min(t)
        times += t
    assert info["message_count"] == len(times) == sum(bag.counts.values())
    assert info["starting_time"]["nanoseconds_since_epoch"] == min(times)
    assert info["duration"]["nanoseconds"] == max(times) - min(times)


def test_rosbag2_reader_reads_every_message(bag, decoded):
    n = len(bag.stamps_ns)
    assert bag.counts == {"/tf_static": 1, "/tf": len(bag.tf_stamps_ns),
                          "/odom": len(bag.tf_stamps_ns), "/camera/camera_info": n,
                          "/camera/image_raw/compressed": n}  # fmt: skip
    with Reader(bag.path) as reader:
        assert {c.topic: c.msgtype for c in reader.connections} == TOPICS
        assert {c.topic: c.msgcount for c in reader.connections} == bag.counts
        assert sum(1 for _ in reader.messages()) == reader.message_count
    assert {t: len(m) for t, m in decoded.items()} == bag.counts
    assert len(bag.tf_stamps_ns) >= 5 * (n - 1)  # 50 Hz against 10 Hz


def test_splits_follow_rosbag2_storage_mcap(bag):
    from mcap_ros2.decoder import DecoderFactory

    spans = []
    for k, path in enumerate(bag.files):
        with open(path, "rb") as f:
            reader = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
            assert reader.get_header().profile == "ros2"
            summary = reader.get_summary()
            assert summary.statistics is not None and summary.chunk_indexes
            # Every split declares every topic, as ros2 bag creates them all in each new file.
            assert {c.topic for c in summary.channels.values()} == set(TOPICS)
            for ch in summary.channels.values():
                schema = summary.schemas[ch.schema_id]
                assert ch.message_encoding == "cdr" and schema.encoding == "ros2msg"
                assert schema.name == TOPICS[ch.topic]
                assert schema.data.decode() == rb.msgdef(schema.name)
                assert ch.metadata["offered_qos_profiles"].startswith("- history: 3")
            msgs = [(c.topic, m.log_time) for _, c, m, _ in reader.iter_decoded_messages(
                log_time_order=False)]  # fmt: skip
        times = [t for _, t in msgs]
        assert times == sorted(times)  # written in log-time order
        assert ("/tf_static" in {topic for topic, _ in msgs}) == (k == 0)
        spans.append((times[0], times[-1]))
    assert spans[0][1] < spans[1][0]


def test_msgdef_is_concatenated_like_ros2_bag():
    text = rb.msgdef("nav_msgs/msg/Odometry")
    sections = text.split("\n" + "=" * 80 + "\n")
    assert sections[0].startswith("std_msgs/Header header\n")
    names = [s.split("\n", 1)[0] for s in sections[1:]]
    assert names == ["MSG: geometry_msgs/PoseWithCovariance", "MSG: geometry_msgs/Pose",
                     "MSG: geometry_msgs/Point", "MSG: geometry_msgs/Quaternion",
                     "MSG: geometry_msgs/TwistWithCovariance", "MSG: geometry_msgs/Twist",
                     "MSG: geometry_msgs/Vector3", "MSG: std_msgs/Header",
                     "MSG: builtin_interfaces/Time"]  # fmt: skip


def test_ros1_and_sqlite3_conversions_agree(bag, tmp_path):
    ros1 = rb.to_ros1_bag(bag.path, tmp_path / "drive.bag")
    db3 = rb.to_sqlite3(bag.path, tmp_path / "drive_db3")
    assert ros1.is_file() and sorted(p.suffix for p in db3.iterdir()) == [".db3", ".yaml"]
    src = rb.bag_index(bag.path)
    assert len(src) == sum(bag.counts.values())
    for path in (ros1, db3):  # same topics, types, counts and times (ties in another order)
        assert sorted(rb.bag_index(path)) == sorted(src)
    with AnyReader([ros1]) as reader:  # ROS 1 types as Noetic has them
        conn = next(c for c in reader.connections if c.topic == "/camera/camera_info")
        assert conn.ext.latching == 0
        _, t, raw = next(reader.messages(connections=[conn]))
        info = reader.deserialize(raw, conn.msgtype)
        assert np.allclose(info.K, [*bag.K[:1], 0, bag.K[2], 0, bag.K[1], bag.K[3], 0, 0, 1])
        assert tuple(info.D) == bag.coeffs and info.header.seq == 0
        static = next(c for c in reader.connections if c.topic == "/tf_static")
        assert static.ext.latching == 1  # from the transient-local QoS


def test_tf_and_odom_give_the_camera_poses(bag, decoded):
    tree = _static_tree(decoded)
    assert tree["camera_link"][0] == "base_link"
    assert tree["camera_optical_frame"][0] == "camera_link"
    root, T_base_optical = _to_root(tree, "camera_optical_frame")
    assert root == "base_link"
    assert np.abs(T_base_optical - bag.T_base_optical).max() < 1e-12
    # The mount: 1.2 m ahead, 0.5 m up, looking forward and 8 degrees down; optical x = -y.
    R = T_base_optical[:3, :3]
    assert np.allclose(T_base_optical[:3, 3], [1.2, 0.0, 0.5])
    assert np.allclose(R[:, 2], [np.cos(np.radians(8)), 0, -np.sin(np.radians(8))])
    assert np.allclose(R[:, 0], [0, -1, 0])

    odom_t = np.array([_stamp(m.header) for _, m in decoded["/odom"]])
    assert [t for t, _ in decoded["/odom"]] == odom_t.tolist()  # header stamp = log time
    odom = np.stack([_matrix(_pose_as_transform(m.pose.pose)) for _, m in decoded["/odom"]])
    tf = np.stack([_matrix(m.transforms[0].transform) for _, m in decoded["/tf"]])
    assert {(m.header.frame_id, m.child_frame_id) for _, m in decoded["/odom"]} == {
        ("odom", "base_link")
    }
    truth = bag.motion.base_poses(odom_t)
    assert np.abs(odom - truth).max() < 1e-9 and np.abs(tf - truth).max() < 1e-9
    exact = bag.motion.base_poses(bag.stamps_ns) @ T_base_optical
    assert np.abs(exact - bag.camera_poses).max() < 1e-9
    assert np.abs(bag.base_poses @ bag.T_base_optical - bag.camera_poses).max() < 1e-12

    # /tf is 3 ms off the images: interpolating it gives the camera poses to a millimetre,
    # the nearest sample only to centimetres.
    assert not set(odom_t) & set(bag.stamps_ns.tolist())
    slerp = Slerp(odom_t - odom_t[0], Rotation.from_matrix(odom[:, :3, :3]))
    at = bag.stamps_ns - odom_t[0]
    interp = np.tile(np.eye(4), (len(at), 1, 1))
    interp[:, :3, :3] = slerp(at).as_matrix()
    for i in range(3):
        interp[:, i, 3] = np.interp(at, odom_t - odom_t[0], odom[:, i, 3])
    cams = interp @ T_base_optical
    assert np.abs(cams[:, :3, 3] - bag.camera_poses[:, :3, 3]).max() < 1e-3
    nearest = odom[np.abs(odom_t[None] - bag.stamps_ns[:, None]).argmin(1)] @ T_base_optical
    assert np.abs(nearest[:, :3, 3] - bag.camera_poses[:, :3, 3]).max() > 0.02

    # The drive: ~1.5 m per image, a left turn, so the camera's and base's steps differ.
    steps = np.linalg.norm(np.diff(bag.base_poses[:, :3, 3], axis=0), axis=1)
    assert np.allclose(steps, 1.5, atol=1e-3)
    yaw = np.arctan2(bag.base_poses[:, 1, 0], bag.base_poses[:, 0, 0])
    assert yaw[0] == 0.0 and yaw[-1] > 0.1
    rel_base = np.linalg.inv(bag.base_poses[:-1]) @ bag.base_poses[1:]
    rel_cam = np.linalg.inv(bag.camera_poses[:-1]) @ bag.camera_poses[1:]
    lever = np.linalg.norm(R @ rel_cam[:, :3, 3].T - rel_base[:, :3, 3].T, axis=0)
    assert lever[0] < 1e-9 and lever.max() > 0.02  # (R_rel - I) @ mount: only in the turn


def _pose_as_transform(pose):
    from types import SimpleNamespace

    return SimpleNamespace(translation=pose.position, rotation=pose.orientation)


def test_camera_messages(bag, decoded):
    images, infos = decoded["/camera/image_raw/compressed"], decoded["/camera/camera_info"]
    assert [t for t, _ in images] == [t for t, _ in infos] == bag.stamps_ns.tolist()
    fx, fy, cx, cy = bag.K
    for (t, img), (_, info), frame in zip(images, infos, bag.frames, strict=True):
        assert _stamp(img.header) == _stamp(info.header) == t
        assert img.header.frame_id == info.header.frame_id == "camera_optical_frame"
        assert img.format == "jpeg" and bytes(img.data[:2]) == b"\xff\xd8"
        rgb = cv2.imdecode(np.asarray(img.data), cv2.IMREAD_COLOR)[..., ::-1]
        assert np.array_equal(rgb, frame)
        assert (info.width, info.height) == SIZE == bag.size
        assert info.distortion_model == "plumb_bob" and tuple(info.d) == bag.coeffs
        assert np.array_equal(info.k, [fx, 0, cx, 0, fy, cy, 0, 0, 1])
        assert np.array_equal(info.r, np.eye(3).ravel())
        assert np.array_equal(info.p, [fx, 0, cx, 0, 0, fy, cy, 0, 0, 0, 1, 0])


def _centre_and_edge(bag) -> tuple[float, float]:
    """Mean |distorted - pinhole| within 0.15 (normalised radius) of the principal point and
    beyond 0.7."""
    W, H = bag.size
    fx, fy, cx, cy = bag.K
    v, u = np.mgrid[0:H, 0:W]
    r = np.hypot((u - cx) / fx, (v - cy) / fy)
    diff = np.abs(bag.frames.astype(float) - bag.pinhole_frames.astype(float)).mean(axis=(0, 3))
    return diff[r < 0.15].mean(), diff[r > 0.7].mean()


def test_distorted_frames_match_the_pinhole_views_where_the_lens_does_not_bend(bag):
    assert bag.frames.shape == bag.pinhole_frames.shape == (8, SIZE[1], SIZE[0], 3)
    centre, edge = _centre_and_edge(bag)
    assert centre < 6 and edge > 3 * centre
    assert bag.undistort_error_px < 1e-6


@pytest.mark.parametrize(
    "model, coeffs",
    [("plumb_bob", (-0.28, 0.07, 0.001, -0.002, 0.01)),
     ("rational_polynomial", (-0.3, 0.08, 0.001, -0.001, 0.0, 0.02, 0.0, 0.0))],
)  # fmt: skip
def test_lens_model_matches_opencv(model, coeffs):
    rng = np.random.default_rng(0)
    K = np.array([[96.0, 0, 81.0], [0, 95.0, 46.0], [0, 0, 1]])
    xy = rng.uniform(-1.1, 1.1, (200, 2))
    ref, _ = cv2.projectPoints(np.c_[xy, np.ones(200)], np.zeros(3), np.zeros(3), K,
                               np.array(coeffs))  # fmt: skip
    xd, yd = rb._distort(model, coeffs, xy[:, 0], xy[:, 1])
    assert np.abs(np.c_[xd * 96 + 81, yd * 95 + 46] - ref.reshape(-1, 2)).max() < 1e-9
    back, err = rb._undistort(model, coeffs, K, ref.reshape(-1, 2))
    assert err < 1e-8 and np.abs(back - xy).max() < 1e-9


def test_fisheye_model_matches_opencv():
    coeffs = (0.05, -0.02, 0.01, 0.0)
    K = np.array([[96.0, 0, 81.0], [0, 95.0, 46.0], [0, 0, 1]])
    xy = np.random.default_rng(1).uniform(-1.2, 1.2, (200, 2))
    ref = cv2.fisheye.distortPoints(xy.reshape(-1, 1, 2), K, np.array(coeffs)).reshape(-1, 2)
    xd, yd = rb._distort("equidistant", coeffs, xy[:, 0], xy[:, 1])
    assert np.abs(np.c_[xd * 96 + 81, yd * 95 + 46] - ref).max() < 1e-9
    back, err = rb._undistort("equidistant", coeffs, K, ref)
    assert err < 1e-8 and np.abs(back - xy).max() < 1e-9


def test_pinhole_png_bag_and_broken_tf(tmp_path):
    bag = rb.write_robot_bag(tmp_path, frames=4, size=SIZE, distortion=None, image_format="png",
                             broken_tf=True, splits=1, name="flat",
                             receive_delay_ns=2_000_000)  # fmt: skip
    assert [p.name for p in bag.files] == ["flat_0.mcap"]
    with AnyReader([bag.path]) as reader:  # received 2 ms after the stamp
        late = {t - _stamp(reader.deserialize(raw, c.msgtype).header) for c, t, raw in
                reader.messages() if "TFMessage" not in c.msgtype}  # fmt: skip
    assert late == {2_000_000}
    assert np.array_equal(bag.frames, bag.pinhole_frames)  # lossless, no lens
    with AnyReader([bag.path]) as reader:
        msgs = {c.topic: reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages()}
    info, img = msgs["/camera/camera_info"], msgs["/camera/image_raw/compressed"]
    assert info.distortion_model == "plumb_bob" and tuple(info.d) == (0.0,) * 5
    assert img.format == "png" and bytes(img.data[:4]) == b"\x89PNG"
    tree = _static_tree({"/tf_static": [(0, msgs["/tf_static"])]})
    root, _ = _to_root(tree, "camera_optical_frame")
    assert root == "base_footprint"  # not linked to odom by anything
    assert msgs["/tf"].transforms[0].child_frame_id == "base_link"


def test_unknown_distortion_model(tmp_path):
    bag = rb.write_robot_bag(tmp_path, frames=2, size=SIZE, splits=1,
                             distortion=("kannala_brandt", (0.05, -0.02, 0.01, 0.0)))  # fmt: skip
    with AnyReader([bag.path]) as reader:
        conn = next(c for c in reader.connections if c.topic == bag.info_topic)
        _, _, raw = next(reader.messages(connections=[conn]))
        info = reader.deserialize(raw, conn.msgtype)
    assert info.distortion_model == "kannala_brandt" and len(info.d) == 4
    centre, edge = _centre_and_edge(bag)
    assert edge > 3 * centre
    with pytest.raises(ValueError, match="cannot render"):
        rb.write_robot_bag(tmp_path, frames=2, size=SIZE, distortion=("pinhole_fancy", (0.1,)))


def test_damaged_bags(bag, tmp_path):
    import shutil

    from mcap.stream_reader import CRCValidationError

    def copy(name):
        return shutil.copytree(bag.path, tmp_path / name)

    no_meta = copy("no_meta")
    rb.drop_metadata(no_meta)
    with pytest.raises(FileNotFoundError, match="^Expected metadata file .* does not exist"):
        Reader(no_meta)

    no_split = copy("no_split")
    rb.drop_split(no_split, 1)
    with pytest.raises(ReaderError, match="missing"):
        Reader(no_split).open()

    bad = copy("bad_crc")
    path, _ = rb.corrupt_split(bad, 1)
    with open(path, "rb") as f:  # silently garbled without CRC checks...
        assert sum(1 for _ in make_reader(f).iter_messages()) > 0
    with open(path, "rb") as f, pytest.raises(CRCValidationError, match="crc validation failed"):
        list(make_reader(f, validate_crcs=True).iter_messages())
    with Reader(bad) as reader, pytest.raises(ReaderError, match="checksum"):  # ...not here
        list(reader.messages())
