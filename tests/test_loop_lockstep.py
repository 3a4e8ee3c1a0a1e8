"""Lockstep: `[loop] clock = "sim"` with the `sim` camera. A minimal simulator here owns time: it
publishes one frame per 10 ms of virtual time through the shared-memory bridge, waits for the
loop's tick-done, and steps the host MCU build (lockstep) with the loop's link byte total."""
from __future__ import annotations

import os
import subprocess
import sys
import time

import pytest

from firmware import protocol as P
from firmware.hal.sim_shm import SimBridge, SimBridgeError
from tests.hil_sim.mcu_runner import HostMcu, build
from tests.synth_frames import line_frame
from tests.support import REPO, write_config

TICK_NS = 10_000_000
TICKS = 300


@pytest.mark.timeout(180)
def test_one_control_tick_per_published_frame_drives_the_lockstep_mcu(tmp_path):
    build("host")
    shm = f"/dev/shm/ains-lockstep-{os.getpid()}"
    frame = line_frame().frame
    bridge = SimBridge.create(shm, 640, 480)
    mcu = HostMcu(tmp_path / "mcu", clock="lockstep").start()
    vt_us = 0
    outs = []

    def step_mcu(rx_total: int) -> P:
        nonlocal vt_us
        vt_us += 1000
        return mcu.step(vt_us, 0, 0, link_rx_total=rx_total)

    try:
        cfg = write_config(tmp_path / "c.toml", "", mcu.link_path,
                           camera={"backend": "sim", "device": shm},
                           loop={"clock": "sim", "rate_hz": 100.0, "status_period_s": 1.0})
        proc = subprocess.Popen([sys.executable, "-m", "firmware", "--config", str(cfg),
                                 "--max-ticks", str(TICKS)], cwd=REPO,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        bridge.wait_loop_attached(30.0)
        done = 0
        last_tx = 0
        while done < TICKS:
            seq = bridge.publish(frame, vt_us * 1000, vt_us * 1000)
            while True:                                  # wait for the tick; keep the MCU running
                try:                                     # while the loop is in a blocking exchange
                    tx = bridge.wait_tick_done(seq, 0.002)
                    break
                except SimBridgeError:
                    if proc.poll() is not None:
                        raise AssertionError(proc.stderr.read())
                    if bridge.loop_blocked:
                        step_mcu(0)
            assert tx >= last_tx
            last_tx = tx
            done += 1
            for _ in range(TICK_NS // 1_000_000):        # 10 ms of MCU time per control tick
                out = step_mcu(tx)
            outs.append((bridge.loop_state, out.state, out.out_a, out.out_b))
        deadline = time.monotonic() + 30
        while proc.poll() is None and time.monotonic() < deadline:   # shutdown: DISARM exchange
            if bridge.loop_blocked:
                step_mcu(0)
            else:
                time.sleep(0.001)
        rc = proc.wait(10)
        err = proc.stderr.read()
        for _ in range(50):
            final = step_mcu(0)
    finally:
        if proc.poll() is None:
            proc.kill()
        mcu.stop()
        bridge.close()
    assert rc == 0, err
    assert "stopped after %d ticks" % TICKS in err                  # exactly one tick per frame
    assert " -> FOLLOWING" in err, err
    following = [o for o in outs if o[0] == 3]                       # vehicle_state.FOLLOWING
    # (the last tick overlaps the shutdown: its DISARM reaches the MCU in that step)
    assert following and all(o[1] == P.STATE_ARMED for o in following[5:-1])
    assert any(o[2] != 0 or o[3] != 0 for o in following)           # the motors were driven
    assert final.state == P.STATE_DISARMED and (final.out_a, final.out_b) == (0, 0)
