"""Tuning from the page: which keys it may change, their current values, and "sample the tape".

Changes go through firmware/tuning.py (validated by the config loader, saved atomically to the
overlay) and `commands.retune` — the path MAVLink PARAM_SET takes, so the two cannot disagree.
"""
from __future__ import annotations

import re

import cv2
import numpy as np

from firmware.tuning import get_key

TUNABLE = re.compile(r"^(vision\.colors\.[A-Za-z0-9_]+\.[hsv]|vision\.(min_area_px|track)"
                     r"|camera\.(mount_height_m|mount_pitch_deg|mount_forward_m)"
                     r"|loop\.(speed_m_s|line_lost_timeout_s|line_lost_speed_factor)"
                     r"|steering\.(input_range_deg|output_range_deg)"
                     r"|drive\.(max_speed_m_s|accel_m_s2|decel_m_s2|wheel_kp|wheel_ki)"
                     r"|control\.(lookahead_m|lat_acc_m_s2)"
                     r"|gcs\.(manual_speed_m_s|manual_curvature_1pm))$")

SCALARS = ("vision.min_area_px", "camera.mount_height_m", "camera.mount_pitch_deg",
           "camera.mount_forward_m", "loop.speed_m_s", "loop.line_lost_timeout_s",
           "loop.line_lost_speed_factor", "steering.input_range_deg", "steering.output_range_deg",
           "drive.max_speed_m_s", "drive.accel_m_s2", "drive.decel_m_s2", "drive.wheel_kp",
           "drive.wheel_ki", "control.lookahead_m", "control.lat_acc_m_s2", "gcs.manual_speed_m_s",
           "gcs.manual_curvature_1pm")
SAMPLE_K = 2.5              # mean ± k·σ, as tools/calibrate.py's default
SAMPLE_V_MARGIN = 0.3       # V widened for other lighting (tools/calibrate.py --v-margin)


def _json(v):
    return list(v) if isinstance(v, tuple) else v


def tune_values(cfg) -> dict:
    """The page's tuning panel: every profile's H, S, V and the scalar keys, current values."""
    v = cfg.vision
    return {"track": v.track,
            "colors": {name: {"h": list(p.h), "s": list(p.s), "v": list(p.v)}
                       for name, p in v.colors.items()},
            "keys": {k: _json(get_key(cfg, k)) for k in SCALARS}}


def sample_range(view, cfg, box: tuple[float, float, float, float]) -> dict:
    """A box (fractions of the view) on the newest frame → the calibration statistics
    (firmware/vision/hsv_stats.py, as tools/calibrate.py uses them) → a proposed range for the
    tracked profile (not applied: the page applies it)."""
    from firmware.vision.hsv_stats import SampleError, check_coloured, fit_range, in_range
    frame = np.zeros((cfg.camera.height, cfg.camera.width, 3), np.uint8)
    if not view.newest_frame(frame):
        return {"ok": False, "error": "console: no camera frame yet"}
    fx, fy, fw, fh = box
    H, W = frame.shape[:2]
    x, y = int(max(0.0, min(1.0, fx)) * W), int(max(0.0, min(1.0, fy)) * H)
    w, h = int(max(0.0, fw) * W), int(max(0.0, fh) * H)
    w, h = min(w, W - x), min(h, H - y)
    if w < 2 or h < 2:
        return {"ok": False, "error": "console: drag a box of at least a few pixels over the tape"}
    hsv = cv2.cvtColor(frame, cv2.COLOR_BGR2HSV)
    inside = np.zeros((H, W), bool)
    inside[y:y + h, x:x + w] = True
    sample, rest = hsv[inside], hsv[~inside][::8]
    try:
        check_coloured(sample)
        rng = fit_range(sample, SAMPLE_K, SAMPLE_V_MARGIN)
    except (SampleError, ValueError) as exc:
        return {"ok": False, "error": f"sample: {exc}"}
    prof = rng.as_profile()
    accept = float(in_range(sample, prof).mean())
    reject = float(1.0 - in_range(rest, prof).mean()) if len(rest) else 1.0
    return {"ok": True, "profile": cfg.vision.track, "range": prof, "pixels": int(rng.pixels),
            "accepts_sample": round(accept, 3), "rejects_rest": round(reject, 3),
            "region": [x, y, w, h]}
