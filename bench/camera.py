"""Camera bytes → setpoint on the wire, per path, from a 640×480 frame as a camera sends it.

Each path starts from the bytes in memory (what the camera backend hands the loop) and ends when
the SETPOINT frame for the MCU is encoded (`protocol.frame.encode_setpoint`, COBS + CRC), with the
default steering law in between:

    full      OpenCV decodes the JPEG in full, fast detector on the BGR frame (the v4l2 backend
              before the camera's own bytes reached the detector)
    reduced   libjpeg decodes at the scale the fast detector samples (1/4), fast detector on that
    yuyv      the fast detector samples the YUYV bytes in place
    lores     Picamera2's half-size YUV420 stream (`[camera] lores_scale = 2`), sampled in place
    paper     the JPEG decoded in full, the paper's pipeline

Frames: the six bench scenes of bench/vision.py with the simulator renderer's sensor noise
(σ = 2.5 grey levels: noiseless synthetic frames compress far better than a camera's), as JPEG
at quality 80 (4:2:0, libjpeg's default) and as YUYV (BT.601 studio range, as UVC sends it). The
paths are interleaved in rounds so machine load hits them alike; one OpenCV thread.
"""
from __future__ import annotations

import time

import cv2
import numpy as np

from firmware.config import load_config
from firmware.controllers import make_controller
from firmware.protocol import setpoint_units
from firmware.protocol.frame import encode_setpoint
from firmware.vision import LineDetector
from tests.synth_frames import line_frame

SPECS = [dict(), dict(offset=-90, curvature=4e-4), dict(offset=120, angle_deg=-15),
         dict(curvature=-6e-4, distractors=[dict(kind="rect", center=(520, 90), size=(30, 20))]),
         dict(noise=6.0, gradient=0.3), dict(offset=40, motion_blur=9)]
SENSOR_NOISE = 2.5
ROUNDS, PER_ROUND, WARMUP = 6, 100, 20
PATHS = ("full", "reduced", "yuyv", "lores", "paper")
# The JPEG decode alone (camera_decode_us_p50_*): in full, at 1/4, and the floor no scale goes
# below (1/8, grey: the entropy decoding every scale does, with almost no IDCT or colour work).
DECODES = {"full": cv2.IMREAD_COLOR, "reduced": cv2.IMREAD_REDUCED_COLOR_4,
           "floor": cv2.IMREAD_REDUCED_GRAYSCALE_8}


def camera_frames() -> list[np.ndarray]:
    return [line_frame(seed=i, **{"noise": SENSOR_NOISE, **spec}).frame
            for i, spec in enumerate(SPECS)]


def _lores(frame: np.ndarray, scale: int = 2) -> np.ndarray:
    """The ISP's scaled YUV420 (I420) stream, via OpenCV's converter (studio range; the
    timing does not depend on the range)."""
    small = cv2.resize(frame, (frame.shape[1] // scale, frame.shape[0] // scale),
                       interpolation=cv2.INTER_AREA)
    return cv2.cvtColor(small, cv2.COLOR_BGR2YUV_I420)


def _paths(cfg):
    """name → (function of one input, the inputs it cycles through)."""
    frames = camera_frames()
    jpegs = [cv2.imencode(".jpg", f, [cv2.IMWRITE_JPEG_QUALITY, 80])[1] for f in frames]
    yuyv = [cv2.cvtColor(f, cv2.COLOR_BGR2YUV_YUY2).reshape(f.shape[0], -1) for f in frames]
    lores = [_lores(f) for f in frames]
    fast, paper = LineDetector(cfg, mode="fast"), LineDetector(cfg, mode="paper")
    ctl = make_controller(cfg)
    wire = bytearray(16)
    seq = [0]

    def send(det, t_ns: int) -> None:
        ctl.update(det, None, t_ns)
        speed, curv = setpoint_units(ctl.speed_m_s, ctl.curvature_1pm)
        seq[0] += 1
        encode_setpoint(wire, seq[0], speed, curv)

    t = time.monotonic_ns
    return {
        "full": (lambda b: send(fast.detect(cv2.imdecode(b, cv2.IMREAD_COLOR)), t()), jpegs),
        "reduced": (lambda b: send(fast.detect_encoded(b, "MJPG"), t()), jpegs),
        "yuyv": (lambda b: send(fast.detect_encoded(b, "YUYV"), t()), yuyv),
        "lores": (lambda b: send(fast.detect_encoded(b, "YU12"), t()), lores),
        "paper": (lambda b: send(paper.detect_encoded(b, "MJPG"), t()), jpegs),
        **{"decode_" + k: ((lambda b, f=f: cv2.imdecode(b, f)), jpegs) for k, f in DECODES.items()},
    }, jpegs


def measure() -> dict[str, float | int]:
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        paths, jpegs = _paths(load_config())
        names = PATHS + tuple("decode_" + k for k in DECODES)
        times: dict[str, list[int]] = {name: [] for name in names}
        for name in names:
            fn, inputs = paths[name]
            for i in range(WARMUP):
                fn(inputs[i % len(inputs)])
        for _ in range(ROUNDS):
            for name in names:
                fn, inputs = paths[name]
                for i in range(PER_ROUND):
                    b = inputs[i % len(inputs)]
                    t0 = time.perf_counter_ns()
                    fn(b)
                    times[name].append(time.perf_counter_ns() - t0)
    finally:
        cv2.setNumThreads(threads)
    out: dict[str, float | int] = {}
    for name in PATHS:
        us = np.array(times[name]) / 1e3
        out["camera_to_setpoint_us_p50_" + name] = round(float(np.percentile(us, 50)), 1)
        out["camera_to_setpoint_us_p99_" + name] = round(float(np.percentile(us, 99)), 1)
    for k in DECODES:
        out["camera_decode_us_p50_" + k] = round(float(np.median(times["decode_" + k])) / 1e3, 1)
    out["camera_reduced_speedup"] = round(out["camera_to_setpoint_us_p50_full"]
                                          / out["camera_to_setpoint_us_p50_reduced"], 2)
    out["camera_jpeg_bytes_mean"] = int(np.mean([j.size for j in jpegs]))
    return out
