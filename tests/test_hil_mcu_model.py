"""direct.McuModel (the Python MCU of `--vehicle direct`) against the program it stands in for: the
same command sequence through the model and through the host C build (lockstep, SETPOINTs over its
UART), each closing the loop on its own simulated vehicle with the same seed.

Tolerances (stated, and why): wheel rim speeds within 15 mm/s of each other at every millisecond
(the two loops integrate the same plant from outputs that round differently by a few per mille,
and the plant's slip noise then acts on slightly different states); duty outputs within 40 per mille
while driving; the command watchdog stops both within 2 ms of each other (the model counts its
timeout from the tick a setpoint arrived, the C core from the frame's receive time)."""
from __future__ import annotations

import dataclasses

import pytest

from firmware import protocol as P
from firmware.config import load_config
from firmware.hal.link import open_link
from firmware.protocol import setpoint_units
from tests.hil_sim.direct import McuModel
from tests.hil_sim.mcu_runner import HostMcu, build
from tests.hil_sim.vehicle import Vehicle

# (from ms, speed m/s, curvature 1/m); None: stop sending (the watchdog's case)
SEQUENCE = ((0, 0.6, 0.0), (700, 1.2, 1.5), (1300, 0.4, -3.0), (1800, 0.9, 0.0), (2400, None, None))
END_MS = 3200
SETPOINT_EVERY_MS = 20
SPEED_TOL_M_S = 0.015
OUT_TOL = 40
STOP_TOL_MS = 2


def _command(ms: int):
    cur = None
    for start, v, k in SEQUENCE:
        if ms >= start:
            cur = (v, k)
    return cur


def _arm_host(mcu: HostMcu, cfg):
    """HELLO, the [drive] parameters and ARM over the real link; returns (link, t_us of ARMED)."""
    t = 0
    mcu.step(t, 0, 0)
    link = open_link(dataclasses.replace(cfg.link, kind="serial", port=mcu.link_path),
                     clock_ns=lambda: t * 1000)
    for pid, value in P.params_from_drive(cfg.drive):
        link.param_set(pid, value)
    link.arm()
    for _ in range(200):
        t += 1000
        out = mcu.step(t, 0, 0, 12000, link.counters.tx_bytes)
        link.poll()
        if out.state == P.STATE_ARMED:
            return link, t
    raise AssertionError("the host build did not arm")


def _trace_host(cfg, tmp_path):
    with HostMcu(tmp_path, clock="lockstep", drive=cfg.drive.type) as mcu:
        link, t0 = _arm_host(mcu, cfg)
        try:
            veh = Vehicle(cfg.drive, (0.0, 0.0, 0.0), seed=5)
            rows = []
            for ms in range(1, END_MS + 1):
                cmd = _command(ms)
                if cmd[0] is not None and ms % SETPOINT_EVERY_MS == 0:
                    link.send_setpoint(*setpoint_units(*cmd))
                enc = veh.encoders()
                out = mcu.step(t0 + ms * 1000, enc[0], enc[1], 12000, link.counters.tx_bytes)
                link.poll()
                veh.step(out.out_a, out.out_b, 0.001)
                rows.append((out.state, out.out_a, out.out_b, *veh.wheel))
            return rows
        finally:
            link.close()


def _trace_model(cfg):
    model = McuModel(cfg)
    veh = Vehicle(cfg.drive, (0.0, 0.0, 0.0), seed=5)
    rows = []
    for ms in range(1, END_MS + 1):
        cmd = _command(ms)
        if cmd[0] is not None and ms % SETPOINT_EVERY_MS == 0:
            model.setpoint(*cmd)
        out_a, out_b = model.tick(*veh.encoders())
        veh.step(out_a, out_b, 0.001)
        rows.append((model.state, out_a, out_b, *veh.wheel))
    return rows


def _first_stop(rows) -> int:
    return next(i for i, r in enumerate(rows) if r[0] != P.STATE_ARMED)


@pytest.mark.timeout(120)
def test_model_agrees_with_the_host_build(tmp_path):
    build("host")
    cfg = load_config()
    host, model = _trace_host(cfg, tmp_path), _trace_model(cfg)
    stop_h, stop_m = _first_stop(host), _first_stop(model)
    speed_err = max(max(abs(h[3] - m[3]), abs(h[4] - m[4])) for h, m in zip(host, model))
    out_err = max(max(abs(h[1] - m[1]), abs(h[2] - m[2])) for h, m in zip(host[:stop_h], model[:stop_h]))
    print("\nwatchdog stop: host %d ms, model %d ms; max wheel speed difference %.1f mm/s, "
          "max output difference %d per mille" % (stop_h, stop_m, speed_err * 1000, out_err))
    assert 2400 + 200 < stop_h < 2400 + 300                # it drove, then the watchdog stopped it
    assert abs(stop_h - stop_m) <= STOP_TOL_MS
    assert speed_err <= SPEED_TOL_M_S
    assert out_err <= OUT_TOL
    assert max(abs(r[3]) for r in host[-100:]) < 0.01     # both at rest at the end
    assert max(abs(r[3]) for r in model[-100:]) < 0.01
