"""ingest.tf: camera poses from a ROS TF tree (/tf + /tf_static), on a synthetic robot with an
analytic answer and on a real recording (the shared Gazebo turtlebot MCAP)."""

from __future__ import annotations

import pickle
from dataclasses import dataclass, field
from types import SimpleNamespace

import numpy as np
import pytest
from factories import SHARED_DATA, shared
from scipy.spatial.transform import Rotation

from ingest.errors import IngestError
from ingest.mcap.poses import R_BODY_OPTICAL
from ingest.tf import TfCollector, TfTree, TfTreeError, transforms_of

TURTLEBOT = SHARED_DATA / "mcap" / "evo_nav2_turtlebot.mcap"

# --------------------------------------------------------------------------------------------------
# Messages as the mcap_ros2 decoder gives them (attribute objects)


def _transform(stamp_ns, parent, child, t, q):
    """A geometry_msgs/TransformStamped; ``q`` in ROS order (x, y, z, w)."""
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    return SimpleNamespace(
        header=SimpleNamespace(stamp=SimpleNamespace(sec=sec, nanosec=nanosec), frame_id=parent),
        child_frame_id=child,
        transform=SimpleNamespace(
            translation=SimpleNamespace(x=t[0], y=t[1], z=t[2]),
            rotation=SimpleNamespace(x=q[0], y=q[1], z=q[2], w=q[3]),
        ),
    )


def _msg(*transforms):
    return SimpleNamespace(transforms=list(transforms))


