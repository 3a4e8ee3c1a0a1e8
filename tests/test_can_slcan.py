"""The host board's slcan adapter (mcu/board/host_slcan.c) and the CAN link's failure paths, on real ptys.

The adapter is driven with raw Lawicel commands (pyserial) and with python-can's stock slcan backend
through firmware/hal/can_link.py: bus-off (SIGUSR1 on the host board), the adapter going away while
driving (the MCU's watchdog stops the motors, the link reconnects with backoff), and lockstep byte
accounting (the link's tx_bytes is exactly what the MCU reads from the slcan pty).
"""
from __future__ import annotations

import os
import signal
import time

import pytest
import serial

from firmware import can_map as M
from firmware import protocol as P
from firmware.config import load_config, replace
from firmware.hal.link import open_link
from tests.hil_sim import mcu_runner
from tests.hil_sim.mcu_runner import HostMcu
from tests.support import link_back, polling, wait_until

pytestmark = pytest.mark.timeout(120)
CFG = load_config()


@pytest.fixture
def mcu(tmp_path, host_binary):
    with HostMcu(tmp_path, clock="realtime", plant=False, can=True, binary=host_binary) as m:
        yield m


def can_cfg(mcu: HostMcu, **changes):
    changes.setdefault("reconnect_min_s", 0.05)
    changes.setdefault("reconnect_max_s", 0.4)
    return replace(CFG, "link", kind="can", interface="slcan", channel=mcu.can_path, **changes).link


