"""The detector on a camera's own bytes (MJPEG, YUYV, YUV420) finds what it finds on the BGR frame.

Every scene is encoded the way the camera would send it: a JPEG at quality 80 (OpenCV's libjpeg
encoder), YUYV 4:2:2 in BT.601 studio range (OpenCV's encoder, as a UVC camera sends it), and
YUV420 (I420) in full range, scaled down by the ISP (here: INTER_AREA), as Picamera2's `lores`
stream delivers it — that one is encoded by hand so the sampler's matrix is checked against an
independent one.
"""
from __future__ import annotations

import math
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from firmware.config import load_config
from firmware.vision import LineDetector, VisionError
from firmware.vision.sampler import reduced_scale
from tests.synth_frames import i420_planes, line_frame
from tests.test_vision_detect import SCENES

CFG = load_config()
TOL_PX = 2.0          # the bound: centroid within 2 px of the BGR path, same `found`
# A JPEG decoded at 1/4 has its 4:2:0 chroma at 1/8 of the frame; on a line dimmed near the
# profile's V floor (gradient_y) the blurred edge keeps a little more at one end than the full
# decode does (2.2 px; 1/2-scale decode: 3.3 px). Measured, docs/vision.md.
JPEG_TOL_PX = {"gradient_y": 2.5}
# Picamera2's lores stream is another image (scaled by the ISP, 4:2:0 chroma at 1/4 of the frame):
# against the full BGR frame it was made from it stays within 2.4 px on these scenes (curves,
# the motion-blurred one); the 2 px bound is for the USB camera's own formats above.
LORES_TOL_PX = 2.5
# the replay folder's frames (tests/synth_frames.make_frames) and bare floor
SCENES = {**SCENES, **{f"replay_{k}": dict(offset=20.0 * (k - 3)) for k in range(7)},
          "floor": dict(line=False)}


def jpeg(frame: np.ndarray, quality: int = 80) -> np.ndarray:
    ok, buf = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, quality])
    assert ok
    return buf


def yuyv(frame: np.ndarray) -> np.ndarray:
    """H×2W YUYV bytes, the shape the v4l2 backend hands over."""
    return cv2.cvtColor(frame, cv2.COLOR_BGR2YUV_YUY2).reshape(frame.shape[0], -1)


def i420_full_range(frame: np.ndarray, scale: int) -> np.ndarray:
    """I420 (Y, U, V planes) in JPEG full range (BT.601), at 1/scale: what the ISP's lores gives."""
    h, w = frame.shape[0] // scale, frame.shape[1] // scale
    planes = i420_planes(frame, (w, h))
    return np.concatenate([p.ravel() for p in planes]).reshape(-1, w)


def _same(ref, det, name: str, tol: float = TOL_PX) -> None:
    assert det.found == ref.found, name
    if ref.found:
        err = math.hypot(det.cx - ref.cx, det.cy - ref.cy)
        assert err <= tol, f"{name}: {err:.2f} px from the BGR path"


def _pos(det) -> SimpleNamespace:
    return SimpleNamespace(found=det.found, cx=det.cx, cy=det.cy)


@pytest.mark.parametrize("mode", ["fast", "paper"])
@pytest.mark.parametrize("name", sorted(SCENES))
def test_every_encoding_finds_what_the_bgr_path_finds(name: str, mode: str) -> None:
    """Each camera buffer against the BGR path fed what that camera's frame decodes to: the JPEG
    decoded in full, the YUYV frame converted in full; the ISP's half-size YUV420 against the
    full BGR frame it was scaled from."""
    frame = line_frame(seed=3, **SCENES[name]).frame
    bgr, enc = LineDetector(CFG, mode=mode), LineDetector(CFG, mode=mode)
    buf = jpeg(frame)
    ref = _pos(bgr.detect(cv2.imdecode(buf, cv2.IMREAD_COLOR)))
    _same(ref, enc.detect_encoded(buf, "MJPG"), name + " MJPG", JPEG_TOL_PX.get(name, TOL_PX))
    raw = yuyv(frame)
    ref = _pos(bgr.detect(cv2.cvtColor(raw.reshape(480, 640, 2), cv2.COLOR_YUV2BGR_YUYV)))
    _same(ref, enc.detect_encoded(raw, "YUYV"), name + " YUYV")
    ref = _pos(bgr.detect(frame))
    _same(ref, enc.detect_encoded(i420_full_range(frame, 2), "YU12"), name + " YU12 1/2",
          LORES_TOL_PX)


