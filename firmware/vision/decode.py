"""A camera's own buffer (MJPG, YUYV, YU12) as a full-size BGR frame, for whoever needs the whole
picture: paper mode, and the loop's frame readers (the mission's fork sensor, a steering law that
reads pixels, the recorder and console taps). The fast detector never calls this: it samples the
buffer itself (firmware/vision/sampler.py)."""
from __future__ import annotations

import cv2
import numpy as np

ENCODINGS = ("MJPG", "YUYV", "YU12")   # camera buffers besides BGR frames ("BGR3")
_TO_BGR = {"YUYV": cv2.COLOR_YUV2BGR_YUYV, "YU12": cv2.COLOR_YUV2BGR_I420}


def to_bgr(data: np.ndarray, encoding: str, dst: np.ndarray) -> bool:
    """Fill `dst` (H×W×3, the camera size) from `data`; False when a JPEG does not decode.
    A smaller frame (Picamera2's lores stream) is scaled up to `dst`'s size."""
    if encoding == "MJPG":
        img = cv2.imdecode(data, cv2.IMREAD_COLOR)       # OpenCV has no dst= for imdecode
        if img is None:
            return False
    elif encoding == "YUYV":
        img = cv2.cvtColor(data.reshape(data.shape[0], -1, 2), _TO_BGR[encoding])
    else:
        img = cv2.cvtColor(data, _TO_BGR[encoding])
    if img.shape != dst.shape:
        cv2.resize(img, (dst.shape[1], dst.shape[0]), dst=dst, interpolation=cv2.INTER_LINEAR)
    else:
        np.copyto(dst, img)
    return True