class Adapter:
    """Raw Lawicel commands over the pty."""

    def __init__(self, path: str) -> None:
        self.ser = serial.Serial(path, 115200, timeout=0.5)
        self.buf = b""

    def cmd(self, text: str) -> bytes:
        """Send one command; return its answer (up to and including \\r or \\a), frames skipped."""
        self.ser.write(text.encode() + b"\r")
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline:
            self.buf += self.ser.read(self.ser.in_waiting or 1)
            while True:
                cut = min((i for i in (self.buf.find(b"\r"), self.buf.find(b"\a")) if i >= 0), default=-1)
                if cut < 0:
                    break
                item, self.buf = self.buf[:cut + 1], self.buf[cut + 1:]
                if item[:1] != b"t":                 # frames from the MCU interleave with answers
                    return item
        raise AssertionError("no answer to %r" % text)

    def frames(self, seconds: float) -> list[bytes]:
        """Every frame heard in the next `seconds` (a listening window: for what must NOT come)."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.buf += self.ser.read(self.ser.in_waiting or 1)
        lines = self.buf.split(b"\r")
        self.buf = lines.pop()
        return [ln for ln in lines if ln.startswith(b"t")]

    def frames_until(self, done, timeout: float = 5.0) -> list[bytes]:
        """Frames heard until done(frames) is true; fails after `timeout` s."""
        heard: list[bytes] = []

        def enough() -> bool:
            heard.extend(self.frames(0.02))
            return done(heard)

        wait_until(enough, timeout, lambda: "not in the frames heard: %r" % heard[-8:])
        return heard

    def close(self) -> None:
        self.ser.close()


def hellos(frames: list[bytes]) -> list[bytes]:
    """The HELLO and HELLO_BUILD frames of node 1 among `frames`."""
    return [f for f in frames if f[1:4] in (b"031", b"032")]


def test_lawicel_commands(mcu):
    a = Adapter(mcu.can_path)
    try:
        assert a.cmd("V") == b"V1013\r"
        assert a.cmd("N") == b"NAINS\r"
        assert a.cmd("F") == b"\a"                   # status needs an open channel
        assert a.cmd("C") == b"\a"                   # already closed
        assert a.cmd("O") == b"\a"                   # no bit rate yet
        assert a.cmd("S9") == b"\a" and a.cmd("s4014") == b"\a" and a.cmd("Z1") == b"\a"
        assert a.cmd("t0282") == b"\a"               # closed: nothing sent
        assert a.frames(0.3) == []                   # and nothing heard
        assert a.cmd("S6") == b"\r" and a.cmd("O") == b"\r"
        assert a.cmd("O") == b"\a" and a.cmd("S5") == b"\a"       # open: no second open, no rate change
        assert a.cmd("F") == b"F00\r"
        assert a.cmd("t0282") == b"\a"               # DLC 2 with no data bytes: malformed
        assert a.cmd("t02820100x") == b"\a" and a.cmd("t8002") == b"\a" and a.cmd("t0289" + "00" * 9) == b"\a"
        assert a.cmd("T000000282" + "0100") == b"Z\r"   # extended: on the bus, the MCU ignores it
        assert a.cmd("r0282") == b"z\r"
        assert a.cmd("x" * 60) == b"\a"              # over-long line
        assert a.cmd("") == b"\r" and a.cmd("M00000000") == b"\r" and a.cmd("Z0") == b"\r"
        periodic = {M.can_id(1, M.HEARTBEAT), M.can_id(1, M.TEL_STATE), M.can_id(1, M.TEL_SAFETY)}
        frames = a.frames_until(lambda fs: periodic <= {int(f[1:4], 16) for f in fs})
        assert all(len(f) == 5 + 2 * int(f[4:5]) for f in frames)
        # HELLO_REQUEST (node 1) answered by HELLO + HELLO_BUILD, both with the MCU's seq
        assert a.cmd("t0282" + "0201") == b"z\r"
        hello = hellos(a.frames_until(lambda fs: len(hellos(fs)) >= 2))
        assert [f[:5] for f in hello] == [b"t0318", b"t0326"] and hello[0][5:9] == hello[1][5:9]
        assert hello[0][9:11] == b"01"                  # protocol version 1
        assert a.cmd("C") == b"\r"
        a.frames(0.05)
        assert a.frames(0.3) == []                   # closed: the MCU's frames no longer pass
        # listen-only hears the MCU but cannot send
        assert a.cmd("L") == b"\r"
        assert a.cmd("t0282" + "0301") == b"\a"
        assert a.frames(0.3)
        assert a.cmd("C") == b"\r"
        # another bit rate than the MCU's: nothing passes either way
        assert a.cmd("S5") == b"\r" and a.cmd("O") == b"\r"
        assert a.cmd("t0282" + "0401") == b"z\r"
        a.frames(0.05)
        assert a.frames(0.3) == []
        assert a.cmd("C") == b"\r"
    finally:
        a.close()


def drive(link, seconds: float, speed: int = 300) -> None:
    """Stream setpoints at 100 Hz for `seconds`, as the loop would, so the MCU's watchdog stays fed."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        link.send_setpoint(speed, 0)
        link.poll()
        time.sleep(0.01)          # paces the setpoint stream to the MCU (a peer), not a wait


def test_bus_off_stops_the_motors_and_is_reported(mcu):
    with open_link(can_cfg(mcu)) as link:
        link.wait_hello(5.0)
        link.configure(CFG.drive, 5.0)
        link.arm()
        drive(link, 0.5)
        assert link.telemetry.state == P.STATE_ARMED and link.telemetry.out_a != 0
        assert link.heartbeat.bus_off_count == 0
        os.kill(mcu.proc.pid, signal.SIGUSR1)          # the MCU's controller goes bus-off for 200 ms
        lost = False

        def faulted() -> bool:
            nonlocal lost
            link.send_setpoint(300, 0)
            link.poll()
            lost = lost or link.link_lost(time.monotonic_ns())
            return link.telemetry.state == P.STATE_FAULT and link.heartbeat.bus_off_count == 1

        wait_until(faulted, 5.0, step=0.01,
                   what=lambda: "no bus-off fault reported: %r %r" % (link.telemetry, link.heartbeat))
        assert lost, "no telemetry during bus-off: the link must notice"
        t = link.telemetry
        assert t.state == P.STATE_FAULT and t.faults & P.FAULT_CAN_BUS_OFF
        assert (t.out_a, t.out_b) == (0, 0)
        assert link.heartbeat.bus_off_count == 1 and link.heartbeat.faults & P.FAULT_CAN_BUS_OFF
        assert not link.link_lost(time.monotonic_ns())  # back on the bus
        link.clear_faults()
        wait_until(polling(link, lambda: link.telemetry.state == P.STATE_DISARMED), 5.0,
                   lambda: "not DISARMED after clear_faults: %r" % (link.telemetry,))
        assert link.telemetry.faults == 0


