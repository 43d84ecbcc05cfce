"""Image encoding for the store: PNG, JPEG or raw RGB8 bytes, always RGB in memory."""

import cv2
import numpy as np

from core.errors import StoreError

JPEG_QUALITY = 95


def encode_image(rgb: np.ndarray, encoding: str, jpeg_quality: int = JPEG_QUALITY) -> bytes:
    """Encode an (H, W, 3) uint8 RGB image."""
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise StoreError(f"images must be (H, W, 3) uint8 RGB, got {rgb.shape} {rgb.dtype}")
    if encoding == "raw":
        return np.ascontiguousarray(rgb).tobytes()
    bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    if encoding == "png":
        ok, buf = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    elif encoding == "jpeg":
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
    else:
        raise StoreError(f"unknown image encoding {encoding!r}; expected png, jpeg or raw")
    if not ok:
        raise StoreError(f"OpenCV could not encode a {rgb.shape} image as {encoding}")
    return buf.tobytes()


def decode_image(
    data, encoding: str, width: int, height: int, where: str = "", out: np.ndarray | None = None
) -> np.ndarray:
    """Decode stored bytes (bytes, memoryview or a pyarrow Buffer) to (H, W, 3) uint8 RGB.

    ``out``: a C-contiguous (H, W, 3) uint8 array to decode into (a slot of a clip's array,
    saving the copy that stacking the frames would make); returned. Without it, a raw image
    is a view of ``data``."""
    arr = np.frombuffer(data, dtype=np.uint8)
    if encoding == "raw":
        if arr.size != width * height * 3:
            raise StoreError(
                f"{where}: raw image holds {arr.size} bytes, expected {width}x{height}x3"
            )
        img = arr.reshape(height, width, 3)
        if out is None:
            return img
        _fits(out, img.shape, where)
        np.copyto(out, img)
        return out
    bgr = cv2.imdecode(arr, cv2.IMREAD_COLOR)
    if bgr is None:
        raise StoreError(f"{where}: {encoding} image bytes do not decode")
    if out is None:
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    _fits(out, bgr.shape, where)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB, dst=out)


def _fits(out: np.ndarray, shape: tuple, where: str) -> None:
    if out.shape != shape:
        raise StoreError(
            f"{where}: the image is {shape[1]}x{shape[0]}, but the frames before it in the "
            f"clip are {out.shape[1]}x{out.shape[0]}: a clip's frames must share one size"
        )
