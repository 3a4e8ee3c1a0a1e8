"""The console's live view drawing and its "sample the tape" tool, on a synthetic frame."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from firmware.config import load_config
from firmware.console.tune import sample_range, tune_values
from firmware.console.view import MASK, PICTURE, LiveView, render
from firmware.snapshot import SnapshotBuffer, VehicleSnapshot
from firmware.taps import FrameTap

YELLOW_BGR = (0, 220, 230)


def _frame() -> np.ndarray:
    f = np.full((480, 640, 3), 128, np.uint8)          # grey floor
    f[:, 280:360] = YELLOW_BGR                          # the tape, straight up the middle
    return f


def _view(cfg, frame) -> LiveView:
    tap = FrameTap(2, 480, 640)
    tap.offer(frame, 123, 1)
    return LiveView(lambda: cfg, SnapshotBuffer(cfg.vision.bands), tap, 480, 640)


def test_sampling_the_tape_proposes_a_range_that_holds_it():
    cfg = load_config()
    out = sample_range(_view(cfg, _frame()), cfg, (0.45, 0.4, 0.1, 0.2))
    hue = int(cv2.cvtColor(np.uint8([[YELLOW_BGR]]), cv2.COLOR_BGR2HSV)[0, 0, 0])
    assert out["ok"], out
    assert out["profile"] == "yellow" and out["region"] == [288, 192, 64, 96]
    assert out["range"]["h"][0] <= hue <= out["range"]["h"][1]
    # the rest holds the tape outside the box too (~11 % of the frame), which the range accepts
    assert out["accepts_sample"] >= 0.9 and 0.86 <= out["rejects_rest"] <= 0.9


def test_sampling_the_floor_is_refused_with_calibrates_reason():
    cfg = load_config()
    out = sample_range(_view(cfg, _frame()), cfg, (0.0, 0.0, 0.2, 0.2))
    assert not out["ok"] and out["error"].startswith("sample: the region holds no coloured pixels")
    out = sample_range(_view(cfg, _frame()), cfg, (0.5, 0.5, 0.0, 0.0))
    assert not out["ok"] and "drag a box" in out["error"]


def test_the_view_draws_the_mask_and_the_detection():
    cfg = load_config()
    s = VehicleSnapshot(cfg.vision.bands)               # nothing found: NaN everywhere
    img = render(_frame(), s, cfg, MASK)
    assert img.shape == (360, 480, 3)                   # [console] view_width = 480
    assert (img[300, 220] == 255).all() and (img[100, 20] == 0).all()   # tape white, floor black
    s.found, s.cx, s.cy, s.ctl_steering_deg = True, 320.0, 240.0, 0.0
    pic = render(_frame(), s, cfg, PICTURE)
    b, g, r = (int(v) for v in pic[180, 240])           # the centroid's red cross (320, 240) × 0.75
    assert r > 200 and g < 60 and b < 60


def test_tuning_values_list_every_profile_and_the_mount():
    v = tune_values(load_config())
    assert v["colors"]["yellow"] == {"h": [20, 39], "s": [102, 255], "v": [102, 255]}
    assert v["keys"]["camera.mount_pitch_deg"] == 40.0 and v["keys"]["steering.output_range_deg"] == [-30.0, 30.0]


def test_console_runs_need_the_vehicle_program():
    from tests.hil_sim.rig import UsageError, run_once
    from tests.hil_sim.console import console_tables
    from tests.hil_sim.course import load_course
    from tests.hil_sim.faults import parse_faults
    cfg = load_config()
    tables, password = console_tables(cfg, 8123)
    assert tables["console"] == {"enabled": True, "bind": "127.0.0.1", "port": 8123,
                                 "password": password} and len(password) >= 12
    with pytest.raises(UsageError, match="^--console: the browser console is part of the vehicle"):
        run_once(load_course(None), cfg, "ains", 0.5, parse_faults(""), vehicle="inproc",
                 wait_arm=True, vehicle_tables=tables)


def test_the_console_is_not_enabled_without_a_password(tmp_path):
    from firmware.config import ConfigError
    overlay = tmp_path / "o.toml"
    overlay.write_text("[console]\nenabled = true\n")
    with pytest.raises(ConfigError) as e:
        load_config(None, overlay)
    assert str(e.value) == (f"{overlay}: [console] enabled: true, but no [console] password is "
                            f"set (set one, or enabled = false)")
    assert not load_config().console.enabled          # the shipped config: off
