"""The steady-state tick allocates nothing: ≥ 10,000 ticks of the real loop (1,800 with the recorder on; replay camera at
500 fps, host MCU build on a pty) under tracemalloc, through `python -m bench.alloc_probe` (a command, not an import)."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

from tests.hil_sim.mcu_runner import HostMcu, build
from tests.support import REPO, write_config
from tests.synth_frames import make_frames

MEASURED = 10_000
MEASURED_RECORDING = 1_800     # its traced warm-up (900) fills the snapshot tap (141 at 500 Hz)
WARMUP = 1_500


@pytest.mark.timeout(240)
@pytest.mark.parametrize("recording", [False, True], ids=["recorder-off", "recorder-on"])
def test_ten_thousand_ticks_allocate_nothing_and_never_collect(tmp_path, recording):
    build("host")
    frames = make_frames(tmp_path / "f", "L" * 12)
    with HostMcu(tmp_path / "mcu", plant=False) as mcu:
        cfg = write_config(tmp_path / "c.toml", frames, mcu.link_path,
                           camera={"replay_fps": 500.0},
                           link={"baud": 1000000, "link_timeout_ms": 2000},
                           loop={"rate_hz": 500.0, "status_period_s": 1.0},
                           record={"enabled": recording, "frame_fps": 10.0})
        # With the recorder, tracemalloc traces its threads too (a snapshot's JSON then takes
        # ~1 ms of GIL instead of ~40 us), so the loop runs ~5x slower: fewer measured ticks,
        # still far more than one leaked object per tick needs to show (50 kB > the bound)
        measured = MEASURED_RECORDING if recording else MEASURED
        total = WARMUP + min(2000, measured // 2) + measured   # warm-up, traced warm-up, measured
        r = subprocess.run([sys.executable, "-m", "bench.alloc_probe", "--config", str(cfg),
                            "--max-ticks", str(total), "--warmup", str(WARMUP)],
                           cwd=REPO, capture_output=True, text=True, timeout=220)
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout.strip().splitlines()[-1])["alloc"]
    assert rep["warm"] and rep["state"] == "FOLLOWING", rep
    assert rep["recording"] is recording          # the recorder's threads ran beside the tick
    assert rep["ticks"] >= measured
    assert rep["frames"] >= measured // 2                 # the ticks really ran the vision
    # Python ints held in records are replaced every tick, so live-memory accounting has a few
    # dozen bytes of phase noise (typically 300-600 B here); an event in the window (a stall on this
    # shared machine) adds one-time formatting caches. One leaked object per tick would be
    # >= 280,000 B: the bound sits far below that. With the recorder, the snapshot tap's 141
    # records hold another 141 ticks' ints alive, and which of them are distinct objects varies;
    # one leaked object per tick would still be >= 57,000 B net, 28,800 B growth.
    noise = 8 if recording else 1
    net = rep["net_bytes"] - rep["pool_bytes"]
    assert net <= (2048 if rep["events"] == 0 else 8192) * noise, json.dumps(rep)
    assert abs(rep["growth_bytes"]) <= 1024 * noise, json.dumps(rep)   # second half: only noise
    if not recording:          # (the recorder's threads' buffers count into the peak: not the tick's)
        assert rep["peak_bytes"] - rep["pool_bytes"] < rep["frame_bytes"] // 4, rep   # no frame copy
    assert rep["gc_collections"] == 0 and rep["gc_enabled"] is False, rep
