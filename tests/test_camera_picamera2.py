"""The `picamera2` backend's logic against a stand-in of the Picamera2 calls it makes
(tests/picamera2_standin.py): the ISP configuration it asks for, the lores bytes it hands the
detector, the exposure / white-balance lock, the newest-frame rule, and its errors."""
from __future__ import annotations

import math
import time

import pytest

from firmware.config import ConfigError, load_config, replace
from firmware.hal.camera import CameraError, camera_class
from firmware.vision import LineDetector
from tests import picamera2_standin as standin
from tests.synth_frames import line_frame

CFG = load_config()


def cam_cfg(**kw):
    return replace(CFG, "camera", **{"backend": "picamera2", "device": "0", **kw}).camera


@pytest.fixture
def camera():
    standin.Picamera2.instances.clear()
    standin.Picamera2.give_size = None
    standin.Picamera2.scene = line_frame(angle_deg=12, offset=-40, seed=2).frame
    opened = []

    def make(**kw):
        cam = camera_class("picamera2")(cam_cfg(**kw), time.monotonic_ns,
                                        picamera2_module=standin.picamera2,
                                        libcamera_module=standin.libcamera)
        opened.append(cam)
        cam.open()
        return cam
    yield make
    for cam in opened:
        cam.close()


def _next(cam, frame, timeout=5.0) -> int:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        ts = cam.grab_into(frame)
        if ts:
            return ts
        time.sleep(0.002)
    raise AssertionError("no frame")


def test_it_asks_the_isp_for_a_small_yuv420_stream_without_a_queue(camera):
    cam = camera()
    pc = standin.Picamera2.instances[-1]
    assert pc.index == 0 and pc.started
    c = pc.config
    assert c["lores"] == {"size": (320, 240), "format": "YUV420"}
    assert c["main"] == {"size": (640, 480)}
    assert c["colour_space"].name == "sYCC" and c["queue"] is False and c["buffer_count"] == 2
    assert c["controls"]["FrameRate"] == CFG.camera.fps
    assert cam.encoding == "YU12" and cam.frame_buffer().shape == (360, 320)
    assert camera(lores_scale=4).frame_buffer().shape == (180, 160)


def test_lores_bytes_give_the_detection_of_the_full_frame(camera):
    cam = camera()
    frame = cam.frame_buffer()
    _next(cam, frame)
    det = LineDetector(CFG).detect_encoded(frame, cam.encoding)
    ref = LineDetector(CFG).detect(standin.Picamera2.scene)
    assert det.found and ref.found
    assert math.hypot(det.cx - ref.cx, det.cy - ref.cy) <= 2.5     # tests/test_vision_encoded.py
    assert frame[0, 0] > 0                                           # the padding was dropped:
    assert (frame[1:240, 318:320] != 77).all()                       # no junk at the row ends


def test_exposure_and_white_balance_lock_after_the_settling_time(camera):
    cam = camera(lock_after_s=0.05)
    pc = standin.Picamera2.instances[-1]
    frame = cam.frame_buffer()
    deadline = time.monotonic() + 5
    while not cam.locked and time.monotonic() < deadline:
        _next(cam, frame)
    assert cam.locked["AnalogueGain"] == 2.0 and cam.locked["ColourGains"] == (1.6, 1.9)
    assert cam.locked["ExposureTime"] > 9000                         # the value AE settled on
    assert pc.controls == [{"AeEnable": False, "AwbEnable": False, **cam.locked}]
    for _ in range(3):
        _next(cam, frame)
    assert len(pc.controls) == 1                                     # locked once


def test_lock_after_zero_keeps_auto_exposure(camera):
    cam = camera(lock_after_s=0.0)
    frame = cam.frame_buffer()
    for _ in range(5):
        _next(cam, frame)
    assert standin.Picamera2.instances[-1].controls == [] and cam.locked == {}


def test_the_newest_frame_wins_and_none_is_handed_over_twice(camera):
    cam = camera()
    pc = standin.Picamera2.instances[-1]
    frame = cam.frame_buffer()
    _next(cam, frame)
    time.sleep(0.1)                                   # ~10 frames come while the loop is busy
    _next(cam, frame)
    assert frame[0, 0] >= (pc.frames - 2) % 256       # one of the newest, not the next queued
    assert pc.outstanding <= 1                        # every request went back to the camera
    cam.close()
    assert pc.closed and not pc.started


def test_a_lores_size_the_isp_will_not_give_is_named(camera):
    standin.Picamera2.give_size = (336, 240)
    with pytest.raises(CameraError, match="the ISP gives lores 336x240, \\[camera\\] lores_scale "
                                          "asks for 320x240"):
        camera()
    assert standin.Picamera2.instances[-1].closed


def test_without_picamera2_installed_the_error_says_how_to_install_it():
    cam = camera_class("picamera2")(cam_cfg(), time.monotonic_ns)
    with pytest.raises(CameraError, match="cannot import picamera2 .*sudo apt install "
                                          "python3-picamera2"):
        cam.open()


@pytest.mark.parametrize("value, why", [(3, "must be 1, 2, 4 or 8"), (8, "divide"),
                                        (0, "")])
def test_a_bad_lores_scale_is_one_config_error_naming_the_key(tmp_path, value, why):
    f = tmp_path / "c.toml"
    f.write_text(f'[camera]\nbackend = "picamera2"\nlores_scale = {value}\n')
    with pytest.raises(ConfigError, match=r"lores_scale") as err:
        load_config(f)
    assert "\n" not in str(err.value) and why in str(err.value)


def test_a_bad_lock_time_is_one_config_error_naming_the_key(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text('[camera]\nbackend = "picamera2"\nlock_after_s = -1\n')
    with pytest.raises(ConfigError, match=r"lock_after_s"):
        load_config(f)