def test_adapter_unplugged_watchdog_stops_then_reconnect(mcu, tmp_path):
    clock = time.monotonic_ns
    spy = serial.Serial(mcu.link_path, 115200, timeout=0)   # the MCU's UART shows its state meanwhile
    dec = P.Decoder()
    try:
        with open_link(can_cfg(mcu), clock) as link:
            link.wait_hello(5.0)
            link.configure(CFG.drive, 5.0)
            link.arm()
            drive(link, 0.4)
            assert link.telemetry.state == P.STATE_ARMED
            spy.reset_input_buffer()
            # unplug: the adapter's port fails under the link, and its path disappears
            os.close(link._bus.serialPortOrig.fd)
            target = os.readlink(mcu.can_path)
            os.unlink(mcu.can_path)
            link.poll()
            link.send_setpoint(300, 0)
            assert not link.connected and link.counters.io_errors >= 1 and link.last_error
            tries = []
            end = time.monotonic() + 0.6
            while time.monotonic() < end:               # reconnect attempts fail, backing off
                before = link.next_retry_ns
                link.service(clock())
                if link.next_retry_ns != before:
                    tries.append(link.next_retry_ns)
                time.sleep(0.005)                       # time is what is tested: the backoff's growth
            assert not link.connected and len(tries) >= 2
            assert "no such port" in link.last_error
            gaps = [b - a for a, b in zip(tries, tries[1:])]
            assert gaps == sorted(gaps)                 # exponential backoff, capped
            # meanwhile the MCU stopped by itself: its UART telemetry says so
            states = [P.Telemetry().decode(f.payload) for f in dec.feed(spy.read(65536))
                      if f.type == P.TELEMETRY]
            assert states and states[-1].state == P.STATE_FAULT
            assert states[-1].faults & P.FAULT_COMMAND_TIMEOUT and states[-1].out_a == 0
            # plugged in again
            os.symlink(target, mcu.can_path)
            wait_until(lambda: link_back(link, clock), 5.0,
                       lambda: "no reconnect to the adapter: %r" % link.last_error)
            assert link.counters.reconnects == 1
            n0 = link.telemetry_count
            wait_until(polling(link, lambda: link.telemetry_count >= n0 + 3), 5.0,
                       "three telemetry frames after the reconnect")
            assert link.telemetry.state == P.STATE_FAULT and link.telemetry.watchdog_trips == 1
    finally:
        spy.close()


