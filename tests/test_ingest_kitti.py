"""`ingest kitti`: a KITTI-layout folder into a store, and every kind of bad input."""

import numpy as np
import pytest
from factories import make_images, make_kitti, make_poses

from core.errors import PoseConvGRUError, PoseFileError, StoreError
from core.store import ClipStore
from ingest.cli import main
from ingest.errors import IngestError
from ingest.from_kitti import KittiSource, ingest_kitti


def test_frames_and_poses_match_the_source(tmp_path):
    src = make_kitti(tmp_path / "kitti", {"00": 12, "01": 9, "11": 5}, with_poses=("00", "01"))
    report = ingest_kitti(src, tmp_path / "store", progress=False)
    assert report.frames == {"00": 12, "01": 9, "11": 5}
    store = ClipStore.open(tmp_path / "store", verify=True)
    for i, (name, n) in enumerate([("00", 12), ("01", 9)]):
        for k in range(n):
            rec = store.record(name, k)
            path = src / "sequences" / name / "image_2" / f"{k:06d}.png"
            assert bytes(rec.image) == path.read_bytes()  # PNG passthrough
            assert rec.timestamp_ns == round(k / 10 * 1e9)
        np.testing.assert_allclose(store.poses(name), make_poses(n, seed=i), atol=1e-8)
        np.testing.assert_array_equal(store.image(name, 3), make_images(n, seed=i)[3])
    assert np.isnan(store.poses("11")).all()
    meta = store.meta("00")
    assert (meta.width, meta.height, meta.fx, meta.cx) == (32, 16, 20.0, 16.0)


def test_resize_and_encoding(tmp_path):
    src = make_kitti(tmp_path / "kitti", {"00": 4}, width=64, height=32)
    ingest_kitti(src, tmp_path / "s", resize=(32, 16), encoding="jpeg", progress=False)
    store = ClipStore.open(tmp_path / "s")
    rec = store.record("00", 0)
    assert (rec.encoding, rec.width, rec.height) == ("jpeg", 32, 16)
    assert store.image("00", 0).shape == (16, 32, 3)
    meta = store.meta("00")
    assert meta.fx == pytest.approx(10.0) and meta.cx == pytest.approx(15.75)


def test_sequence_selection(tmp_path):
    src = make_kitti(tmp_path / "kitti", {"00": 4, "01": 4, "02": 4})
    assert (
        main(["kitti", str(src), "--out", str(tmp_path / "s"), "-q", "--sequences", "00,02"]) == 0
    )
    assert ClipStore.open(tmp_path / "s").sequences == ["00", "02"]
    with pytest.raises(IngestError, match=r"no sequence\(s\) \['07'\]"):
        ingest_kitti(src, tmp_path / "t", sequences=["07"], progress=False)


def _assert_nothing_complete(store_dir):
    assert not (store_dir / "manifest.json").exists()
    assert not list(store_dir.glob("shards/*/*.arrow"))


def _break_pose_row(src, text):
    path = src / "poses" / "00.txt"
    lines = path.read_text().splitlines()
    lines[2] = text
    path.write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize(
    "damage,error,message",
    [
        (lambda s: _break_pose_row(s, "1 0 0"), PoseFileError, r"00.txt:3: .*12 numbers"),
        (lambda s: _break_pose_row(s, "1 0 0 0 0 1 0 0 0 0 1 zz"), PoseFileError, "00.txt:3: not a number"),
        (lambda s: _break_pose_row(s, "3 0 0 0 0 1 0 0 0 0 1 0"), PoseFileError, "00.txt:3: not a rotation: 3x3 part is not orthonormal"),
        (lambda s: (s / "sequences/00/image_2/000009.png").write_bytes(b"\x89PNG garbage"), IngestError, "000009.png: not a decodable image"),
        (lambda s: (s / "sequences/00/image_2/000011.png").unlink(), IngestError, "12 timestamps for 11 images"),
        (lambda s: (s / "sequences/00/image_2/000005.png").unlink(), IngestError, "frame 000005.png is missing"),
        (lambda s: (s / "poses/00.txt").write_text((s / "poses/00.txt").read_text() * 2), PoseFileError, "24 poses for 12 images"),
        (lambda s: (s / "sequences/00/times.txt").write_text("0\n0.1\n"), IngestError, "2 timestamps for 12 images"),
    ],
)  # fmt: skip
def test_bad_input_names_the_problem_and_writes_nothing(tmp_path, damage, error, message):
    src = make_kitti(tmp_path / "kitti", {"00": 12})
    damage(src)
    with pytest.raises(error, match=message):
        ingest_kitti(src, tmp_path / "store", progress=False)
    _assert_nothing_complete(tmp_path / "store")


def test_failure_leaves_an_existing_store_as_it_was(tmp_path):
    src = make_kitti(tmp_path / "kitti", {"00": 6, "01": 6})
    ingest_kitti(src, tmp_path / "store", sequences=["00"], progress=False, frames_per_shard=2)
    before = (tmp_path / "store" / "manifest.json").read_bytes()
    (src / "sequences/01/image_2/000004.png").write_bytes(b"")
    with pytest.raises(IngestError, match=r"01/image_2/000004.png: not a decodable image \(empty"):
        ingest_kitti(src, tmp_path / "store", sequences=["01"], progress=False, frames_per_shard=2)
    assert (tmp_path / "store" / "manifest.json").read_bytes() == before
    assert ClipStore.open(tmp_path / "store", verify=True).sequences == ["00"]


