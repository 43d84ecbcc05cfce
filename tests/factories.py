"""Test factories with sensible defaults: trajectories, images, KITTI folders and stores."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from core import geometry
from core.store import SequenceMeta, StoreWriter
from core.store.codec import encode_image
from ingest.kitti import write_sequence

SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
"""Real data shared between checkouts (KITTI ground truth, sample MCAP files): ``../shared/data``
beside the checkout, the one place every test looks. Tests reach it through :func:`shared`."""


def shared(relative: str) -> Path:
    """``SHARED_DATA / relative``, or skip the calling test with a message naming the folder it
    looked in (a checkout without ``../shared/data`` skips these tests, it does not fail them)."""
    import pytest

    path = SHARED_DATA / relative
    if not path.exists():
        pytest.skip(
            f"shared data {relative} is missing: looked for {path} (../shared/data beside the "
            "checkout; see its SOURCES.md files)"
        )
    return path


def make_poses(n: int, seed: int = 0, speed: float = 1.0) -> np.ndarray:
    """(n, 4, 4) camera-to-world poses of a car-like random drive (forward along +z, yawing)."""
    rng = np.random.default_rng(seed)
    rel = np.zeros((n - 1, 6))
    rel[:, 2] = speed * (1.0 + 0.2 * rng.standard_normal(n - 1))
    rel[:, 0] = 0.02 * rng.standard_normal(n - 1)
    rel[:, 4] = 0.03 * rng.standard_normal(n - 1)  # yaw
    rel[:, 3] = 0.005 * rng.standard_normal(n - 1)
    return geometry.compose(geometry.pose6_to_matrix(rel))


def make_images(n: int, width: int = 32, height: int = 16, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (height, width, 3), dtype=np.uint8) for _ in range(n)]


def make_moving_images(n: int, width: int, height: int, seed: int = 0) -> list[np.ndarray]:
    """A smooth random texture sliding 3 px left per frame: the direction of time is visible,
    so a model can tell a clip from its reversal (random frames cannot)."""
    import cv2

    rng = np.random.default_rng(seed)
    tex = cv2.GaussianBlur(rng.integers(0, 256, (height, width * 2, 3), dtype=np.uint8), (5, 5), 0)
    return [np.ascontiguousarray(np.roll(tex, -3 * k, axis=1)[:, :width]) for k in range(n)]


def make_kitti(
    root: Path,
    sequences: dict[str, int] | None = None,
    width: int = 32,
    height: int = 16,
    with_poses: tuple[str, ...] | None = None,
) -> Path:
    """A KITTI odometry folder of random frames; ``with_poses`` lists the sequences with poses."""
    sequences = sequences or {"00": 12, "01": 9}
    K = np.array([[20.0, 0, width / 2, 0], [0, 20.0, height / 2, 0], [0, 0, 1, 0]])
    for i, (name, n) in enumerate(sequences.items()):
        poses = make_poses(n, seed=i) if with_poses is None or name in with_poses else None
        write_sequence(
            root, name, make_images(n, width, height, seed=i), np.arange(n) / 10, K, poses
        )
    return root


KITTI_00_CALIB = {  # sequence 00's calib.txt rows as KITTI ships them (1241x376 frames)
    "P0": [718.856, 0, 607.1928, 0, 0, 718.856, 185.2157, 0, 0, 0, 1, 0],
    "P1": [718.856, 0, 607.1928, -386.1448, 0, 718.856, 185.2157, 0, 0, 0, 1, 0],
    "P2": [718.856, 0, 607.1928, 45.38225, 0, 718.856, 185.2157, -0.1130887, 0, 0, 1, 0.003779761],
    "P3": [718.856, 0, 607.1928, -337.2877, 0, 718.856, 185.2157, 2.369057, 0, 0, 1, 0.004915215],
}


def kitti_poses_or_synthetic(n: int, seed: int = 0) -> np.ndarray:
    """The first ``n`` poses of real KITTI 00 from ../shared/data (car motion at 10 Hz), or a
    synthetic car-like drive when that folder is missing."""
    from core.trajectory_io import read_kitti_poses

    path = SHARED_DATA / "kitti_poses" / "00.txt"
    if path.is_file():
        with open(path, encoding="utf-8") as f:
            rows = [next(f) for _ in range(n)]
        import io

        return read_kitti_poses(io.StringIO("".join(rows)))
    return make_poses(n, seed=seed)


def make_kitti_gray(
    root: Path, name: str = "00", n: int = 5, width: int = 1241, height: int = 376,
    camera: str = "image_0", poses: np.ndarray | None = None,
) -> tuple[Path, list[np.ndarray]]:  # fmt: skip
    """A KITTI folder as ``data_odometry_gray`` lays it out: 8-bit single-channel PNGs in
    ``sequences/NAME/image_0`` (written with cv2), KITTI 00's calib.txt (P0 ... P3, Tr),
    times.txt, ``poses/NAME.txt``. Returns (the sequence folder, the (H, W) gray frames)."""
    import cv2

    seq = Path(root) / "sequences" / name
    (seq / camera).mkdir(parents=True, exist_ok=True)
    frames = [cv2.cvtColor(f, cv2.COLOR_RGB2GRAY) for f in make_moving_images(n, width, height)]
    for i, f in enumerate(frames):
        assert cv2.imwrite(str(seq / camera / f"{i:06d}.png"), f)
    lines = [f"{k}: " + " ".join(f"{v:.12e}" for v in row) for k, row in KITTI_00_CALIB.items()]
    lines.append("Tr: " + " ".join(f"{v:.12e}" for v in np.eye(4)[:3].reshape(12)))
    (seq / "calib.txt").write_text("\n".join(lines) + "\n")
    np.savetxt(seq / "times.txt", np.arange(n) * 0.103, fmt="%.6e")
    (Path(root) / "poses").mkdir(parents=True, exist_ok=True)
    from core.trajectory_io import write_kitti_poses

    write_kitti_poses(
        Path(root) / "poses" / f"{name}.txt",
        kitti_poses_or_synthetic(n) if poses is None else poses,
    )
    return seq, frames


def make_store(
    root: Path,
    sequences: dict[str, int] | None = None,
    width: int = 32,
    height: int = 16,
    encoding: str = "png",
    frames_per_shard: int = 8,
    poses: bool = True,
    frame_step: int = 1,
    moving: bool = False,
    intrinsics: tuple[float, float, float, float] | None | str = "kitti",
    extras: dict[str, dict] | None = None,
) -> Path:
    """A store of random frames (``moving``: a sliding texture) and car-like poses; frame ids
    step by ``frame_step``. ``intrinsics`` (fx, fy, cx, cy) at the frame size; the default
    "kitti" is the model's default camera at that size (a model of the same size sees the
    frames unchanged); None: no calibration. ``extras``: a sequence's ``SequenceMeta.extra``,
    by name (what a source recorded: ``ingest synth``'s look under "synth")."""
    from core.camera import Pinhole

    if intrinsics == "kitti":
        intrinsics = Pinhole.kitti(width, height).intrinsics
    fx, fy, cx, cy = intrinsics if intrinsics is not None else (None,) * 4
    sequences = sequences or {"a": 30, "b": 21}
    with StoreWriter(root, frames_per_shard=frames_per_shard) as w:
        for i, (name, n) in enumerate(sequences.items()):
            meta = SequenceMeta(
                source="test", width=width, height=height, fx=fx, fy=fy, cx=cx, cy=cy,
                extra=(extras or {}).get(name, {}),
            )  # fmt: skip
            w.begin_sequence(name, meta)
            traj = make_poses(n, seed=i)
            images = (make_moving_images if moving else make_images)(n, width, height, seed=i)
            for k, img in enumerate(images):
                w.add_frame(
                    frame=k * frame_step,
                    timestamp_ns=k * 100_000_000,
                    image=encode_image(img, encoding),
                    encoding=encoding,
                    width=width,
                    height=height,
                    pose=traj[k] if poses else None,
                )
    return root