def test_lockstep_byte_accounting(tmp_path, host_binary):
    with HostMcu(tmp_path, clock="lockstep", can=True, binary=host_binary) as mcu:
        t = 0
        mcu.step(t, 0, 0)
        link = open_link(can_cfg(mcu), clock_ns=lambda: t * 1000)
        try:
            assert link.counters.tx_bytes == 10 + 6 + 2 * 2        # open + HELLO_REQUEST
            for _ in range(3):
                t += 1000
                mcu.step(t, 0, 0, link_rx_total=link.counters.tx_bytes)
                link.poll()
            assert link.hello is not None                     # answered in the step it arrived
            link.arm()
            sent = {}
            checked = 0
            for _ in range(200):
                sent[t // 1000 + 1] = link.send_setpoint(200, 0)
                t += 1000
                mcu.step(t, 0, 0, link_rx_total=link.counters.tx_bytes)
                n0 = link.telemetry_count
                for _ in range(50):                           # MCU -> computer: the pty's own pace
                    link.poll()
                    if link.telemetry_count != n0 or t % 20_000:
                        break
                    time.sleep(0.001)   # a bounded look that may miss (checked >= 8 allows it), not a wait
                tel = link.telemetry
                if link.telemetry_count != n0 and tel.state == P.STATE_ARMED:
                    # every setpoint was in before its step: the telemetry of tick u shows u's
                    assert tel.last_seq == sent[tel.uptime_ms], (tel, sent[tel.uptime_ms])
                    checked += 1
            assert link.telemetry.state == P.STATE_ARMED and checked >= 8
            link.close()                                      # python-can writes C\r: counted
            t += 1000
            mcu.step(t, 0, 0, link_rx_total=link.counters.tx_bytes)
        finally:
            link.close()
        assert "lockstep:" not in mcu.stderr_text()           # the MCU never waited for bytes in vain


def test_garbled_slcan_lines_are_counted_not_raised(tmp_path):
    """A line python-can cannot parse (noise, a record cut off) costs only itself."""
    import tty
    master, slave = os.openpty()
    tty.setraw(slave)
    path = tmp_path / "fake_adapter"
    path.symlink_to(os.ttyname(slave))
    try:
        cfg = replace(CFG, "link", kind="can", interface="slcan", channel=str(path)).link
        with open_link(cfg) as link:
            os.read(master, 4096)                                   # what python-can sent at open
            tel = M.encode_mcu(1, P.TELEMETRY, 9, bytes(range(44)))
            lines = b"".join(b"t%03X%d%s\r" % (i, len(d), d.hex().upper().encode()) for i, d in tel)
            os.write(master, b"t02\r" + b"z\r\a" + b"t0358ZZ\r" + lines)
            wait_until(polling(link, lambda: link.telemetry_count > 0), 2.0,
                       lambda: "no telemetry through the garbled lines: %r" % (link.counters,))
            assert link.connected and link.telemetry_count == 1
            assert link.telemetry.uptime_ms == int.from_bytes(bytes(range(16, 20)), "little")
            assert link.counters.rx_errors == 2                     # the two garbled lines
    finally:
        os.close(master)
        os.close(slave)


def test_adapter_survives_random_input_under_asan(tmp_path):
    """Random bytes and half-valid commands at the slcan pty of the ASan/UBSan build: no crash, no
    sanitizer report, and the adapter still answers afterwards."""
    import random
    asan = mcu_runner.build("host-asan")
    with HostMcu(tmp_path, clock="realtime", plant=False, can=True, binary=asan) as mcu:
        a = Adapter(mcu.can_path)
        try:
            rnd = random.Random(6)
            words = [b"S6", b"O", b"C", b"L", b"F", b"V", b"N", b"t0218", b"t02811", b"T0000002218",
                     b"r0212", b"t03F8" + b"F" * 16, b"t0226" + b"00" * 3, b"t021" + b"9" * 40]
            for _ in range(3000):
                if rnd.random() < 0.5:
                    chunk = bytes(rnd.randrange(256) for _ in range(rnd.randrange(1, 40)))
                else:
                    chunk = rnd.choice(words) + rnd.choice([b"\r", b"\n", b"\a", b""])
                a.ser.write(chunk)
            a.ser.write(b"\r\r")
            # Kept: lets the adapter work through the noise before its answers are flushed. There is
            # no marker to wait for: any command's answer may also stand in the noise's answers.
            time.sleep(0.3)
            a.ser.reset_input_buffer()
            a.buf = b""
            a.cmd("C")
            assert a.cmd("V") == b"V1013\r"
            assert mcu.running()
        finally:
            a.close()
        assert mcu.stop() == 0
    assert "ERROR" not in mcu.stderr_text() and "runtime error" not in mcu.stderr_text()
