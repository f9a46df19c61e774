"""Reading frames: 8/16-bit PNG, JPEG, colour converted to gray."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from .errors import SlscanError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")


def read_gray(path) -> np.ndarray:
    """Read one image file as a 2-D gray array.

    Parameters
    ----------
    path : path-like
        PNG (8 or 16 bit), JPEG, TIFF or BMP; colour is converted to gray.

    Returns
    -------
    image : (H, W) uint8 or uint16

    Raises
    ------
    SlscanError
        Naming the file when it is empty, truncated or not an image.
    """
    path = Path(path)
    try:
        data = np.fromfile(path, dtype=np.uint8)
    except OSError as e:
        raise SlscanError(f"{path}: cannot read: {e.strerror or e}") from None
    if data.size == 0:
        raise SlscanError(f"{path}: empty file (0 bytes)")
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    if img is None or img.size == 0:
        raise SlscanError(f"{path}: not a readable image (truncated, or not an image file)")
    if not _complete(path, data):
        raise SlscanError(f"{path}: truncated image (the file ends before the image does)")
    if img.ndim == 3:
        code = cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY
        img = cv2.cvtColor(img, code)
    if img.dtype not in (np.uint8, np.uint16):
        raise SlscanError(f"{path}: unsupported pixel type {img.dtype} (expected 8 or 16 bit)")
    return img


def _complete(path: Path, data: np.ndarray) -> bool:
    """PNG and JPEG carry an end marker; OpenCV decodes some truncated files without complaint."""
    suffix = path.suffix.lower()
    tail = data[-12:].tobytes()
    if suffix == ".png":
        return b"IEND" in tail
    if suffix in (".jpg", ".jpeg"):
        return data[-2:].tobytes() == b"\xff\xd9" or b"\xff\xd9" in tail
    return True


def write_png(path, image: np.ndarray) -> None:
    """Write a gray uint8/uint16 image as PNG (deterministic bytes for the same array)."""
    ok, buf = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not ok:
        raise SlscanError(f"{path}: could not encode PNG")
    Path(path).write_bytes(buf.tobytes())