def _T(R, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def _quat(R) -> np.ndarray:
    return Rotation.from_matrix(R).as_quat()  # scipy's order is ROS's: x, y, z, w


def _tree(transforms, static_transforms=(), where="synthetic.mcap") -> TfTree:
    col = TfCollector()
    col.add(_msg(*static_transforms), static=True)
    col.add(_msg(*transforms), static=False)
    return col.tree(where)


# --------------------------------------------------------------------------------------------------
# A synthetic robot: odom -> base_link at 50 Hz on a climbing circle, a camera on a static chain

T0_NS = 1_700_000_000 * 1_000_000_000  # stamps since 1970: float64 seconds would lose the ns
PERIOD_NS = 20_000_000  # 50 Hz
SPEED, YAW_RATE, CLIMB = 2.0, 0.3, 0.1  # m/s, rad/s, m/s
RADIUS = SPEED / YAW_RATE
PITCH_DOWN = np.deg2rad(10.0)
# base_link -> camera_link: 1.2 m ahead, 0.5 m up, pitched 10 degrees down (REP 103 body axes:
# x forward, y left, z up, so nose-down is a positive rotation about y)
T_BASE_CAM = _T(Rotation.from_euler("y", PITCH_DOWN).as_matrix(), [1.2, 0.0, 0.5])
T_CAM_OPT = _T(R_BODY_OPTICAL, [0.0, 0.0, 0.0])  # camera_link -> camera_optical_frame
T_BASE_WHEEL = _T(Rotation.from_euler("x", -np.pi / 2).as_matrix(), [0.0, 0.15, 0.03])


def _yaw(stamp_ns):
    return 0.4 + YAW_RATE * (np.asarray(stamp_ns, dtype=np.int64) - T0_NS) / 1e9


def _position(stamp_ns):
    """On a circle, driving along body x, climbing: d/dt = (v cos yaw, v sin yaw, climb)."""
    yaw = _yaw(stamp_ns)
    s = (np.asarray(stamp_ns, dtype=np.int64) - T0_NS) / 1e9
    return np.stack([RADIUS * np.sin(yaw), -RADIUS * np.cos(yaw), CLIMB * s], axis=-1)


def _base_pose(stamp_ns, position=None):
    """T_odom_base_link (N, 4, 4) at the stamps: Rz(yaw) and the position given (default the
    circle's)."""
    stamp_ns = np.atleast_1d(stamp_ns)
    P = np.tile(np.eye(4), (len(stamp_ns), 1, 1))
    P[:, :3, :3] = Rotation.from_euler("z", _yaw(stamp_ns)[:, None]).as_matrix()
    P[:, :3, 3] = _position(stamp_ns) if position is None else position
    return P


def _robot(sample_stamps, *, with_wheel=False, slash="") -> TfTree:
    """The synthetic tree: static base_link -> camera_link -> camera_optical_frame, dynamic
    odom -> base_link at ``sample_stamps`` (and base_link -> left_wheel when asked)."""
    P = _base_pose(sample_stamps)
    dynamic = [
        _transform(s, slash + "odom", slash + "base_link", T[:3, 3], _quat(T[:3, :3]))
        for s, T in zip(sample_stamps, P, strict=True)
    ]
    if with_wheel:
        dynamic += [
            _transform(
                s, "base_link", "left_wheel", T_BASE_WHEEL[:3, 3], _quat(T_BASE_WHEEL[:3, :3])
            )
            for s in sample_stamps
        ]
    static = [
        # quaternion scaled by 2: transforms_of normalises it
        _transform(
            0, slash + "base_link", "camera_link", T_BASE_CAM[:3, 3], 2 * _quat(T_BASE_CAM[:3, :3])
        ),
        _transform(0, "camera_link", "camera_optical_frame", [0, 0, 0], _quat(R_BODY_OPTICAL)),
    ]
    return _tree(dynamic, static)


SAMPLES_NS = T0_NS + PERIOD_NS * np.arange(501)  # 10 s


def test_poses_between_samples_equal_the_analytic_camera_pose():
    tree = _robot(SAMPLES_NS)
    rng = np.random.default_rng(0)
    # 20000 stamps anywhere strictly inside, plus the samples themselves
    stamps = np.sort(
        np.concatenate([rng.integers(SAMPLES_NS[0] + 1, SAMPLES_NS[-1], 20000), SAMPLES_NS[::7]])
    )
    poses, report = tree.poses_at("odom", "camera_optical_frame", stamps, max_gap_ns=25_000_000)
    assert report["frames"] == report["with_pose"] == len(stamps)
    assert report["outside_range"] == report["gap_too_large"] == 0
    assert report["path"] == "odom -> base_link -> camera_link -> camera_optical_frame"

    # The interpolation rule: rotation slerped, which for a constant-rate yaw is the exact
    # Rz(yaw(t)); translation linear between the bracketing samples (the chord of the circle)
    k = np.minimum(np.searchsorted(SAMPLES_NS, stamps, side="right") - 1, len(SAMPLES_NS) - 2)
    a = ((stamps - SAMPLES_NS[k]) / PERIOD_NS)[:, None]
    chord = (1 - a) * _position(SAMPLES_NS[k]) + a * _position(SAMPLES_NS[k + 1])
    expected = _base_pose(stamps, chord) @ T_BASE_CAM @ T_CAM_OPT
    assert np.abs(poses - expected).max() < 1e-9

    # Against the true circle the only error is the chord's sagitta, R (w dt)^2 / 8 = 30 um
    true = _base_pose(stamps) @ T_BASE_CAM @ T_CAM_OPT
    sagitta = RADIUS * (YAW_RATE * PERIOD_NS / 1e9) ** 2 / 8
    err = np.linalg.norm(poses[:, :3, 3] - true[:, :3, 3], axis=1)
    assert err.max() <= sagitta * 1.0001 and err.max() > sagitta / 2
    assert np.abs(poses[:, :3, :3] - true[:, :3, :3]).max() < 1e-9

    # KITTI camera axes: the optical z (forward) axis points 10 degrees below the horizon,
    # the optical x (right) axis stays horizontal, y (down) points mostly down
    R = poses[:, :3, :3]
    assert np.allclose(R[:, 2, 2], -np.sin(PITCH_DOWN), atol=1e-12)
    assert np.allclose(R[:, 2, 0], 0.0, atol=1e-12)
    assert np.allclose(R[:, 2, 1], -np.cos(PITCH_DOWN), atol=1e-12)


def test_stamps_outside_the_samples_or_across_a_gap_are_nan_and_counted():
    cut = (SAMPLES_NS > T0_NS + 6_000_000_000) & (SAMPLES_NS < T0_NS + 6_500_000_000)
    tree = _robot(SAMPLES_NS[~cut])  # a 0.52 s hole in odom -> base_link
    stamps = np.array(
        [
            SAMPLES_NS[0] - 1,  # before the first sample
            SAMPLES_NS[0],
            T0_NS + 3_010_000_000,
            T0_NS + 6_200_000_000,  # in the hole
            T0_NS + 6_400_000_000,  # in the hole
            SAMPLES_NS[-1],
            SAMPLES_NS[-1] + 1,  # after the last
            SAMPLES_NS[-1] + 10**9,
        ]
    )
    poses, report = tree.poses_at("odom", "camera_optical_frame", stamps, max_gap_ns=100_000_000)
    dropped = np.isnan(poses).any(axis=(1, 2))
    assert dropped.tolist() == [True, False, False, True, True, False, True, True]
    assert np.isnan(poses[dropped]).all()
    assert report["frames"] == 8 and report["with_pose"] == 3
    assert report["outside_range"] == 3 and report["gap_too_large"] == 2
    assert report["dropped_by"] == {"odom -> base_link": 5}
    # a longer allowed gap bridges the hole
    _, report = tree.poses_at("odom", "camera_optical_frame", stamps, max_gap_ns=600_000_000)
    assert report["with_pose"] == 5 and report["gap_too_large"] == 0
    # the static chain alone needs no samples at any stamp
    poses, report = tree.poses_at("base_link", "camera_optical_frame", stamps)
    assert report["with_pose"] == 8
    assert np.allclose(poses, T_BASE_CAM @ T_CAM_OPT, atol=1e-12)


def test_static_transform_of_a_static_chain_only():
    tree = _robot(SAMPLES_NS[:10])
    M = tree.static_transform("base_link", "camera_optical_frame")
    assert np.abs(M - T_BASE_CAM @ T_CAM_OPT).max() < 1e-12
    # REP 103: the optical frame's z (forward) is camera_link's x (forward), its x (right) is
    # camera_link's -y (left), its y (down) is camera_link's -z (up)
    assert np.allclose(tree.static_transform("camera_link", "camera_optical_frame")[:3, :3], R_BODY_OPTICAL, atol=1e-12)  # fmt: skip
    assert np.allclose(tree.static_transform("camera_optical_frame", "base_link"), np.linalg.inv(M))
    assert tree.static_transform("odom", "camera_optical_frame") is None
    assert np.array_equal(tree.static_transform("camera_link", "camera_link"), np.eye(4))


def test_a_path_through_the_common_ancestor_goes_up_by_inverses():
    tree = _robot(SAMPLES_NS, with_wheel=True)
    steps = tree.path("camera_link", "left_wheel")
    assert [(s.edge.parent, s.edge.child, s.inverse) for s in steps] == [
        ("base_link", "camera_link", True),
        ("base_link", "left_wheel", False),
    ]
    stamps = SAMPLES_NS[5:50] + 3_000_000
    poses, report = tree.poses_at("camera_link", "left_wheel", stamps)
    assert report["path"] == "camera_link <- base_link -> left_wheel"
    assert report["with_pose"] == len(stamps)
    assert np.abs(poses - np.linalg.inv(T_BASE_CAM) @ T_BASE_WHEEL).max() < 1e-12
    # world is the default root; odom -> base_link -> left_wheel
    poses, report = tree.poses_at(None, "left_wheel", stamps)
    assert report["path"] == "odom -> base_link -> left_wheel"


def test_the_ros1_form_with_leading_slashes_and_seq():
    """rosbags' typestore gives dataclasses; ROS 1 headers carry ``seq`` and tf wrote "/frame"."""

    @dataclass
    class Time:
        sec: int
        nanosec: int

    @dataclass
    class Header:
        seq: int
        stamp: Time
        frame_id: str

    @dataclass
    class Vector3:
        x: float
        y: float
        z: float

    @dataclass
    class Quaternion:
        x: float
        y: float
        z: float
        w: float

    @dataclass
    class Transform:
        translation: Vector3
        rotation: Quaternion

    @dataclass
    class TransformStamped:
        header: Header
        child_frame_id: str
        transform: Transform

    @dataclass
    class TFMessage:
        transforms: list = field(default_factory=list)

    msg = TFMessage(
        [
            TransformStamped(
                Header(7, Time(12, 500), "/odom"),
                "/base_link",
                Transform(Vector3(1.0, 2.0, 3.0), Quaternion(0.0, 0.0, np.sin(0.25), np.cos(0.25))),
            )
        ]
    )
    (s,) = transforms_of(msg, static=False)
    assert (s.stamp_ns, s.parent, s.child, s.static) == (12_000_000_500, "odom", "base_link", False)
    assert np.allclose(s.T, _T(Rotation.from_euler("z", 0.5).as_matrix(), [1, 2, 3]))
    tree = TfTree.from_samples([s], "ros1.bag")
    assert tree.frames == ["base_link", "odom"]
    # names asked for lose their slash too
    poses, _ = tree.poses_at("/odom", "/base_link", [12_000_000_500])
    assert np.allclose(poses[0], s.T)
    # the whole synthetic robot published with slashes is the same tree
    assert _robot(SAMPLES_NS[:3], slash="/").frames == _robot(SAMPLES_NS[:3]).frames


def test_bad_quaternions_are_skipped_and_counted():
    q = _quat(np.eye(3))
    msg = _msg(
        _transform(1, "odom", "base_link", [0, 0, 0], [0, 0, 0, 0]),
        _transform(2, "odom", "base_link", [0, 0, 0], [np.nan, 0, 0, 1]),
        _transform(3, "odom", "base_link", [np.inf, 0, 0], q),
        _transform(4, "odom", "odom", [0, 0, 0], q),
        _transform(5, "", "base_link", [0, 0, 0], q),
        _transform(6, "odom", "base_link", [1, 0, 0], [0, 0, 0, 3.0]),
    )
    skipped = {}
    samples = transforms_of(msg, static=False, skipped=skipped)
    assert [s.stamp_ns for s in samples] == [6]
    assert np.array_equal(samples[0].T, _T(np.eye(3), [1, 0, 0]))  # normalised
    assert skipped == {
        "bad_quaternion": 2,
        "non_finite_translation": 1,
        "self_transform": 1,
        "empty_frame_id": 1,
    }
    col = TfCollector()
    assert col.add(msg, static=False) == 1
    assert col.skipped == skipped
    tree = col.tree("x.mcap")
    assert tree.skipped == skipped and "2 bad_quaternion" in tree.describe()


def test_static_keeps_the_last_dynamic_keeps_the_first_at_a_stamp():
    q = _quat(np.eye(3))
    static = [
        _transform(0, "base_link", "camera_link", [1, 0, 0], q),
        _transform(0, "base_link", "camera_link", [2, 0, 0], q),  # a later republish wins
    ]
    dynamic = [  # out of order, with two samples at stamp 20
        _transform(30, "odom", "base_link", [3, 0, 0], q),
        _transform(20, "odom", "base_link", [2, 0, 0], q),
        _transform(10, "odom", "base_link", [1, 0, 0], q),
        _transform(20, "odom", "base_link", [99, 0, 0], q),
    ]
    tree = _tree(dynamic, static)
    assert tree.static_transform("base_link", "camera_link")[0, 3] == 2.0
    (edge,) = [e for e in tree.edges if e.child == "base_link"]
    assert edge.stamps_ns.tolist() == [10, 20, 30]
    assert edge.T[:, 0, 3].tolist() == [1.0, 2.0, 3.0]
    poses, _ = tree.poses_at("odom", "base_link", [10, 15, 20, 25, 30], max_gap_ns=10)
    assert poses[:, 0, 3].tolist() == [1.0, 1.5, 2.0, 2.5, 3.0]


def test_samples_collector_and_pickles_agree():
    tree = _robot(SAMPLES_NS[:20])
    col = TfCollector()
    samples = []
    for msg, static in [
        (
            _msg(
                *[
                    _transform(s, "odom", "base_link", [(s - T0_NS) * 1e-9, 0, 0], _quat(np.eye(3)))
                    for s in SAMPLES_NS[:20]
                ]
            ),
            False,
        ),  # fmt: skip
        (
            _msg(
                _transform(
                    0, "base_link", "camera_link", T_BASE_CAM[:3, 3], _quat(T_BASE_CAM[:3, :3])
                )
            ),
            True,
        ),  # fmt: skip
    ]:
        col.add(msg, static)
        samples += transforms_of(msg, static)
    a = TfTree.from_samples(pickle.loads(pickle.dumps(samples)), "x")
    b = pickle.loads(pickle.dumps(col)).tree("x")
    stamps = SAMPLES_NS[:20] - 5  # the first one before the samples: NaN in both
    assert np.array_equal(a.poses_at("odom", "camera_link", stamps)[0], b.poses_at("odom", "camera_link", stamps)[0], equal_nan=True)  # fmt: skip
    t = pickle.loads(pickle.dumps(tree))
    assert t.frames == tree.frames == ["base_link", "camera_link", "camera_optical_frame", "odom"]


def test_describe_prints_the_indented_tree():
    text = _robot(SAMPLES_NS, with_wheel=True).describe()
    lines = text.splitlines()
    assert lines[0].startswith("TF tree of synthetic.mcap: 5 frames, 2 static and 2 dynamic")
    assert lines[1] == "  odom  (root)"
    assert lines[2] == "    base_link  [dynamic, 501 samples, 50.0 Hz over 10.0 s]"
    assert "      camera_link  [static]" in lines
    assert "        camera_optical_frame  [static]" in lines
    assert "      left_wheel  [dynamic, 501 samples, 50.0 Hz over 10.0 s]" in lines


# --------------------------------------------------------------------------------------------------
# Broken trees: each a TfTreeError naming the frames


def test_a_frame_with_two_parents():
    q = _quat(np.eye(3))
    with pytest.raises(TfTreeError, match=r"'camera_link'.*2 parents, 'base_link' \(static\) and 'odom' \(dynamic\)"):  # fmt: skip
        _tree(
            [_transform(1, "odom", "camera_link", [0, 0, 0], q)],
            [_transform(0, "base_link", "camera_link", [0, 0, 0], q)],
        )
    with pytest.raises(TfTreeError, match=r"'base_link'.*'map' \(dynamic\) and 'odom' \(dynamic\)"):
        _tree(
            [
                _transform(1, "odom", "base_link", [0, 0, 0], q),
                _transform(2, "map", "base_link", [0, 0, 0], q),
            ]
        )
    with pytest.raises(TfTreeError, match=r"'odom' -> 'base_link' is published both on /tf_static and on /tf"):  # fmt: skip
        _tree(
            [_transform(1, "odom", "base_link", [0, 0, 0], q)],
            [_transform(0, "odom", "base_link", [0, 0, 0], q)],
        )
    assert issubclass(TfTreeError, IngestError)


def test_a_cycle_names_its_frames():
    q = _quat(np.eye(3))
    with pytest.raises(TfTreeError, match=r"^loop\.bag: TF has a cycle: a -> b -> c -> a;") as e:
        _tree(
            [
                _transform(1, "root", "x", [0, 0, 0], q),  # a branch that is fine
                _transform(1, "b", "c", [0, 0, 0], q),
                _transform(1, "c", "a", [0, 0, 0], q),
                _transform(1, "a", "b", [0, 0, 0], q),
                _transform(1, "c", "d", [0, 0, 0], q),  # hangs off the cycle
            ],
            where="loop.bag",
        )
    assert "x" not in str(e.value).split(";")[0]


def test_no_path_unknown_frames_and_several_roots():
    q = _quat(np.eye(3))
    tree = _tree(
        [
            _transform(1, "map", "odom", [0, 0, 0], q),
            _transform(1, "odom", "base_link", [0, 0, 0], q),
            _transform(1, "world", "arm", [0, 0, 0], q),
        ],
        where="two.mcap",
    )
    assert tree.roots() == ["map", "world"]
    with pytest.raises(TfTreeError) as e:
        _ = tree.root
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith("two.mcap: TF has 2 separate trees, roots map, world")
    assert "--world-frame" in msg
    with pytest.raises(TfTreeError) as e:
        tree.poses_at("world", "base_link", [1])
    msg = str(e.value)
    assert "\n" not in msg
    assert "no TF path from 'world' to 'base_link'" in msg and "roots 'world' and 'map'" in msg
    assert "--world-frame above 'base_link' (one of: odom, map)" in msg
    with pytest.raises(TfTreeError) as e:
        tree.poses_at("map", "camera_optical_frame", [1])
    msg = str(e.value)
    assert "\n" not in msg and "no TF frame 'camera_optical_frame'" in msg
    assert "TF frames: arm, base_link, map, odom, world (roots: map, world)" in msg
    assert "--camera-frame" in msg
    with pytest.raises(TfTreeError, match="no TF frame 'earth'.*pass --world-frame"):
        tree.path("earth", "odom")
    with pytest.raises(TfTreeError, match="no TF transforms"):
        _ = TfTree.from_samples([], "empty.mcap").root


# --------------------------------------------------------------------------------------------------
# Real TF: the shared Gazebo turtlebot recording


@pytest.fixture(scope="module")
def turtlebot():
    """The recording's TF tree (all of /tf and /tf_static through transforms_of), its /tf
    samples, and /odom as (stamps, T_odom_base (N, 4, 4), frame_id, child_frame_id)."""
    shared("mcap/evo_nav2_turtlebot.mcap")
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    samples, stamps, odom, frames = [], [], [], set()
    with open(TURTLEBOT, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, channel, _, msg in reader.iter_decoded_messages(topics=["/tf", "/tf_static", "/odom"]):  # fmt: skip
            if channel.topic == "/odom":
                p = msg.pose.pose
                stamps.append(msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec)
                odom.append(
                    _T(
                        Rotation.from_quat(
                            [p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w]
                        ).as_matrix(),  # fmt: skip
                        [p.position.x, p.position.y, p.position.z],
                    )
                )
                frames.add((msg.header.frame_id, msg.child_frame_id))
            else:
                samples += transforms_of(msg, static=channel.topic == "/tf_static")
    (frame_ids,) = frames
    tree = TfTree.from_samples(samples, str(TURTLEBOT.name))
    return tree, samples, np.array(stamps, dtype=np.int64), np.array(odom), frame_ids


def _errors(P, Q):
    """Max translation error (m) and max rotation angle error (rad) of two (N, 4, 4) stacks."""
    dt = np.linalg.norm(P[:, :3, 3] - Q[:, :3, 3], axis=1)
    dR = Rotation.from_matrix(np.swapaxes(P[:, :3, :3], 1, 2) @ Q[:, :3, :3])
    return float(dt.max()), float(np.linalg.norm(dR.as_rotvec(), axis=1).max())


def test_turtlebot_tf_agrees_with_odom(turtlebot):
    tree, samples, stamps, odom, (world, body) = turtlebot
    assert (world, body) == ("odom", "base_link")
    # /tf odom -> base_link is sent with each /odom message (same stamps, 2639 of them at
    # 27.8 Hz with one 1.76 s pause), so at the /odom stamps TF gives the odometry sample
    # itself. Measured: translation 0.0 m, rotation 2.8e-16 rad (quaternion -> matrix
    # rounding), so 1e-12 allows only rounding.
    poses, report = tree.poses_at(world, body, stamps, max_gap_ns=200_000_000)
    assert report["with_pose"] == report["frames"] == len(stamps) == 2639
    dt, dr = _errors(poses, odom)
    assert dt < 1e-12 and dr < 1e-12

    # Interpolation on real motion: drop every other odom -> base_link sample from /tf and ask
    # at the dropped stamps (72 ms apart, up to 0.5 m/s). Measured: translation max 1.3 mm
    # (median 20 um; the max where the robot brakes), rotation max 1.9 mrad, 1 stamp across
    # the 1.76 s pause dropped as gap_too_large. Tolerances 3 mm / 4 mrad: about twice that.
    base = sorted((s for s in samples if s.child == body), key=lambda s: s.stamp_ns)
    others = [s for s in samples if s.child != body]
    half = TfTree.from_samples(others + base[::2], "half")
    asked = np.array([s.stamp_ns for s in base[1::2]])
    poses, report = half.poses_at(world, body, asked, max_gap_ns=200_000_000)
    assert report["gap_too_large"] == 1 and report["outside_range"] == 0
    ok = ~np.isnan(poses[:, 0, 0])
    dt, dr = _errors(poses[ok], odom[np.searchsorted(stamps, asked[ok])])
    assert dt < 3e-3 and dr < 4e-3

    # An odometry topic of base_link + the static chain base_link -> camera: the same poses
    # as TF all the way from odom to the optical frame
    cam = "oakd_rgb_camera_optical_frame"
    M = tree.static_transform(body, cam)
    poses, report = tree.poses_at(world, cam, stamps)
    assert report["with_pose"] == len(stamps)
    assert np.abs(poses - odom @ M).max() < 1e-12


def test_turtlebot_tree_structure(turtlebot):
    tree, *_ = turtlebot
    assert tree.root == "map" and tree.roots() == ["map"]
    assert len(tree.frames) == 34
    text = tree.describe()
    for name in tree.frames:
        assert f"  {name}  " in text
    assert "    odom  [dynamic, 921 samples, 9.5 Hz over 96.6 s]" in text
    assert "      base_link  [dynamic, 2639 samples, 27.3 Hz over 96.7 s]" in text
    assert "                oakd_rgb_camera_optical_frame  [static]" in text

    # REP 105 map -> odom -> base_link, then the static chain to the camera's optical frame
    cam = "oakd_rgb_camera_optical_frame"
    steps = tree.path("map", cam)
    assert [s.edge.static for s in steps] == [False, False] + [True] * 5
    # every 10 ms while both dynamic edges have samples (map -> odom starts 1 s later)
    first = max(s.edge.stamps_ns[0] for s in steps[:2])
    last = min(s.edge.stamps_ns[-1] for s in steps[:2])
    stamps = np.arange(first, last + 1, 10_000_000)
    poses, report = tree.poses_at(None, cam, stamps, max_gap_ns=200_000_000)
    assert report["path"] == (
        "map -> odom -> base_link -> shell_link -> oakd_camera_bracket -> oakd_link "
        "-> oakd_rgb_camera_frame -> oakd_rgb_camera_optical_frame"
    )
    # map -> odom (AMCL, 10 Hz) pauses for 0.8, 1.8 and 2.3 s, odom -> base_link for 1.76 s:
    # the stamps there are dropped, each counted under the first edge of the path that drops it
    assert report["gap_too_large"] > 0 and report["outside_range"] == 0
    assert set(report["dropped_by"]) == {"map -> odom", "odom -> base_link"}
    assert sum(report["dropped_by"].values()) == report["gap_too_large"]
    assert report["with_pose"] > 0.9 * len(stamps)
    # REP 103: the optical frame is its camera frame turned into x right, y down, z forward
    R = tree.static_transform("oakd_rgb_camera_frame", cam)[:3, :3]
    assert np.abs(R - R_BODY_OPTICAL).max() < 1e-12
    assert tree.static_transform("map", cam) is None

    with pytest.raises(TfTreeError) as e:
        tree.poses_at("odom", "camera_optical_frame", stamps[:3])
    msg = str(e.value)
    assert msg.startswith("evo_nav2_turtlebot.mcap: no TF frame 'camera_optical_frame'")
    assert "oakd_rgb_camera_optical_frame" in msg and "(roots: map)" in msg
    assert "pass --camera-frame" in msg
