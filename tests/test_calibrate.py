"""tools/calibrate.py: HSV ranges from sample frames, circular hue, lighting generalisation, errors."""
import re
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from firmware.config import load_config
from tests.synth_frames import TAPE_REGION, tape_frame, tape_hsv, write_frames
from firmware.vision.hsv_stats import circular_hue, fit_range, in_range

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


# ---- mixed frames, one-frame ranges, figures (issue 19 items 3 and 4) ----------------------------

class Result:
    def __init__(self, returncode: int, stdout: str, stderr: str) -> None:
        self.returncode, self.stdout, self.stderr = returncode, stdout, stderr


def main_in_process(capsys, *args) -> Result:
    """tools/calibrate.py's main() in this process (no interpreter start per call: faster)."""
    from tools.calibrate import main
    capsys.readouterr()
    rc = main([str(a) for a in args])
    out = capsys.readouterr()
    return Result(rc, out.out, out.err)


def _tan(frame: np.ndarray) -> np.ndarray:
    """The grey floor of tape_frame() turned tan (BGR 140, 180, 210): low saturation, not picked."""
    f = frame.astype(np.float32)
    floor = (f.std(axis=2, keepdims=True) < 25) & (f[..., :1] < 160)
    tan = np.array([140, 180, 210], np.float32) * (f.mean(axis=2, keepdims=True) / 120)
    return np.where(floor, tan, f).clip(0, 255).astype(np.uint8)


def test_auto_on_mixed_frames_refuses_and_names_the_odd_frames(tmp_path, capsys):
    # yellow tape, red tape and a patch of grass on a tan floor: the folder of mixed photos
    frames = [_tan(tape_frame(c, 1.0, 0.0, s)) for s, c in enumerate(
        [(40, 200, 220), (40, 200, 220), (30, 30, 200), (30, 30, 200), (40, 170, 50)])]
    src = write_frames(tmp_path, "mixed", frames)
    r = main_in_process(capsys, "--images", src, "--auto", "--write", tmp_path / "o.toml",
                        "--figures", tmp_path / "fig")
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "several colours" in r.stderr and "hue peaks at 27" in r.stderr
    assert "002.png (hue 0)" in r.stderr and "004.png (hue 58)" in r.stderr
    assert "--region or --mask" in r.stderr and "docs/calibrate.md" in r.stderr
    assert "h=" not in r.stdout and not (tmp_path / "o.toml").exists()
    assert (tmp_path / "fig/yellow_pick.png").exists(), "the pick image shows what --auto took"


def test_hue_spread_over_much_of_the_wheel_is_refused(tmp_path, capsys):
    rng = np.random.default_rng(0)
    frames = []
    for s in range(2):
        hsv = cv2.cvtColor(tape_frame((40, 200, 220), 1.0, 0.0, s), cv2.COLOR_BGR2HSV).astype(np.int16)
        tape = hsv[:, :, 1] > 100
        hsv[:, :, 0][tape] = rng.integers(10, 75, tape.sum())   # yellow-orange-green, no one colour
        frames.append(cv2.cvtColor(hsv.astype(np.uint8), cv2.COLOR_HSV2BGR))
    r = main_in_process(capsys, "--images", write_frames(tmp_path, "wide", frames), "--auto",
                        "--figures", tmp_path)
    assert r.returncode == 2 and "spreads over" in r.stderr and "of the 360° wheel" in r.stderr


def test_one_frame_too_narrow_for_the_others_is_said(tmp_path, capsys):
    frames = [tape_frame((40, 200, 220), 1.0, 0.0, s) for s in range(3)]
    frames.append(tape_frame((40, 200, 220), 0.35, 0.0, 9))      # the same tape in a dim corner
    r = main_in_process(capsys, "--images", write_frames(tmp_path, "light", frames), "--auto",
                        "--v-margin", "0", "--figures", tmp_path / "fig")
    assert r.returncode == 0, r.stderr
    assert "note: a range from 003.png alone would hold only 0% of the tape in the other 3 frames" \
        in r.stdout
    one = main_in_process(capsys, "--images", write_frames(tmp_path, "one", frames[:1]), "--auto",
                          "--figures", tmp_path)
    assert one.returncode == 0 and "the range comes from one frame" in one.stdout


def test_frames_the_range_does_not_hold_are_named():
    from tools.calibrate import frames_not_held
    bright = cv2.cvtColor(tape_frame((40, 200, 220), 1.0, 0.0, 0), cv2.COLOR_BGR2HSV)[200:300, 235:255]
    dim = cv2.cvtColor(tape_frame((40, 200, 220), 0.4, 0.0, 1), cv2.COLOR_BGR2HSV)[200:300, 235:255]
    samples = [bright.reshape(-1, 3), dim.reshape(-1, 3)]
    profile = fit_range(samples[0], 2.5).as_profile()
    notes = frames_not_held(samples, ["a.png", "b.png"], profile, 2.5, 0.0)
    assert any(n.startswith("warning: the range holds less than 80% of the tape in b.png (0%)")
               for n in notes), notes


def test_printed_bounds_add_up_and_the_pick_image_shows_the_blob(tmp_path, capsys):
    src = write_frames(tmp_path, "f", [tape_frame((40, 200, 220), g, 0.0, s)
                                       for s, g in enumerate((1.0, 0.9, 0.8))])
    r = main_in_process(capsys, "--images", src, "--auto", "--k", "2", "--v-margin", "0.3",
                        "--figures", tmp_path / "fig")
    assert r.returncode == 0, r.stderr
    line = next(ln for ln in r.stdout.splitlines() if ln.strip().startswith("V:"))
    num = r"(-?[\d.]+)"
    m = re.search(rf"V: {num} ± 2·{num} = \[{num}, {num}\] ± margin 0\.3·{num} = {num} → "
                  rf"\[{num}, {num}\] → \[(\d+), (\d+)\]", line)
    assert m, line
    mean, sd, a, b, _, pad, a2, b2, lo, hi = (float(v) for v in m.groups())
    assert a == pytest.approx(mean - 2 * sd, abs=0.06) and b == pytest.approx(mean + 2 * sd, abs=0.06)
    assert pad == pytest.approx(0.3 * mean, abs=0.06) and a2 == pytest.approx(a - pad, abs=0.1)
    assert lo == max(0, np.floor(a2)) and hi == min(255, np.ceil(b2)), "the bounds add up"
    assert f"v=[{int(lo)}, {int(hi)}]" in r.stdout
    pick = cv2.imread(str(tmp_path / "fig/yellow_pick.png"))
    tile = pick[:240, :320]
    magenta = (tile[:, :, 0] > 200) & (tile[:, :, 1] < 60) & (tile[:, :, 2] > 200)
    xs = np.nonzero(magenta)[1]
    assert len(xs) > 100 and 100 < xs.mean() < 150, "the outline sits on the tape (x ~ 120 at half size)"
