"""`python -m firmware.vision`: JSON lines, per-file errors, config errors, --annotate."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import pytest

from tests.synth_frames import line_frame

ROOT = Path(__file__).resolve().parents[1]
KEYS = ["file", "found", "cx", "cy", "angle_deg", "steering", "area_px"]


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "firmware.vision", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=60)


@pytest.fixture(scope="module")
def images(tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("img")
    scenes = {"line.png": line_frame(offset=100), "none.jpg": line_frame(line=False),
              "red.png": line_frame(color="red", offset=-80)}
    out = {}
    for name, scene in scenes.items():
        cv2.imwrite(str(d / name), scene.frame)
        out[name] = d / name
    (d / "notes.txt").write_text("not an image\n")
    out["notes.txt"] = d / "notes.txt"
    return out


def test_one_json_line_per_image(images) -> None:
    r = run(str(images["line.png"]), str(images["none.jpg"]))
    assert r.returncode == 0, r.stderr
    lines = [json.loads(s) for s in r.stdout.splitlines()]
    assert [ln["file"] for ln in lines] == [str(images["line.png"]), str(images["none.jpg"])]
    for ln in lines:
        assert list(ln)[:len(KEYS)] == KEYS
    hit, miss = lines
    assert hit["found"] and abs(hit["cx"] - 420) < 2 and hit["angle_deg"] > 0 and hit["steering"] > 0
    assert hit["color"] == "yellow" and hit["area_px"] > 10000
    assert miss["found"] is False and miss["cx"] is None and miss["steering"] is None


def test_bad_file_gets_an_error_line_and_the_others_still_run(images, tmp_path) -> None:
    missing = tmp_path / "gone.png"
    r = run(str(images["notes.txt"]), str(images["line.png"]), str(missing))
    assert r.returncode != 0
    assert [json.loads(s)["file"] for s in r.stdout.splitlines()] == [str(images["line.png"])]
    errors = r.stderr.strip().splitlines()
    assert len(errors) == 2 and "Traceback" not in r.stderr
    assert str(images["notes.txt"]) in errors[0] and str(missing) in errors[1]


def test_color_and_mode_options(images) -> None:
    r = run("--color", "red", "--mode", "paper", str(images["red.png"]))
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["found"] and out["color"] == "red" and abs(out["cx"] - 240) < 2


def test_unknown_color_is_one_line_exit_2(images) -> None:
    r = run("--color", "pink", str(images["line.png"]))
    assert r.returncode == 2 and r.stdout == ""
    assert len(r.stderr.strip().splitlines()) == 1 and "pink" in r.stderr


def test_config_error_names_file_and_key_exit_2(images, tmp_path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[vision]\nblur_ksize = 4\n")
    r = run("--overlay", str(bad), str(images["line.png"]))
    assert r.returncode == 2 and r.stdout == "" and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert str(bad) in r.stderr and "blur_ksize" in r.stderr
    r = run("--config", str(tmp_path / "missing.toml"), str(images["line.png"]))
    assert r.returncode == 2 and "missing.toml" in r.stderr and "Traceback" not in r.stderr


def test_annotate_writes_a_png_per_image(images, tmp_path) -> None:
    out = tmp_path / "ann"
    r = run("--annotate", str(out), str(images["line.png"]), str(images["none.jpg"]))
    assert r.returncode == 0, r.stderr
    line = cv2.imread(str(out / "line.png"))
    src = cv2.imread(str(images["line.png"]))
    assert line is not None and line.shape == src.shape
    assert (line != src).any(axis=2).sum() > 1000, "nothing drawn on the overlay"
    assert cv2.imread(str(out / "none.png")) is not None


def test_a_directory_stands_for_the_images_in_it(images, tmp_path) -> None:
    folder = images["line.png"].parent
    r = run(str(folder))
    assert r.returncode == 0, r.stderr
    files = [json.loads(s)["file"] for s in r.stdout.splitlines()]
    assert files == [str(folder / n) for n in ("line.png", "none.jpg", "red.png")]   # not notes.txt
    (tmp_path / "empty").mkdir()
    r = run(str(tmp_path / "empty"), str(images["line.png"]))
    assert r.returncode == 1
    assert [json.loads(s)["file"] for s in r.stdout.splitlines()] == [str(images["line.png"])]
    assert r.stderr.strip() == ("firmware.vision: %s: a directory with no image files (.png, .jpg, "
                                ".jpeg, .bmp, .tif, .tiff, .webp, .ppm, .pgm, .pnm)" % (tmp_path / "empty"))
