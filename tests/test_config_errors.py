"""Config loader errors: one ConfigError line that names the file and the key."""
from __future__ import annotations

from pathlib import Path

import pytest

from firmware.config import DEFAULT_PATH, ConfigError, load_config

CASES = {
    # name: (overlay text, key text the message must name, words it must contain)
    "unknown_key": ("[vision]\nblurr = 3\n", "[vision] blurr", "unknown key"),
    "wrong_type": ("[vision]\nmin_area_px = \"big\"\n", "[vision] min_area_px", "integer"),
    "float_for_int": ("[vision]\nbands = 2.5\n", "[vision] bands", "integer"),
    "bool_for_int": ("[vision]\nfast_step = true\n", "[vision] fast_step", "integer"),
    "out_of_range": ("[vision]\nbands = 0\n", "[vision] bands", "out of range"),
    "even_kernel": ("[vision]\nblur_ksize = 4\n", "[vision] blur_ksize", "odd"),
    "min_gt_max": ("[vision.colors.yellow]\ns = [200, 100]\n", "[vision.colors.yellow] s", "min 200 > max 100"),
    "hue_out_of_range": ("[vision.colors.yellow]\nh = [20, 200]\n", "[vision.colors.yellow] h", "out of range"),
    "reversed_steering_input": ("[steering]\ninput_range_deg = [45, -45]\n", "[steering] input_range_deg",
                                "min 45.0 > max -45.0"),
    "reversed_steering_output": ("[steering]\noutput_range_deg = [30.0, -30.0]\n",
                                 "[steering] output_range_deg", "min 30.0 > max -30.0"),
    "equal_steering_ends": ("[steering]\ninput_range_deg = [10.0, 10.0]\n", "[steering] input_range_deg", "equal"),
    "list_length": ("[vision]\nroi = [0, 0, 640]\n", "[vision] roi", "4 values"),
    "unknown_section": ("[visoin]\nmode = \"fast\"\n", "[visoin]", "unknown section"),
    "bad_choice": ("[vision]\nmode = \"quick\"\n", "[vision] mode", "fast, paper"),
    "unknown_track": ("[vision]\ntrack = \"pink\"\n", "[vision] track", "pink"),
    "unknown_detect": ("[vision]\ndetect = [\"yellow\", \"mauve\"]\n", "[vision] detect", "mauve"),
    "roi_outside": ("[vision]\nroi = [600, 0, 100, 480]\n", "[vision] roi", "does not fit"),
    "bad_new_profile": ("[vision.colors.orange]\nh = [5, 19]\ns = [100, 255]\n",
                        "[vision.colors.orange] v", "missing"),
    "unknown_key_in_new_profile": ("[vision.colors.orange]\nh = [5, 19]\ns = [100, 255]\n"
                                   "v = [100, 255]\nhue = 3\n", "[vision.colors.orange] hue",
                                   "unknown key"),
    "section_not_a_table": ("steering = 3\n", "[steering]", "table"),
    "nan": ("[loop]\nspeed_m_s = nan\n", "[loop] speed_m_s", "finite"),
    "inf": ("[steering]\noutput_range_deg = [-30.0, inf]\n", "[steering] output_range_deg", "finite"),
    "rate_too_slow_for_watchdog": ("[loop]\nrate_hz = 3.0\n", "[loop] rate_hz", "command_timeout_ms"),
    "fps_too_slow_for_watchdog": ("[camera]\nfps = 3\n", "[camera] fps", "command_timeout_ms"),
    "timeout_too_short_for_rate": ("[drive]\ncommand_timeout_ms = 50\n[loop]\nrate_hz = 0.0\n",
                                   "[drive] command_timeout_ms", "control period"),
    "grip_frac_above_the_grip": ("[control]\ngrip_frac = 1.2\n", "[control] grip_frac", "out of range"),
    "grip_not_a_number": ("[control]\ngrip_m_s2 = \"sticky\"\n", "[control] grip_m_s2", "number"),
    "telemetry_too_slow": ("[drive]\ntelemetry_hz = 2\n", "[drive] telemetry_hz", "link_timeout_ms"),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_overlay_error_names_file_and_key(name: str, tmp_path: Path) -> None:
    text, key, words = CASES[name]
    overlay = tmp_path / f"{name}.toml"
    overlay.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_config(overlay=overlay)
    msg = str(info.value)
    assert "\n" not in msg
    assert msg.startswith(f"{overlay}: "), msg
    assert key in msg and words in msg, msg


def test_bad_toml_names_the_file(tmp_path: Path) -> None:
    bad = tmp_path / "broken.toml"
    bad.write_text("[vision\nmode = \"fast\"\n")
    with pytest.raises(ConfigError, match="broken.toml: not valid TOML"):
        load_config(bad)


def test_non_utf8_file_names_the_file(tmp_path: Path) -> None:
    bad = tmp_path / "latin1.toml"
    bad.write_bytes(b"[loop]\n# vitesse \xe9\nspeed_m_s = 0.5\n")
    with pytest.raises(ConfigError, match="latin1.toml: not UTF-8"):
        load_config(overlay=bad)


def test_missing_overlay_file_names_it(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"nothere\.toml: no such config file"):
        load_config(overlay=tmp_path / "nothere.toml")


def test_a_config_file_only_needs_the_keys_it_changes(tmp_path: Path) -> None:
    mine = tmp_path / "mine.toml"
    mine.write_text("[vision]\nmin_area_px = 900\nbands = 4\n")
    cfg = load_config(mine)
    assert cfg.vision.min_area_px == 900 and cfg.vision.bands == 4
    assert cfg.vision.fast_step == load_config().vision.fast_step
    assert cfg.sources == (str(DEFAULT_PATH), str(mine))


def test_overlay_may_add_a_colour_profile(tmp_path: Path) -> None:
    over = tmp_path / "orange.toml"
    over.write_text("[vision]\ntrack = \"orange\"\n[vision.colors.orange]\n"
                    "h = [5, 19]\ns = [100, 255]\nv = [100, 255]\n")
    cfg = load_config(overlay=over)
    assert cfg.vision.track == "orange" and cfg.vision.colors["orange"].h == (5, 19)
