"""The camera's own bytes in a preallocated buffer: what a raw-bytes backend stores per frame.

    raw = RawFrames("MJPG", 640, 480)
    raw.buffer()                 # a zeroed buffer of the encoding's layout (the loop's, a slot)
    n = raw.store(slot, img)     # copy one frame as the driver handed it over; its byte count

MJPG frames vary in size: a 1-D buffer of `MAX_JPEG_BYTES_PER_PIXEL` per pixel holds any frame a
UVC camera sends at that size (V4L2's sizeimage is W·H·2 at most for MJPEG on common drivers), and
the JPEG decoder stops at the frame's end marker, so the previous frame's tail never matters.
YUYV is always H×2W. Any shape the driver hands over works (OpenCV returns a 1×N row for
compressed data and H×W×2 for YUYV): only the byte count is checked.
"""
from __future__ import annotations

import numpy as np

MAX_JPEG_BYTES_PER_PIXEL = 2
RAW_ENCODINGS = ("MJPG", "YUYV")


class RawFrameError(ValueError):
    """A frame the buffer cannot hold as this encoding (its message says what came instead)."""


class RawFrames:
    """Buffers and the copy rule of one raw encoding at one frame size."""

    __slots__ = ("encoding", "width", "height", "_shape")

    def __init__(self, encoding: str, width: int, height: int) -> None:
        if encoding not in RAW_ENCODINGS:
            raise RawFrameError(f"no raw bytes for {encoding!r} (have {', '.join(RAW_ENCODINGS)})")
        self.encoding, self.width, self.height = encoding, width, height
        self._shape = ((width * height * MAX_JPEG_BYTES_PER_PIXEL,) if encoding == "MJPG"
                       else (height, 2 * width))

    def buffer(self) -> np.ndarray:
        return np.zeros(self._shape, np.uint8)

    def store(self, dst: np.ndarray, img: np.ndarray) -> int:
        """Copy the driver's frame `img` into `dst` (from `buffer`); the frame's byte count."""
        n = img.size
        if img.dtype != np.uint8:
            raise RawFrameError(f"got {img.dtype} samples, not the camera's bytes")
        flat = dst.reshape(-1)
        if self.encoding == "YUYV":
            if n != flat.size:
                raise RawFrameError(f"a YUYV frame of {n} bytes, {self.width}x{self.height} "
                                    f"needs {flat.size}")
            np.copyto(flat, img.reshape(-1))
            return n
        if n > flat.size or n < 4 or img.reshape(-1)[0] != 0xFF or img.reshape(-1)[1] != 0xD8:
            raise RawFrameError(f"not a JPEG frame that fits ({n} bytes, buffer {flat.size})")
        np.copyto(flat[:n], img.reshape(-1))
        return n
