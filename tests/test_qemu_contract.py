"""The link contract suite (tests/test_link_contract.py) against the real STM32F405 firmware in QEMU.

The same test functions run here with the `mcu` fixture giving a `QemuMcu` (the netduinoplus2 image
in qemu-system-arm, its USART1 on a pty) instead of the host build: HELLO, parameters, arm,
setpoints and telemetry counters, stale seq, garbage counting and the command watchdog. Two tests
name the host build and are restated for this tier: HELLO names board 2 and the netduinoplus2
build id, and the reconnect test restarts QEMU. (`test_open_missing_port_names_it` needs no MCU.)
Timing is asserted only with the MCU's own clock and generous wall-clock timeouts.
"""
from __future__ import annotations

import os
import time

import pytest

from firmware import protocol as P
from firmware.hal.link import open_link
from tests.hil_sim import mcu_runner
from tests.hil_sim.qemu_runner import BOARD, QemuMcu
from tests.qemu_tier import qemu_tools  # noqa: F401  (autouse: skip or, in CI, fail without QEMU)
from tests.support import link_back, link_dropped, wait_until
from tests.test_link_contract import (  # noqa: F401  (collected here, run against QEMU)
    CFG,
    link,
    link_config,
    pump,
    test_arm_setpoints_and_telemetry_counters,
    test_configure_sets_every_drive_parameter,
    test_garbage_bytes_counted,
    test_refused_parameter_names_parameter_and_status,
    test_stale_seq_rejected,
    test_watchdog_trips_when_the_host_stops_sending,
)

pytestmark = pytest.mark.timeout(120)


@pytest.fixture(scope="module")
def image():
    return mcu_runner.build(BOARD)


@pytest.fixture
def mcu(tmp_path, image):
    with QemuMcu(tmp_path, plant=False, image=image) as m:
        yield m


@pytest.fixture
def kind():
    return "serial"


def test_hello_names_the_qemu_build(link):
    h = link.hello
    assert h is not None and link.hello_count >= 1
    assert h.protocol_version == P.PROTOCOL_VERSION
    assert h.board == P.BOARD_NETDUINOPLUS2 == 2
    assert h.drive_type == P.DRIVE_DIFFERENTIAL
    assert h.build_id == mcu_runner.build_id(BOARD)
    assert link.wait_hello(5.0) is h


def test_boots_disarmed_with_zero_outputs_and_wall_clock_uptime(link):
    pump(link, lambda: link.telemetry_count > 0)
    t = link.telemetry
    assert t.state == P.STATE_DISARMED and t.faults == 0 and (t.out_a, t.out_b) == (0, 0)
    samples = []                                 # (uptime_ms, wall s) of each telemetry, read at once
    link.observer = lambda ty, s, p: samples.append((P.Telemetry().decode(p).uptime_ms, time.monotonic())) \
        if ty == P.TELEMETRY else None
    pump(link, lambda: len(samples) > 1 and samples[-1][1] - samples[0][1] > 3.0, timeout_s=10.0)
    (up0, w0), (up1, w1) = samples[1], samples[-1]
    ratio = (up1 - up0) / 1000.0 / (w1 - w0)
    print("QEMU uptime_ms per wall-clock ms: %.3f over %.1f s" % (ratio, w1 - w0))
    assert 0.8 < ratio < 1.2                    # the MCU clock follows wall time (TIM2-based)


def test_reconnect_after_qemu_restart(tmp_path, image):
    clock = time.monotonic_ns
    first = QemuMcu(tmp_path, plant=False, image=image).start()
    try:
        cfg = link_config("serial", first, reconnect_min_s=0.05, reconnect_max_s=0.4)
        with open_link(cfg, clock) as lk:
            lk.wait_hello(5.0)
            pump(lk, lambda: lk.telemetry_count > 0)
            up0 = lk.telemetry.uptime_ms
            first.stop()                         # QEMU ends; the runner removes its link symlink
            assert not os.path.lexists(first.link_path)
            wait_until(lambda: link_dropped(lk), 5.0, "the loss was not noticed")
            assert lk.counters.io_errors >= 1 and lk.last_error
            assert lk.link_lost(clock())
            second = QemuMcu(tmp_path, plant=False, image=image).start()
            try:
                assert second.link_path == first.link_path
                wait_until(lambda: link_back(lk, clock), 15.0,
                           lambda: "no reconnect to the restarted QEMU: %r" % lk.last_error)
                assert lk.hello.build_id == mcu_runner.build_id(BOARD)
                assert lk.counters.reconnects == 1
                n0 = lk.telemetry_count
                pump(lk, lambda: lk.telemetry_count > n0 + 3)
                assert lk.telemetry.uptime_ms < up0 + 15_000      # the new boot's clock
                assert lk.telemetry.state == P.STATE_DISARMED      # boots disarmed again
                lk.configure(CFG.drive, 5.0)
            finally:
                second.stop()
    finally:
        first.stop()


def test_runner_is_realtime_only(mcu):
    from tests.hil_sim.mcu_runner import McuError
    with pytest.raises(McuError, match="realtime only"):
        mcu.step(1000, 0, 0)
    with pytest.raises(ValueError, match="realtime only"):
        QemuMcu(mcu.workdir, clock="lockstep")
    assert mcu.running() and os.path.islink(mcu.link_path)
    assert os.readlink(mcu.link_path) == mcu.uart_slave
    rc = mcu.stop()
    assert rc in (0, -15) and mcu.stop() == rc           # SIGTERM; safe twice
    assert not os.path.lexists(mcu.link_path)
