"""Images as the policy takes them: JPEG decoding (the size checked before anything is allocated) and the one
check of an HxWx3 uint8 array, shared by the server's observation path and ``Policy.preprocess``.

numpy and OpenCV only: ``policy.py`` imports it, so it must import nothing of the server (or of the policy).
"""

from __future__ import annotations

import cv2
import numpy as np

_SOF_MARKERS = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}  # frame headers (DHT, JPG, DAC excluded)
_IMREAD_RGB = getattr(cv2, "IMREAD_COLOR_RGB", None)  # OpenCV >= 4.10 decodes straight to RGB (~35 us less)


def jpeg_dimensions(data: bytes) -> tuple[int, int]:
    """(height, width) from a JPEG's frame header, read without decoding. Raises ValueError naming the defect."""
    if data[:2] != b"\xff\xd8":
        raise ValueError("not a JPEG (no start-of-image marker)")
    i = 2
    while i + 4 <= len(data):
        if data[i] != 0xFF:
            raise ValueError(f"corrupt JPEG: expected a marker at byte {i}")
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in _SOF_MARKERS:
            if i + 9 > len(data):
                break
            return int.from_bytes(data[i + 5 : i + 7], "big"), int.from_bytes(data[i + 7 : i + 9], "big")
        if marker in (0xDA, 0xD9):  # scan data or end of image before any frame header
            break
        i += 2 + int.from_bytes(data[i + 2 : i + 4], "big")
    raise ValueError("corrupt JPEG: no frame header")


def decode_jpeg(data: bytes, max_side: int) -> np.ndarray:
    """JPEG bytes -> HxWx3 uint8 RGB; the claimed size is checked before anything is allocated."""
    height, width = jpeg_dimensions(data)
    if not (1 <= height <= max_side and 1 <= width <= max_side):
        raise ValueError(f"JPEG claims {height}x{width} pixels; each side must be 1..{max_side}")
    if not data.rstrip(b"\x00").endswith(b"\xff\xd9"):
        raise ValueError("JPEG is truncated (no end-of-image marker)")
    buffer = np.frombuffer(data, dtype=np.uint8)
    if _IMREAD_RGB is not None:
        rgb = cv2.imdecode(buffer, _IMREAD_RGB)
    else:
        bgr = cv2.imdecode(buffer, cv2.IMREAD_COLOR)
        rgb = None if bgr is None else cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    if rgb is None:
        raise ValueError("corrupt JPEG: the decoder rejected it")
    return rgb


def check_image(image: object, max_side: int | None = None) -> np.ndarray:
    """``image`` if it is an HxWx3 uint8 array with each side 1..``max_side`` (None: any size from 1).

    Raises ValueError saying what is wrong ("must be uint8, got dtype <f4"); the caller names the image.
    Returns ``image`` itself, never a copy: decoded wire arrays are read-only views of their frame and flipped
    frames (LIBERO's img[::-1, ::-1]) have negative strides, and both are fine as they are, because the policy
    copies every frame once, into its staging buffer for the device.
    """
    if not isinstance(image, np.ndarray):
        raise ValueError(f"is a {type(image).__name__}, not a numpy array")
    if image.dtype != np.uint8:
        raise ValueError(f"must be uint8, got dtype {image.dtype.str}")
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"must be HxWx3, got shape {list(image.shape)}")
    height, width = image.shape[:2]
    if min(height, width) < 1 or (max_side is not None and max(height, width) > max_side):
        sides = f"1..{max_side}" if max_side is not None else "at least 1"
        raise ValueError(f"is {height}x{width}; each side must be {sides}")
    return image
