"""tools/calibrate.py: HSV ranges from sample frames, circular hue, lighting generalisation, errors."""
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from firmware.config import load_config
from tests.synth_frames import TAPE_REGION, tape_frame, tape_hsv, write_frames
from tools.hsv_stats import circular_hue, fit_range, in_range

ROOT = Path(__file__).resolve().parent.parent


def run(*args):
    return subprocess.run([sys.executable, str(ROOT / "tools/calibrate.py"), *map(str, args)],
                          capture_output=True, text=True, cwd=ROOT, timeout=120)


def test_circular_hue_mean_straddles_zero():
    h = np.array([176, 177, 178, 179, 0, 1, 2, 3], np.uint8)
    st = circular_hue(h, 2.0)
    assert min(st.mean, 180 - st.mean) < 1.0
    assert st.lo > st.hi, "a range round 0 must wrap"
    assert in_range(np.stack([h, np.full(8, 200), np.full(8, 200)], 1),
                    {"h": [st.lo, st.hi], "s": [0, 255], "v": [0, 255]}).all()


def test_region_calibration_generalises_to_other_lighting(tmp_path):
    yellow = (40, 200, 220)
    bright = [tape_frame(yellow, 1.0, 0.0, s) for s in range(3)]
    # stated tolerance: the tape up to 20 % dimmer, with a ±20 % left-right gradient
    dim = [tape_frame(yellow, 0.8, 0.2, 10 + s) for s in range(3)]
    src = write_frames(tmp_path, "bright", bright)
    overlay = tmp_path / "overlay.toml"
    overlay.write_text("[loop]\nspeed_m_s = 0.7\n")
    r = run("--images", src, "--region", ",".join(map(str, TAPE_REGION)), "--k", "3", "--name", "yellow",
            "--write", overlay, "--figures", tmp_path / "fig")
    assert r.returncode == 0, r.stderr
    assert "accepts" in r.stdout and "rejects" in r.stdout
    cfg = load_config(overlay=overlay)
    assert cfg.loop.speed_m_s == 0.7, "other keys of the overlay are kept"
    prof = cfg.vision.colors["yellow"]
    rng = {"h": list(prof.h), "s": list(prof.s), "v": list(prof.v)}
    # generalisation: the range found under bright light accepts the tape under dim, graded light
    accepted_dim = in_range(tape_hsv(dim), rng).mean()
    assert accepted_dim >= 0.90, accepted_dim
    # and rejects the grey floor
    floor = cv2.cvtColor(dim[0], cv2.COLOR_BGR2HSV)[:, 400:].reshape(-1, 3)
    assert in_range(floor, rng).mean() < 0.01
    assert (tmp_path / "fig/yellow_histograms.png").stat().st_size > 1000
    assert (tmp_path / "fig/yellow_pdf.png").stat().st_size > 1000


def test_red_wraps_round_zero(tmp_path):
    rng = np.random.default_rng(3)
    frames = []
    for s in range(2):
        f = tape_frame((30, 30, 200), 1.0, 0.0, s)
        # push the tape's hue either side of 0: some pixels slightly magenta, some slightly orange
        hsv = cv2.cvtColor(f, cv2.COLOR_BGR2HSV).astype(np.int16)
        tape = hsv[:, :, 1] > 100
        hsv[:, :, 0][tape] = (rng.integers(-4, 5, tape.sum())) % 180
        frames.append(cv2.cvtColor(hsv.astype(np.uint8), cv2.COLOR_HSV2BGR))
    src = write_frames(tmp_path, "red", frames)
    overlay = tmp_path / "o.toml"
    r = run("--images", src, "--auto", "--name", "red", "--write", overlay, "--figures", tmp_path)
    assert r.returncode == 0, r.stderr
    assert "wraps" in r.stdout
    prof = load_config(overlay=overlay).vision.colors["red"]
    assert prof.wraps and prof.h[0] > 150 and prof.h[1] < 30


def test_region_without_colour_is_a_clear_error(tmp_path):
    src = write_frames(tmp_path, "grey", [tape_frame((40, 200, 220), 1.0, 0.0, 0)])
    r = run("--images", src, "--region", "500,10,50,50", "--figures", tmp_path)
    assert r.returncode == 2
    assert "no coloured pixels" in r.stderr and "Traceback" not in r.stderr


@pytest.mark.parametrize("args, words", [
    (["--region", "1,2,3"], "x,y,w,h"),
    (["--region", "600,400,100,100"], "outside"),
    (["--k", "0", "--auto"], "--k"),
])
def test_bad_arguments(tmp_path, args, words):
    src = write_frames(tmp_path, "f", [tape_frame((40, 200, 220))])
    r = run("--images", src, *args, "--figures", tmp_path)
    assert r.returncode == 2 and words in r.stderr and "Traceback" not in r.stderr


def test_missing_images_named(tmp_path):
    r = run("--images", tmp_path / "nope", "--auto")
    assert r.returncode == 2 and "nope" in r.stderr


def test_wide_hue_spread_takes_every_hue():
    h = np.random.default_rng(1).integers(0, 180, 5000).astype(np.uint8)
    st = circular_hue(h, 2.5)
    assert (st.lo, st.hi) == (0, 179)


def test_write_into_a_directory_is_a_clear_error(tmp_path):
    src = write_frames(tmp_path, "f", [tape_frame((40, 200, 220))])
    r = run("--images", src, "--auto", "--write", tmp_path, "--figures", tmp_path / "fig")
    assert r.returncode == 2 and "is a directory" in r.stderr and "Traceback" not in r.stderr


def test_fit_range_is_mean_plus_minus_k_sigma():
    px = np.stack([np.full(1000, 30), np.random.default_rng(0).normal(180, 10, 1000).clip(0, 255),
                   np.full(1000, 200)], 1)
    r = fit_range(px, 2.0)
    assert abs(r.s.mean - 180) < 1.5 and abs(r.s.std - 10) < 1.0
    assert r.s.lo == pytest.approx(r.s.mean - 2 * r.s.std, abs=1)
    assert r.h.lo == 30 and r.h.hi == 30
