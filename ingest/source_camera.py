"""A source's camera, one way for ``ingest kitti``, ``ingest mcap`` / ``rosbag`` and ``deploy infer``.

A sequence's camera is its own calibration when it has one (KITTI: the camera's row of
``calib.txt``; a recording: its calibration topic, with the lens), else the one ``--fov DEG``
gives (horizontal field of view, square pixels, centred principal point), else none. ``--fov``
is refused for a source that has a calibration: that is the camera's own. A calibration the
camera model refuses (:class:`core.camera.CameraError`) is an :class:`IngestError` naming the
file (calib.txt) or the recording and topic.

:func:`sequence_meta` is the :class:`core.store.SequenceMeta` a sequence is stored under: the
camera scaled to the stored frame size, its lens, and the source's ``extra``.

Intrinsics are pixels (pixel centres at integers, :mod:`core.camera`).
"""

from __future__ import annotations

from core.camera import CameraError, Pinhole
from core.store import SequenceMeta
from ingest.errors import IngestError

__all__ = ["check_fov", "kitti_camera", "recording_camera", "sequence_meta"]


def check_fov(fov_deg: float | None) -> None:
    """IngestError for a ``--fov`` that is not a horizontal field of view in (0, 180) degrees."""
    if fov_deg is not None:
        try:
            Pinhole.from_fov(fov_deg, 2, 2)
        except CameraError as exc:
            raise IngestError(f"--fov: {exc}") from None


def kitti_camera(seq, size: tuple[int, int], fov_deg: float | None = None) -> Pinhole | None:
    """The camera of KITTI sequence ``seq`` (:class:`ingest.kitti.KittiSequence`) at its frames'
    ``size`` (width, height): calib.txt's, else the ``fov_deg`` one, else None."""
    calib = seq.intrinsics()
    where = seq.image_paths[0].parent.parent / "calib.txt"
    if calib is not None and fov_deg is not None:
        raise IngestError(
            f"{where}: sequence {seq.name} has its own calibration (fx {calib[0]:g} px); "
            "--fov is for sequences without calib.txt: drop it"
        )
    if calib is None:
        return Pinhole.from_fov(fov_deg, *size) if fov_deg is not None else None
    try:
        return Pinhole(*calib, *size)
    except CameraError as exc:
        raise IngestError(f"{where}: camera {seq.camera}: {exc}") from None


def recording_camera(log, size: tuple[int, int], fov_deg: float | None = None) -> Pinhole | None:
    """The camera of a recording's scan ``log`` (:class:`ingest.mcap.reader.CameraLog`): its
    calibration with the lens, at the calibration's size (``size`` when the calibration does not
    say; scale it to the frames with :meth:`Pinhole.scaled`), else the ``fov_deg`` camera at
    ``size`` (width, height), else None."""
    if log.intrinsics is None:
        return Pinhole.from_fov(fov_deg, *size) if fov_deg is not None else None
    if fov_deg is not None:
        raise IngestError(
            f"{log.path}: the log has its own camera calibration (fx "
            f"{log.intrinsics[0]:g} px); --fov is for logs without one: drop it"
        )
    width, height = log.calibration_size or size
    lens = log.calibration
    try:
        return Pinhole(*log.intrinsics, width, height, lens.distortion, tuple(lens.coeffs))
    except CameraError as exc:
        raise IngestError(f"{log.path}: calibration of {log.camera_topic}: {exc}") from None


def sequence_meta(
    source: str, camera: str, cam: Pinhole | None, size: tuple[int, int], extra: dict
) -> SequenceMeta:
    """The meta of a sequence stored at ``size`` (width, height) from a source whose camera is
    ``cam`` (None: stored without intrinsics, which training and inference refuse); ``camera``
    names the source's camera (a KITTI camera folder, an image topic)."""
    width, height = size
    fx = fy = cx = cy = None
    if cam is not None:
        fx, fy, cx, cy = cam.scaled(width, height).intrinsics
    meta = SequenceMeta(
        source=source,
        camera=camera,
        width=width,
        height=height,
        fx=fx,
        fy=fy,
        cx=cx,
        cy=cy,
        extra=extra,
    )
    if cam is not None and cam.distortion is not None:
        meta.distortion, meta.distortion_coeffs = cam.distortion, list(cam.coeffs)
    return meta
