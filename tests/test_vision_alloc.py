"""Fast mode allocates nothing frame-sized per detect() call once warm (tracemalloc)."""
from __future__ import annotations

from firmware.config import load_config, replace
from firmware.vision import LineDetector
from tests.support import alloc_per_call
from tests.synth_frames import line_frame, rect

PER_CALL_LIMIT = 4096   # bytes: Python floats and OpenCV's small stats table, nothing image-sized


def test_fast_detect_peak_growth_per_call_is_tiny() -> None:
    cfg = load_config()
    frame = line_frame(curvature=5e-4, noise=4.0, distractors=[rect((500, 90), (40, 30))]).frame
    worst = alloc_per_call(LineDetector(cfg, mode="fast"), frame, calls=40)
    assert worst < PER_CALL_LIMIT, f"{worst} bytes per detect()"


def test_fast_detect_with_several_profiles_stays_small() -> None:
    cfg = replace(load_config(), "vision", detect=("yellow", "red", "blue"))
    frame = line_frame(distractors=[rect((500, 90), (40, 30), "red")]).frame
    worst = alloc_per_call(LineDetector(cfg, mode="fast"), frame, calls=40)
    assert worst < PER_CALL_LIMIT, f"{worst} bytes per detect()"


def test_paper_mode_does_allocate_so_the_probe_can_see_it() -> None:
    # The probe must be able to fail: paper mode's contours and band arrays show up in it.
    frame = line_frame(curvature=5e-4).frame
    worst = alloc_per_call(LineDetector(load_config(), mode="paper"), frame, calls=5)
    assert worst > PER_CALL_LIMIT
