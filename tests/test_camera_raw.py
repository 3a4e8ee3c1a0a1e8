"""The camera's own bytes from the v4l2 backend to the detector, up to the device boundary.

There is no camera on the build machine, so the capture is a real OpenCV capture of an MJPEG AVI
file in raw mode (`CAP_PROP_FORMAT = -1`: OpenCV hands over each frame's JPEG bytes, as V4L2 does
with `CAP_PROP_CONVERT_RGB = 0`); from there on the backend's own capture thread, byte store
(`camera_bytes.RawFrames`), hand-over and the detector run as on the vehicle.
"""
from __future__ import annotations

import math
import time

import cv2
import numpy as np
import pytest

from firmware.config import load_config, replace
from firmware.hal.camera import CameraError
from firmware.hal.camera_bytes import RawFrameError, RawFrames
from firmware.hal.camera_v4l2 import V4l2Camera
from firmware.taps import FrameTap
from firmware.vision import LineDetector
from tests.support import PacedCapture
from tests.synth_frames import line_frame

CFG = load_config()


def cam_cfg(**kw):
    return replace(CFG, "camera", **{"backend": "v4l2", "device": "/dev/video0", **kw}).camera


def _clip(path, frames) -> None:
    wr = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25.0,
                         (frames[0].shape[1], frames[0].shape[0]))
    for f in frames:
        wr.write(f)
    wr.release()


def test_mjpeg_bytes_go_from_the_capture_thread_to_the_detector(tmp_path):
    scenes = [line_frame(offset=20.0 * (k - 3), seed=k).frame for k in range(7)]
    _clip(tmp_path / "clip.avi", scenes)

    class FileCamera(V4l2Camera):
        def _open_capture(self):
            return PacedCapture(tmp_path / "clip.avi", raw=True)

    cam = FileCamera(cam_cfg(pixel_format="MJPG"), time.monotonic_ns)
    assert cam.encoding == "MJPG"
    frame = cam.frame_buffer()
    assert frame.shape == (640 * 480 * 2,)
    cam.open()
    det, ref = LineDetector(CFG), LineDetector(CFG)
    seen = 0
    deadline = time.monotonic() + 10
    try:
        while time.monotonic() < deadline and seen < 5:
            if not cam.grab_into(frame):
                time.sleep(0.002)
                continue
            got = det.detect_encoded(frame, cam.encoding)
            want = ref.detect(cv2.imdecode(frame, cv2.IMREAD_COLOR))
            assert got.found and want.found
            assert math.hypot(got.cx - want.cx, got.cy - want.cy) <= 2.0
            seen += 1
    finally:
        cam.close()
    assert seen == 5


def test_a_driver_that_still_converts_is_named(tmp_path):
    _clip(tmp_path / "clip.avi", [np.zeros((48, 64, 3), np.uint8)] * 3)

    class Converting(V4l2Camera):
        def _open_capture(self):
            return PacedCapture(tmp_path / "clip.avi")

    cam = Converting(cam_cfg(pixel_format="YUYV", width=64, height=48), time.monotonic_ns)
    with pytest.raises(CameraError, match="converted to BGR although CAP_PROP_CONVERT_RGB = 0"):
        cam.open()


def test_other_fourccs_stay_bgr():
    cam = V4l2Camera(cam_cfg(pixel_format="BGR3"), time.monotonic_ns)
    assert cam.encoding == "BGR3" and cam.frame_buffer().shape == (480, 640, 3)


def test_raw_store_takes_any_shape_the_driver_gives_and_checks_the_bytes():
    yuyv = RawFrames("YUYV", 64, 48)
    dst = yuyv.buffer()
    assert dst.shape == (48, 128)
    img = cv2.cvtColor(np.full((48, 64, 3), 90, np.uint8), cv2.COLOR_BGR2YUV_YUY2)   # H×W×2
    assert yuyv.store(dst, img) == 64 * 48 * 2 and np.array_equal(dst, img.reshape(48, 128))
    assert yuyv.store(dst, img.reshape(1, -1)) == 64 * 48 * 2                      # 1×N
    with pytest.raises(RawFrameError, match="a YUYV frame of 100 bytes, 64x48 needs 6144"):
        yuyv.store(dst, np.zeros(100, np.uint8))
    mjpg = RawFrames("MJPG", 64, 48)
    dst = mjpg.buffer()
    ok, jpg = cv2.imencode(".jpg", np.full((48, 64, 3), 200, np.uint8))
    assert mjpg.store(dst, jpg.reshape(1, -1)) == jpg.size
    assert np.array_equal(dst[:jpg.size], jpg.ravel())
    with pytest.raises(RawFrameError, match="not a JPEG frame that fits"):
        mjpg.store(dst, np.zeros(50, np.uint8))
    with pytest.raises(RawFrameError, match="not a JPEG frame that fits"):
        mjpg.store(dst, np.full(64 * 48 * 3, 0xFF, np.uint8))
    with pytest.raises(RawFrameError, match="no raw bytes for 'H264'"):
        RawFrames("H264", 64, 48)


def test_the_frame_tap_carries_camera_bytes_and_its_reader_decodes_them():
    frame = line_frame(seed=5).frame
    tap = FrameTap(3, 480, 640)
    raw = RawFrames("YUYV", 640, 480)
    buf = raw.buffer()
    raw.store(buf, cv2.cvtColor(frame, cv2.COLOR_BGR2YUV_YUY2))
    tap.carry("YUYV", buf)
    tap.offer(buf, 123, 7)
    out = np.zeros((480, 640, 3), np.uint8)
    assert tap.read(0, out) and tap.time_of(0) == 123
    assert np.abs(out.astype(int) - frame).max() <= 4      # YUYV's rounding, chroma shared by 2
    assert not tap.read(1, out)
