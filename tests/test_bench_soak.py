"""The soak's machinery, short: `python -m bench soak` for 45 s with a fault every 8 s, so each of
the five kinds fires once (link cut, corruption burst, camera freeze, GCS loss, MCU restart), on the
real realtime HIL (the vehicle program, the MCU host build, a pymavlink ground station, the world).

It asserts what the 30-minute soak is quoted for: every fault injected was followed by driving again,
no frame the MCU's side received was one the vehicle program never sent, no non-zero output while the
vehicle was stopped. Run through the command (tests import no bench module). The figures of a run
(times, jitter) are not asserted: they go into build/bench.json from the real soak.
"""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.hil_sim.rig import loop_program_available

REPO = Path(__file__).resolve().parents[1]
KINDS = ("link_cut", "corrupt", "freeze", "gcs_loss", "mcu_restart")

pytestmark = [pytest.mark.timeout(240),
              pytest.mark.skipif(not loop_program_available(), reason="the vehicle program cannot start here")]


def _soak(tmp_path: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "bench", "soak", *args, "--out", str(tmp_path),
                           "--bench-json", str(tmp_path / "bench.json")],
                          cwd=REPO, capture_output=True, text=True, timeout=230)


def test_every_fault_kind_is_injected_and_recovered_with_no_wrong_setpoint(tmp_path):
    r = _soak(tmp_path, "--minutes", "0.75", "--fault-period", "8", "--window-minutes", "0.5")
    assert (tmp_path / "soak.json").exists(), r.stderr[-3000:]
    res = json.loads((tmp_path / "soak.json").read_text())
    done = [f["kind"] for f in res["faults"]]
    assert set(done) == set(KINDS), (done, r.stderr[-3000:])
    assert [f for f in res["faults"] if not f["recovered"]] == [], r.stderr[-3000:]
    assert res["soak_faults_recovered"] == res["soak_faults_injected"] == len(done)
    assert res["soak_wrong_setpoints"] == 0 and res["soak_forged_frames_accepted"] == 0
    assert res["soak_frames_checked"] > 100                  # the check saw the drive's frames
    assert res["soak_link_bytes_corrupted"] > 0              # ... and the burst did corrupt some
    assert res["soak_mcu_restarts"] == 1 and res["soak_gcs_connections"] == 2
    assert res["soak_ticks_recorded"] > 0 and len(res["soak_windows"]) >= 1
    bench = json.loads((tmp_path / "bench.json").read_text())
    assert bench["soak_faults_injected"] == len(done)
    assert "| window |" in (tmp_path / "soak.md").read_text()
    assert r.returncode == 0, r.stderr[-3000:]


def test_a_bad_duration_is_one_line_and_exit_2(tmp_path):
    r = _soak(tmp_path, "--minutes", "0")
    assert r.returncode == 2
    assert r.stderr.strip() == "bench soak: --minutes 0: must be at least 0.1"