def test_a_quarter_size_yuv420_blurs_a_thin_tapering_line() -> None:
    """Why the picamera2 backend asks for lores at half size: at a quarter the 4:2:0 chroma is at
    1/8 of the frame, and a line tapering to 18 px at the top is seen wider there (docs/vision.md)."""
    frame = line_frame(seed=3, **SCENES["curve_right"]).frame
    ref = LineDetector(CFG).detect(frame)
    rx, ry = ref.cx, ref.cy
    det = LineDetector(CFG)
    half = det.detect_encoded(i420_full_range(frame, 2), "YU12")
    err_half = math.hypot(half.cx - rx, half.cy - ry)
    quarter = det.detect_encoded(i420_full_range(frame, 4), "YU12")
    err_quarter = math.hypot(quarter.cx - rx, quarter.cy - ry)
    assert err_half <= TOL_PX < 3 * TOL_PX < err_quarter


def test_fast_mode_decodes_the_jpeg_at_a_quarter_and_paper_mode_in_full() -> None:
    assert reduced_scale(4) == 4 and reduced_scale(6) == 2 and reduced_scale(3) == 1
    assert reduced_scale(16) == 8
    assert LineDetector(CFG, mode="fast").jpeg_scale == 4
    assert LineDetector(CFG, mode="paper").jpeg_scale == 1


@pytest.mark.parametrize("scale", [1, 2, 4])
def test_each_jpeg_scale_keeps_the_detection(scale: int) -> None:
    det, ref = LineDetector(CFG), LineDetector(CFG)
    det.jpeg_scale = scale
    for name in ("curve_left", "slanted", "noise", "thin"):
        buf = jpeg(line_frame(seed=1, **SCENES[name]).frame)
        _same(_pos(ref.detect(cv2.imdecode(buf, cv2.IMREAD_COLOR))), det.detect_encoded(buf, "MJPG"),
              f"{name} at 1/{scale}")


def test_encoded_angle_and_steering_use_the_camera_frame() -> None:
    frame = line_frame(seed=2, **SCENES["slanted"]).frame
    ref = LineDetector(CFG).detect(frame)
    ref_angle, ref_steer = ref.angle_deg, ref.steering
    det = LineDetector(CFG).detect_encoded(i420_full_range(frame, 2), "YU12")
    assert det.angle_deg == pytest.approx(ref_angle, abs=0.5)
    assert det.steering == pytest.approx(ref_steer, abs=0.5)


def test_a_broken_jpeg_is_a_frame_without_a_line_and_bytes_after_its_end_are_ignored() -> None:
    frame = line_frame(seed=4).frame
    det = LineDetector(CFG)
    buf = np.zeros(640 * 480, np.uint8)             # the camera's buffer: bigger than a frame
    enc = jpeg(frame).ravel()
    buf[:enc.size] = enc
    buf[enc.size:enc.size + 100] = 7                # the previous frame's tail
    assert det.detect_encoded(buf, "MJPG").found
    assert not det.detect_encoded(np.full(5000, 3, np.uint8), "MJPG").found
    assert math.isnan(det.detection.cx) and math.isnan(det.detection.steering)


def test_unknown_encoding_is_refused() -> None:
    with pytest.raises(VisionError, match="unknown camera encoding 'RGGB'"):
        LineDetector(CFG).detect_encoded(np.zeros(10, np.uint8), "RGGB")
