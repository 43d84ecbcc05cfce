"""`ingest mcap` end to end: real MCAP files written with the mcap writers, then ingested."""

import numpy as np
import pytest
from factories import make_poses, shared

from core.store import ClipStore
from ingest.cli import main
from ingest.errors import IngestError
from ingest.from_mcap import McapOptions, ingest_mcap
from ingest.mcap.writer import write_camera_log

N, W, H = 12, 64, 48


def smooth_frames(n=N, seed=0):
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 256, (H // 4, W // 4, 3), dtype=np.uint8)
    big = np.kron(base, np.ones((4, 4, 1), dtype=np.uint8))
    return [np.roll(big, 2 * i, axis=1) for i in range(n)]


def stamps(n=N):
    return (1_700_000_000_000_000_000 + np.arange(n) * 100_000_000).astype(np.int64)


@pytest.mark.parametrize(
    "encoding,image_format,pose_schema",
    [
        ("protobuf", "png", "foxglove.PoseInFrame"),
        ("protobuf", "raw", "foxglove.PoseInFrame"),
        ("ros2", "png", "geometry_msgs/msg/PoseStamped"),
        ("ros2", "raw", "nav_msgs/msg/Odometry"),
    ],
)
def test_frames_timestamps_and_poses_match_the_source(
    tmp_path, encoding, image_format, pose_schema
):
    frames, t, poses = smooth_frames(), stamps(), make_poses(N)
    log = tmp_path / "drive-1.mcap"
    write_camera_log(
        log, frames, t, poses=poses, encoding=encoding, image_format=image_format,
        pose_schema=pose_schema, intrinsics=(50.0, 50.0, 32.0, 24.0), header_offset_ns=1000,
    )  # fmt: skip
    report = ingest_mcap([log], tmp_path / "s", progress=False, frames_per_shard=5)
    assert report.frames == {"drive-1": N} and report.with_poses == {"drive-1": N}
    store = ClipStore.open(tmp_path / "s", verify=True)
    assert len(store.manifest.shards) == 3
    np.testing.assert_array_equal(store.timestamps_ns("drive-1"), t + 1000)  # header stamps
    np.testing.assert_allclose(store.poses("drive-1"), poses, atol=1e-9)
    for k in range(N):
        np.testing.assert_array_equal(store.image("drive-1", k), frames[k])
    meta = store.meta("drive-1")
    assert (meta.width, meta.height, meta.fx, meta.cx) == (W, H, 50.0, 32.0)
    assert store.record("drive-1", 0).encoding == "png"


def test_jpeg_bytes_are_kept_and_poses_interpolated(tmp_path):
    frames, t = smooth_frames(), stamps()
    poses = make_poses(N)
    log = tmp_path / "cam.mcap"
    # poses at every other frame only: the frames between are interpolated
    write_camera_log(log, frames, t, encoding="protobuf", image_format="jpeg", compression="lz4")
    pose_log = tmp_path / "poses.tum"
    from core.trajectory_io import write_tum

    write_tum(pose_log, t[::2] * 1e-9, poses[::2])
    ingest_mcap(
        [log], tmp_path / "s", McapOptions(poses_file=pose_log, max_pose_gap_s=0.25), progress=False
    )
    store = ClipStore.open(tmp_path / "s")
    assert store.record("cam", 0).encoding == "jpeg"
    got = store.poses("cam")
    # write_tum prints float seconds (~2e-7 s resolution at 1.7e9 s): ~1e-6 m at 10 m/s
    np.testing.assert_allclose(got[::2], poses[::2], atol=1e-5)
    np.testing.assert_allclose(
        got[1:-1:2, :3, 3], (poses[0:-2:2, :3, 3] + poses[2::2, :3, 3]) / 2, atol=1e-5
    )
    assert np.isnan(got[-1]).all()  # after the last pose sample: no pose


def test_log_without_poses_is_ingested_and_reported(tmp_path):
    log = tmp_path / "nopose.mcap"
    write_camera_log(
        log,
        smooth_frames(),
        stamps(),
        encoding="ros2",
        image_format="png",
        compression=None,
        chunked=False,
        index=False,
    )
    report = ingest_mcap([log], tmp_path / "s", progress=False)
    assert report.with_poses == {"nopose": 0}
    assert "stored without poses" in report.summary()
    assert not ClipStore.open(tmp_path / "s").has_poses("nopose")


def test_two_workers_and_resume_match(tmp_path):
    log = tmp_path / "long.mcap"
    write_camera_log(
        log,
        smooth_frames(40),
        stamps(40),
        poses=make_poses(40),
        encoding="protobuf",
        image_format="png",
    )
    ingest_mcap([log], tmp_path / "a", progress=False, frames_per_shard=6, workers=1)
    ingest_mcap([log], tmp_path / "b", progress=False, frames_per_shard=6, workers=2)
    a, b = ClipStore.open(tmp_path / "a"), ClipStore.open(tmp_path / "b")
    assert [s.sha256 for s in a.manifest.shards] == [s.sha256 for s in b.manifest.shards]
    again = ingest_mcap([log], tmp_path / "a", progress=False, frames_per_shard=6)
    assert again.skipped == ["long"]


def test_damaged_log_fails_by_default_and_salvages(tmp_path, capsys):
    log = tmp_path / "cut.mcap"
    write_camera_log(
        log,
        smooth_frames(30),
        stamps(30),
        encoding="protobuf",
        image_format="png",
        chunk_size=20_000,
    )
    data = log.read_bytes()
    log.write_bytes(data[: len(data) * 2 // 3])
    assert main(["mcap", str(log), "--out", str(tmp_path / "s"), "-q"]) == 1
    err = capsys.readouterr().err
    assert "cut.mcap" in err and "byte" in err and "--salvage" in err
    assert not (tmp_path / "s" / "manifest.json").exists()
    assert main(["mcap", str(log), "--out", str(tmp_path / "s"), "-q", "--salvage"]) == 0
    store = ClipStore.open(tmp_path / "s", verify=True)
    assert 0 < store.num_frames("cut") < 30
    np.testing.assert_array_equal(store.image("cut", 3), smooth_frames(30)[3])


def test_a_non_finite_pose_is_an_error_naming_topic_and_log_time(tmp_path, capsys):
    poses = make_poses(12, seed=3)
    poses[4, 0, 3] = np.nan
    log = tmp_path / "nan.mcap"
    write_camera_log(log, smooth_frames(12), stamps(12), poses=poses)
    assert main(["mcap", str(log), "--out", str(tmp_path / "s"), "-q"]) == 1
    err = capsys.readouterr().err
    t4 = stamps(12)[4]
    assert f"nan.mcap: pose message on /camera/pose at log time {t4} ns" in err
    assert "is not finite" in err and not (tmp_path / "s" / "manifest.json").exists()


@pytest.mark.parametrize("content", [b"", b"hello\n", b"\x89PNG\r\n\x1a\n" + bytes(64)])
def test_an_empty_or_foreign_file_is_not_an_mcap(tmp_path, capsys, content):
    (tmp_path / "x.mcap").write_bytes(content)
    assert main(["mcap", str(tmp_path / "x.mcap"), "--out", str(tmp_path / "s"), "-q"]) == 1
    assert "x.mcap: not an MCAP file" in capsys.readouterr().err
    assert not (tmp_path / "s" / "manifest.json").exists()


def test_real_logs_without_cameras(capsys, tmp_path):
    folder = shared("mcap")
    for log in sorted(folder.glob("*.mcap")):
        assert main(["mcap", str(log), "--list-topics"]) == 0
        out = capsys.readouterr().out
        assert str(log) in out
        with pytest.raises(IngestError, match="no camera topic"):
            ingest_mcap([log], tmp_path / "never-written", progress=False)
        assert not (tmp_path / "never-written").exists()
    assert "/odom" in (
        main(["mcap", str(folder / "evo_nav2_turtlebot.mcap"), "--list-topics"])
        or capsys.readouterr().out
    )


def test_bit_flipped_chunk_fails_then_salvages_around_it(tmp_path, capsys):
    log = tmp_path / "flip.mcap"
    write_camera_log(
        log, smooth_frames(30), stamps(30), encoding="ros2", image_format="png", chunk_size=20_000
    )
    data = bytearray(log.read_bytes())
    data[len(data) // 2] ^= 0x40  # inside a chunk in the middle of the log
    log.write_bytes(bytes(data))
    assert main(["mcap", str(log), "--out", str(tmp_path / "s"), "-q"]) == 1
    err = capsys.readouterr().err
    assert "flip.mcap" in err and "--salvage" in err
    assert not (tmp_path / "s" / "manifest.json").exists()
    assert main(["mcap", str(log), "--out", str(tmp_path / "s"), "-q", "--salvage"]) == 0
    out = capsys.readouterr().out
    store = ClipStore.open(tmp_path / "s", verify=True)
    kept = store.frame_ids("flip")
    assert 0 < len(kept) < 30
    # Frames after the damage are kept too, with the numbers the intact log gives them (the
    # chunk index says how many frames the lost chunk held).
    assert kept[-1] == 29 and set(np.diff(kept)) == {1, 30 - len(kept) + 1}
    assert "lost" in out
    for pos, frame in enumerate(kept):
        np.testing.assert_array_equal(store.image("flip", pos), smooth_frames(30)[frame])
    # No training clip spans the lost frames.
    from core.store import ClipDataset, ClipSpec

    write = tmp_path / "with-poses.mcap"
    write_camera_log(
        write,
        smooth_frames(30),
        stamps(30),
        poses=make_poses(30),
        encoding="ros2",
        image_format="png",
        chunk_size=20_000,
    )
    flipped = bytearray(write.read_bytes())
    flipped[len(flipped) // 2] ^= 0x40
    write.write_bytes(bytes(flipped))
    assert main(["mcap", str(write), "--out", str(tmp_path / "p"), "-q", "--salvage"]) == 0
    store = ClipStore.open(tmp_path / "p")
    ids = store.frame_ids("with-poses")
    ds = ClipDataset(store, ["with-poses"], ClipSpec(clip_length=3, clip_stride=1))
    assert len(ds) > 0
    for _, start in ds._starts:
        assert ids[start + 2] - ids[start] == 2


def test_interrupted_mcap_ingest_resumes_to_the_same_store(tmp_path, monkeypatch):
    from ingest.from_mcap import McapSource

    log = tmp_path / "run.mcap"
    write_camera_log(
        log,
        smooth_frames(20),
        stamps(20),
        poses=make_poses(20),
        encoding="protobuf",
        image_format="jpeg",
    )
    ingest_mcap([log], tmp_path / "whole", progress=False, frames_per_shard=4)
    real = McapSource.read_chunk

    def crash(self, sequence, first, last):
        if first == 12:
            raise KeyboardInterrupt  # stands in for a kill at this moment
        return real(self, sequence, first, last)

    monkeypatch.setattr(McapSource, "read_chunk", crash)
    with pytest.raises(KeyboardInterrupt):
        ingest_mcap([log], tmp_path / "s", progress=False, frames_per_shard=4)
    monkeypatch.setattr(McapSource, "read_chunk", real)
    report = ingest_mcap([log], tmp_path / "s", progress=False, frames_per_shard=4)
    assert report.shards_reused >= 2
    a, b = ClipStore.open(tmp_path / "s", verify=True), ClipStore.open(tmp_path / "whole")
    assert [s.sha256 for s in a.manifest.shards] == [s.sha256 for s in b.manifest.shards]