def test_interrupted_ingest_resumes_without_redoing_shards(tmp_path, monkeypatch):
    src = make_kitti(tmp_path / "kitti", {"00": 7})
    whole = ingest_kitti(src, tmp_path / "whole", progress=False, frames_per_shard=2)
    real = KittiSource.read_chunk

    def crash_on_third_chunk(self, sequence, first, last):
        if first == 4:
            raise KeyboardInterrupt  # stands in for a kill at this moment
        return real(self, sequence, first, last)

    monkeypatch.setattr(KittiSource, "read_chunk", crash_on_third_chunk)
    with pytest.raises(KeyboardInterrupt):
        ingest_kitti(src, tmp_path / "store", progress=False, frames_per_shard=2)
    with pytest.raises(StoreError, match="incomplete"):
        ClipStore.open(tmp_path / "store")
    monkeypatch.setattr(KittiSource, "read_chunk", real)
    report = ingest_kitti(src, tmp_path / "store", progress=False, frames_per_shard=2)
    # chunk 2 was still being written when chunk 3 crashed: its temporary file is not reused
    assert report.shards_reused >= 1 and report.shards_reused + report.shards_written == 4
    assert whole.shards_written == 4
    resumed, uninterrupted = (
        ClipStore.open(tmp_path / "store", verify=True),
        ClipStore.open(tmp_path / "whole"),
    )
    assert [s.sha256 for s in resumed.manifest.shards] == [
        s.sha256 for s in uninterrupted.manifest.shards
    ]
    assert not (tmp_path / "store" / ".ingest").exists()
    again = ingest_kitti(src, tmp_path / "store", progress=False, frames_per_shard=2)
    assert again.skipped == ["00"] and "already ingested, nothing to do" in again.summary()


def test_cli_prints_one_line_and_exits_1(tmp_path, capsys):
    src = make_kitti(tmp_path / "kitti", {"00": 5})
    _break_pose_row(src, "1 2")
    assert main(["kitti", str(src), "--out", str(tmp_path / "s"), "-q"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("ingest kitti: error: ") and "00.txt:3" in err[0]
    assert main(["kitti", str(tmp_path / "nope"), "--out", str(tmp_path / "s"), "-q"]) == 1
    assert "not a KITTI odometry folder" in capsys.readouterr().err


def test_cli_usage(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["kitti", "--help"])
    assert exc.value.code == 0
    assert "examples:" in capsys.readouterr().out
    with pytest.raises(SystemExit) as exc:
        main(["kitti"])
    assert exc.value.code == 2


def test_errors_share_one_base():
    assert issubclass(IngestError, PoseConvGRUError) and issubclass(PoseFileError, PoseConvGRUError)


def test_a_uri_that_lost_a_slash_is_refused_not_written_as_a_local_folder(
    tmp_path, capsys, monkeypatch
):
    """`--out s3://bucket/store` once wrote a folder named "s3:" here and reported success.
    URIs now work (tests/test_object_storage.py); one that lost a slash (a shell variable, a
    Path() somewhere: "s3:/bucket/store") is refused before anything is written."""
    from core.errors import StoreError
    from core.store import StoreWriter

    src = make_kitti(tmp_path / "kitti", {"00": 4})
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as e:
        main(["kitti", str(src), "--out", "s3:/bucket/store", "-q"])
    assert e.value.code == 2 and "needs two slashes" in capsys.readouterr().err
    assert not (tmp_path / "s3:").exists()
    with pytest.raises(StoreError, match="missing a slash"):
        StoreWriter("s3:/bucket/store")
    with pytest.raises(SystemExit) as e:
        main(["synth", "--out", "s3://bucket/kitti", "--sequences", "1", "-q"])
    assert e.value.code == 2 and "renders into a local folder" in capsys.readouterr().err


def test_a_grayscale_camera_ingests_as_rgb(tmp_path):
    """KITTI's image_0: 8-bit single-channel PNGs and the P0 row; stored as RGB frames."""
    import cv2
    from factories import KITTI_00_CALIB, make_kitti_gray

    from ingest.kitti import is_grayscale_png

    seq, gray = make_kitti_gray(tmp_path / "kitti", n=3, width=124, height=38)
    assert is_grayscale_png((seq / "image_0" / "000000.png").read_bytes())
    assert main(["kitti", str(tmp_path / "kitti"), "--out", str(tmp_path / "store"),
                 "--camera", "image_0", "--workers", "1", "--quiet"]) == 0  # fmt: skip
    store = ClipStore.open(tmp_path / "store", verify=True)
    for k, g in enumerate(gray):
        img = store.image("00", k)
        assert img.shape == (38, 124, 3)
        np.testing.assert_array_equal(img, np.repeat(g[..., None], 3, axis=2))
        blob = bytes(store.record("00", k).image)
        assert not is_grayscale_png(blob)  # stored as RGB, not the gray file byte for byte
        assert cv2.imdecode(np.frombuffer(blob, np.uint8), cv2.IMREAD_UNCHANGED).ndim == 3
    meta = store.meta("00")
    P0 = KITTI_00_CALIB["P0"]
    assert (meta.fx, meta.cx, meta.cy) == (P0[0], P0[2], P0[6])
    assert meta.camera == "image_0" and meta.extra["source_channels"] == 1
    assert len(store.poses("00")) == 3
    # KITTI's rectified cameras share fx, cx, cy: that the P0 row is the one read shows here
    calib = seq / "calib.txt"
    calib.write_text("".join(x + "\n" for x in calib.read_text().splitlines() if x[:2] != "P0"))
    with pytest.raises(IngestError, match="no 'P0:' row for camera image_0"):
        ingest_kitti(tmp_path / "kitti", tmp_path / "s2", camera="image_0", progress=False)
