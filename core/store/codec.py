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


def decode_image(data, encoding: str, width: int, height: int, where: str = "") -> np.ndarray:
    """Decode stored bytes (bytes, memoryview or a pyarrow Buffer) to (H, W, 3) uint8 RGB."""
    arr = np.frombuffer(data, dtype=np.uint8)
    if encoding == "raw":
        if arr.size != width * height * 3:
            raise StoreError(
                f"{where}: raw image holds {arr.size} bytes, expected {width}x{height}x3"
            )
        return arr.reshape(height, width, 3)
    bgr = cv2.imdecode(arr, cv2.IMREAD_COLOR)
    if bgr is None:
        raise StoreError(f"{where}: {encoding} image bytes do not decode")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
