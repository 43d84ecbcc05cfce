"""The ingest engine: parallel workers match one worker, kill -9 resumes, inspect and verify."""

import os
import signal
import subprocess
import sys
import time

import pytest
from factories import make_kitti

from core.store import ClipStore
from ingest.cli import main
from ingest.from_kitti import ingest_kitti


def shard_digests(path):
    return [(s.path, s.sha256) for s in ClipStore.open(path, verify=True).manifest.shards]


def test_two_workers_write_what_one_writes(tmp_path):
    src = make_kitti(tmp_path / "kitti", {"00": 23, "01": 5})
    one = ingest_kitti(src, tmp_path / "one", progress=False, frames_per_shard=4, workers=1)
    two = ingest_kitti(src, tmp_path / "two", progress=False, frames_per_shard=4, workers=2)
    assert one.frames == two.frames == {"00": 23, "01": 5}
    assert shard_digests(tmp_path / "one") == shard_digests(tmp_path / "two")
    assert len(shard_digests(tmp_path / "two")) == 6 + 2


@pytest.mark.slow
@pytest.mark.parametrize("workers", [1, 2])
def test_kill_9_then_rerun_gives_the_same_store(tmp_path, workers):
    src = make_kitti(tmp_path / "kitti", {"00": 120}, width=64, height=48)
    ingest_kitti(src, tmp_path / "whole", progress=False, frames_per_shard=1)
    cmd = [sys.executable, "-m", "ingest.cli", "kitti", str(src), "--out", str(tmp_path / "s"),
           "--frames-per-shard", "1", "--workers", str(workers), "-q"]  # fmt: skip
    proc = subprocess.Popen(cmd, start_new_session=True)
    shards = tmp_path / "s" / "shards" / "00"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and len(list(shards.glob("*.arrow"))) < 5:
        time.sleep(0.01)
    os.killpg(proc.pid, signal.SIGKILL)  # the whole process group: workers die too
    proc.wait()
    done_before = len(list(shards.glob("*.arrow")))
    assert 5 <= done_before < 120, "the kill came too late to test anything"
    assert not (tmp_path / "s" / "manifest.json").exists()
    rerun = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert rerun.returncode == 0, rerun.stderr
    assert "reused from an interrupted run" in rerun.stdout
    assert shard_digests(tmp_path / "s") == shard_digests(tmp_path / "whole")
    assert not list(shards.glob("*.tmp"))
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert "already ingested, nothing to do: 00" in again.stdout


def test_adding_a_sequence_and_refusing_a_different_one(tmp_path, capsys):
    src = make_kitti(tmp_path / "kitti", {"00": 4, "01": 4})
    ingest_kitti(src, tmp_path / "s", sequences=["00"], progress=False)
    ingest_kitti(src, tmp_path / "s", sequences=["01"], progress=False)
    assert ClipStore.open(tmp_path / "s").sequences == ["00", "01"]
    assert (
        main(
            [
                "kitti",
                str(src),
                "--out",
                str(tmp_path / "s"),
                "-q",
                "--encoding",
                "jpeg",
                "--sequences",
                "00",
            ]
        )
        == 1
    )
    assert (
        "already holds sequence 00 from another source or with other options"
        in capsys.readouterr().err
    )
    assert (
        main(
            [
                "kitti",
                str(src),
                "--out",
                str(tmp_path / "s"),
                "-q",
                "--encoding",
                "jpeg",
                "--sequences",
                "00",
                "--overwrite",
            ]
        )
        == 0
    )
    store = ClipStore.open(tmp_path / "s", verify=True)
    assert store.record("00", 0).encoding == "jpeg" and store.record("01", 0).encoding == "png"
    assert len(list((tmp_path / "s" / "shards" / "00").iterdir())) == 1


def test_inspect_and_verify(tmp_path, capsys):
    src = make_kitti(tmp_path / "kitti", {"00": 12, "11": 6}, with_poses=("00",))
    ingest_kitti(src, tmp_path / "s", progress=False, frames_per_shard=4)
    assert main(["inspect", str(tmp_path / "s")]) == 0
    out = capsys.readouterr().out
    assert (
        "00 " in out
        and "100%" in out
        and "11 " in out
        and "0%" in out
        and "2 sequence(s), 18 frames" in out
    )
    assert main(["inspect", str(tmp_path / "s"), "--json"]) == 0
    assert '"speed_mean"' in capsys.readouterr().out
    assert main(["verify", str(tmp_path / "s")]) == 0
    assert "ok, 5 shard(s)" in capsys.readouterr().out
    shard = next((tmp_path / "s" / "shards" / "00").glob("*.arrow"))
    data = bytearray(shard.read_bytes())
    data[100] ^= 1
    shard.write_bytes(bytes(data))
    assert main(["verify", str(tmp_path / "s")]) == 1
    assert "sha256 mismatch in 1 shard(s)" in capsys.readouterr().err


@pytest.mark.slow
def test_ray_tasks_write_what_local_workers_write(tmp_path):
    """KITTI, MCAP, a rosbag2 folder of split MCAP files and a ROS 1 bag through Ray tasks
    (which get their chunk's source bytes with the task) and through one local worker (which
    reads the files): the same shards."""
    ray = pytest.importorskip("ray")
    import robot_bags
    from factories import make_poses
    from test_ingest_mcap import smooth_frames, stamps

    from ingest.from_mcap import McapOptions, ingest_mcap, ingest_rosbag
    from ingest.mcap.writer import write_camera_log

    bag = robot_bags.write_robot_bag(tmp_path / "bag", frames=12, supersample=1)
    ros1 = robot_bags.to_ros1_bag(bag.path, tmp_path / "ros1" / "drive.bag")
    cam = McapOptions(camera_topic=robot_bags.CAMERA_TOPIC)
    recordings = {"bag2": (ingest_mcap, bag.path), "bag1": (ingest_rosbag, ros1)}
    for name, (run, path) in recordings.items():
        run([path], tmp_path / f"local-{name}", cam, progress=False, frames_per_shard=5, workers=1)

    src = make_kitti(tmp_path / "kitti", {"00": 10})
    log = tmp_path / "drive.mcap"
    write_camera_log(log, smooth_frames(20), stamps(20), poses=make_poses(20), encoding="ros2",
                     image_format="png", chunk_size=20_000)  # fmt: skip
    ingest_kitti(src, tmp_path / "local", progress=False, frames_per_shard=3, workers=1)
    ingest_mcap([log], tmp_path / "local-mcap", progress=False, frames_per_shard=6, workers=1)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        ingest_kitti(src, tmp_path / "ray", progress=False, frames_per_shard=3, ray_address="auto")
        ingest_mcap([log], tmp_path / "ray-mcap", progress=False, frames_per_shard=6,
                    ray_address="auto")  # fmt: skip
        for name, (run, path) in recordings.items():
            run([path], tmp_path / f"ray-{name}", cam, progress=False, frames_per_shard=5,
                ray_address="auto")  # fmt: skip
    finally:
        ray.shutdown()
    for name in recordings:
        assert shard_digests(tmp_path / f"ray-{name}") == shard_digests(tmp_path / f"local-{name}")
    assert shard_digests(tmp_path / "ray") == shard_digests(tmp_path / "local")
    assert shard_digests(tmp_path / "ray-mcap") == shard_digests(tmp_path / "local-mcap")
