"""Mission and calibration figures (docs/missions.md): stop-position error at station markers in
the full HIL run, and the accept/reject rates of an HSV range fitted by tools/calibrate.py.

Stops: the delivery course (two forks, three stations) with missions/delivery.toml, the vehicle
program as its own process and the MCU host build in lockstep, seeds 1–3 at 0.5 and 1.0 m/s: nine
stops per speed, error = reference point past the marker along the route (signed; mean and max of
the absolute values; `mission_stops_*` counts stops matched to a marker within 0.5 m,
`mission_stations_reached_*` those within the ±5 cm tolerance). Calibration: tools/calibrate.py
on three frames of yellow tape on a grey textured floor (tests/synth_frames.py tape_frame), a region
inside the tape, k = 3; its own report (sample accepted, rest rejected), then the fitted range
applied to the tape and the floor under other lighting: 20 % dimmer with a ±20 % gradient.
"""
from __future__ import annotations

import re
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

import cv2

from firmware.config import load_config
from tests.hil_sim.rig import run_once
from tests.hil_sim.course import load_course
from tests.hil_sim.faults import parse_faults
from tests.hil_sim.mcu_runner import build
from tests.synth_frames import TAPE_REGION, tape_frame, tape_hsv, write_frames
from firmware.vision.hsv_stats import in_range

ROOT = Path(__file__).resolve().parent.parent
MISSION = ROOT / "tests/hil_sim/missions/delivery.toml"
SEEDS = (1, 2, 3)
YELLOW = (40, 200, 220)


def _stops(tmp: Path) -> dict:
    build("host")
    course = load_course("delivery.json")
    out: dict = {}
    for speed in (0.5, 1.0):
        tag = f"{speed:g}".replace(".", "")            # 05, 1
        errs, missed, reached, expected = [], 0, 0, 0
        for seed in SEEDS:
            work = tmp / f"m{tag}-{seed}"
            work.mkdir()
            (work / "vehicle.toml").write_text('[mission]\nfile = "%s"\n' % MISSION)
            rep, _ = run_once(course, load_config(work / "vehicle.toml"), "ains", speed,
                              parse_faults(""), vehicle="process", seed=seed, workdir=work)
            got = [e for e in rep["stop_errors_m"] if e is not None]
            missed += rep["stations_expected"] - len(got)
            reached += rep["stations_reached"]           # stopped within the ±5 cm tolerance
            expected += rep["stations_expected"]
            errs += [abs(e) * 1000 for e in got]
        out[f"mission_stop_error_mm_mean_{tag}ms"] = round(statistics.mean(errs), 2) if errs else None
        out[f"mission_stop_error_mm_max_{tag}ms"] = round(max(errs), 2) if errs else None
        out[f"mission_stops_{tag}ms"] = len(errs)
        out[f"mission_stops_missed_{tag}ms"] = missed
        out[f"mission_stations_reached_{tag}ms"] = reached
        out[f"mission_stations_expected_{tag}ms"] = expected
    return out


def _calibration(tmp: Path) -> dict:
    bright = [tape_frame(YELLOW, 1.0, 0.0, s) for s in range(3)]
    dim = [tape_frame(YELLOW, 0.8, 0.2, 10 + s) for s in range(3)]
    src = write_frames(tmp, "bright", bright)
    overlay = tmp / "calib.toml"
    r = subprocess.run([sys.executable, str(ROOT / "tools/calibrate.py"), "--images", str(src),
                        "--region", ",".join(map(str, TAPE_REGION)), "--k", "3", "--name", "yellow",
                        "--write", str(overlay)], capture_output=True, text=True, cwd=ROOT, timeout=120)
    if r.returncode != 0:
        raise RuntimeError("calibrate.py failed: " + r.stderr.strip().splitlines()[-1])
    m = re.search(r"accepts ([\d.]+)% of the sample, rejects ([\d.]+)% of the rest", r.stdout)
    prof = load_config(overlay=overlay).vision.colors["yellow"]
    rng = {"h": list(prof.h), "s": list(prof.s), "v": list(prof.v)}
    floor = cv2.cvtColor(dim[0], cv2.COLOR_BGR2HSV)[:, 400:].reshape(-1, 3)
    return {"calib_sample_accept_pct": float(m.group(1)), "calib_rest_reject_pct": float(m.group(2)),
            "calib_dim_tape_accept_pct": round(100 * float(in_range(tape_hsv(dim), rng).mean()), 2),
            "calib_dim_floor_accept_pct": round(100 * float(in_range(floor, rng).mean()), 3),
            "calib_range": f"h {prof.h[0]}-{prof.h[1]} s {prof.s[0]}-{prof.s[1]} v {prof.v[0]}-{prof.v[1]}"}


def measure() -> dict:
    with tempfile.TemporaryDirectory(prefix="ains-bench-mission-") as t:
        tmp = Path(t)
        return {**_calibration(tmp), **_stops(tmp)}
