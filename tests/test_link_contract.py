"""Link contract suite: firmware/hal/link.py backends against the real host build of the MCU program.

One suite for every link kind: "serial" (the MCU's UART on a pty) and "can" (python-can's stock
slcan backend on the host board's slcan adapter pty, node 1, 500 kbit/s). Timing is asserted only with the MCU's own clock (telemetry
uptime_ms) and generous wall-clock timeouts.
"""
from __future__ import annotations

import os
import time

import pytest

from firmware import protocol as P
from firmware.config import load_config, replace
from firmware.hal.link import Link, LinkError, open_link
from tests.hil_sim import mcu_runner
from tests.hil_sim.mcu_runner import HostMcu
from tests.support import link_back, link_dropped, wait_until

pytestmark = pytest.mark.timeout(120)

KINDS = ["serial", "can"]
CFG = load_config()


@pytest.fixture
def mcu(tmp_path, host_binary, kind):
    with HostMcu(tmp_path, clock="realtime", plant=False, can=kind == "can", binary=host_binary) as m:
        yield m


def link_config(kind: str, mcu: HostMcu, **changes):
    if kind == "serial":
        changes.setdefault("port", mcu.link_path)
    else:
        changes.setdefault("interface", "slcan")
        changes.setdefault("channel", mcu.can_path)
    return replace(CFG, "link", kind=kind, **changes).link


def path_of(kind: str, mcu: HostMcu) -> str:
    """The path the link opens (what udev would remove on unplug)."""
    return mcu.link_path if kind == "serial" else mcu.can_path


@pytest.fixture(params=KINDS)
def kind(request):
    return request.param


@pytest.fixture
def link(kind, mcu):
    with open_link(link_config(kind, mcu)) as lk:
        lk.wait_hello(5.0)
        yield lk


def pump(link: Link, until, timeout_s: float = 5.0, sending=None, period_s: float = 0.02):
    """Poll (and optionally send every period_s) until until() is true; fail after timeout_s."""
    next_send = 0.0

    def step() -> bool:
        nonlocal next_send
        now = time.monotonic()
        if sending is not None and now >= next_send:      # paces the sending, as the loop would
            sending()
            next_send = now + period_s
        link.poll()
        return until()

    wait_until(step, timeout_s, lambda: "connected=%s %r %r last_error=%r decoder=%r"
               % (link.connected, link.telemetry, link.counters, link.last_error,
                  getattr(getattr(link, "decoder", None), "counters", lambda: None)()), step=0.001)


def inject_garbage(kind: str, link: Link) -> tuple[int, int, int]:
    """Put undecodable traffic on the wire the way this backend's medium can carry it; return the
    expected increments of the MCU's (crc_errors, length_errors, unknown_types)."""
    if kind == "can":
        import can
        from firmware import can_map as M

        def frame(arb_id, data=b"", **kw):
            link._bus.send(can.Message(arbitration_id=arb_id, data=data, is_extended_id=False, **kw))

        frame(M.can_id(1, P.SETPOINT), b"\x01\x00\x10\x00\x00")          # DLC 5: length
        frame(M.can_id(1, P.ARM))                                        # DLC 0 (no seq): length
        frame(M.can_id(1, 0x1F), b"\x00\x00")                             # unknown number
        frame(M.can_id(1, M.TEL_STATE), bytes(8))                        # MCU->computer number: unknown
        frame(M.can_id(2, P.SETPOINT), b"\x01\x00\x10\x00\x00\x00")      # node 2: ignored
        frame(M.can_id(3, P.ARM), b"\x01\x00")                             # node 3: ignored
        link._bus.send(can.Message(arbitration_id=M.can_id(1, P.ARM), data=b"\x01\x00",
                                   is_extended_id=True))                 # 29-bit id: ignored
        frame(M.can_id(1, P.ARM), is_remote_frame=True, dlc=2)           # remote frame: ignored
        return 0, 2, 2
    if kind == "serial":
        sp = bytearray(P.frame_bytes(P.SETPOINT, 1, P.setpoint_payload(0x1234, 0x5678)))
        sp[5] ^= 0x10                                    # a payload bit: CRC error
        link._ser.write(b"\x02\x01\x00"                  # content of 1 byte: length
                        + bytes(sp)                        # crc
                        + b"\x09\x01\x00"                  # code byte past the end: cobs
                        + P.frame_bytes(0x55, 3, b"\x01"))   # unknown type
        return 1, 2, 1
    raise NotImplementedError(kind)


# ---- tests ---------------------------------------------------------------------------------------

def test_hello_names_the_build(link):
    h = link.hello
    assert h is not None and link.hello_count >= 1
    assert h.protocol_version == P.PROTOCOL_VERSION
    assert h.board == P.BOARD_HOST
    assert h.drive_type == P.DRIVE_DIFFERENTIAL
    assert h.build_id == int((mcu_runner.BUILD_DIR / "host" / "build_id.txt").read_text().strip(), 16)
    again = link.wait_hello(5.0)
    assert again is h                                   # the same record, updated in place


def test_configure_sets_every_drive_parameter(link):
    drive = replace(CFG, "drive", track_m=0.2, accel_m_s2=2.5, wheel_kp=1.25, telemetry_hz=100).drive
    link.configure(drive, 5.0)
    for pid, value in P.params_from_drive(drive):
        got = link.read_param(pid, 5.0)
        assert got == pytest.approx(value, rel=1e-6), P.param_name(pid)
    assert link.read_param(P.P_TRACK_MM, 5.0) == 200.0


@pytest.mark.parametrize("ranges", [((1000, 1200), (1300, 1600)), ((1300, 1600), (1000, 1200)),
                                    ((1000, 2000), (1100, 1900))])
def test_configure_moves_the_servo_range(link, ranges):
    # the MCU refuses a minimum at or above its current maximum (and vice versa) at every step
    for lo, hi in ranges:
        drive = replace(CFG, "drive", servo_min_us=lo, servo_max_us=hi).drive
        link.configure(drive, 5.0)
        assert link.read_param(P.P_SERVO_MIN_US, 5.0) == lo
        assert link.read_param(P.P_SERVO_MAX_US, 5.0) == hi


def test_refused_parameter_names_parameter_and_status(link):
    with pytest.raises(LinkError, match="cmd_timeout_ms.*OUT_OF_RANGE"):
        link.write_param(P.P_CMD_TIMEOUT_MS, 5000, 5.0)
    with pytest.raises(LinkError, match="param 99.*UNKNOWN_ID"):
        link.write_param(99, 1.0, 5.0)
    assert link.read_param(P.P_CMD_TIMEOUT_MS, 5.0) == 250.0      # unchanged
    link.arm()
    pump(link, lambda: link.telemetry.state == P.STATE_ARMED, sending=lambda: link.send_setpoint(0, 0))
    with pytest.raises(LinkError, match="track_mm.*ARMED"):
        link.write_param(P.P_TRACK_MM, 150, 5.0)
    link.disarm()


def test_arm_setpoints_and_telemetry_counters(link):
    link.configure(CFG.drive, 5.0)
    pump(link, lambda: link.telemetry_count > 0)
    ok0 = link.telemetry.frames_ok
    assert link.telemetry.state == P.STATE_DISARMED
    assert link.arm() >= 0
    flags = []
    link.observer = lambda t, s, p: flags.append(p[1]) if t == P.TELEMETRY else None
    sent = []
    pump(link, lambda: link.telemetry.state == P.STATE_ARMED and len(sent) >= 20,
         sending=lambda: sent.append(link.send_setpoint(200, 500)))
    last = link.send_setpoint(200, 500)
    pump(link, lambda: link.telemetry.last_seq == last)
    t = link.telemetry
    assert t.state == P.STATE_ARMED and t.faults == 0
    assert t.frames_ok >= ok0 + 20
    assert t.battery_mv == 12000
    assert any(f & P.TELEM_FLAG_WATCHDOG_FED for f in flags)   # (not every period: host jitter)
    assert t.out_a != 0 and t.out_b != 0                 # driving (no plant: wheels read zero)
    assert t.stale_seq == 0 and t.crc_errors == 0
    assert link.counters.tx_frames >= 22 and link.counters.rx_frames >= 1
    assert link.counters.rx_errors == 0 and link.counters.io_errors == 0
    assert not link.link_lost(time.monotonic_ns())
    link.disarm()
    pump(link, lambda: link.telemetry.state == P.STATE_DISARMED)


def test_stale_seq_rejected(link):
    link.arm()
    pump(link, lambda: link.telemetry.state == P.STATE_ARMED, sending=lambda: link.send_setpoint(100, 0))
    stale0 = link.telemetry.stale_seq
    ok0 = link.telemetry.frames_ok
    last = link.send_setpoint(100, 0)
    # raw SETPOINTs with an old seq and a duplicate, through the backend's send hook (bypassing
    # the link's seq numbering); the wire keeps order, so `last` is accepted before them
    link._send(P.SETPOINT, (last - 10) & 0xFFFF, memoryview(P.setpoint_payload(900, 0)))
    link._send(P.SETPOINT, last, memoryview(P.setpoint_payload(900, 0)))
    pump(link, lambda: link.telemetry.stale_seq >= stale0 + 2 and link.telemetry.last_seq != last,
         sending=lambda: link.send_setpoint(100, 0), period_s=0.05)
    t = link.telemetry
    assert t.stale_seq == stale0 + 2
    assert t.frames_ok >= ok0 + 3                      # valid frames, just not fresh
    assert t.state == P.STATE_ARMED
    link.disarm()


def test_garbage_bytes_counted(kind, link):
    pump(link, lambda: link.telemetry_count > 0)
    t = link.telemetry
    t0 = (t.crc_errors, t.length_errors, t.unknown_types)
    state0 = t.state
    want = inject_garbage(kind, link)
    pump(link, lambda: t.crc_errors - t0[0] >= want[0] and t.length_errors - t0[1] >= want[1]
         and t.unknown_types - t0[2] >= want[2])
    n0 = link.telemetry_count
    pump(link, lambda: link.telemetry_count > n0 + 2)        # anything late would show by now
    assert t.crc_errors == t0[0] + want[0]
    assert t.length_errors == t0[1] + want[1]           # serial: a too-short frame and a bad COBS frame
    assert t.unknown_types == t0[2] + want[2]
    assert t.state == state0                            # nothing reached the command handler
    # the link still works afterwards
    assert link.wait_hello(5.0).protocol_version == P.PROTOCOL_VERSION


def test_watchdog_trips_when_the_host_stops_sending(link):
    link.configure(CFG.drive, 5.0)                       # cmd_timeout_ms 250 (the default)
    link.write_param(P.P_TELEMETRY_HZ, 200, 5.0)         # 5 ms telemetry resolution for the timing
    log = []
    link.observer = lambda t, s, p: log.append(P.Telemetry().decode(p)) if t == P.TELEMETRY else None
    link.arm()
    sent = []
    pump(link, lambda: link.telemetry.state == P.STATE_ARMED and len(sent) > 10,
         sending=lambda: sent.append(link.send_setpoint(100, 0)))
    last = sent[-1]
    # stop sending; watch the MCU
    pump(link, lambda: link.telemetry.state == P.STATE_FAULT, timeout_s=5.0)
    pump(link, lambda: len(log) > 0 and log[-1].state == P.STATE_FAULT)
    before = [t for t in log if t.last_seq != last]          # the MCU had not yet accepted `last`
    after = [t for t in log if t.last_seq == last]
    assert before and after
    t_prev = before[-1].uptime_ms                             # last_rx(last) > t_prev
    zero = next(t for t in after if t.out_a == 0 and t.out_b == 0 and t.state != P.STATE_ARMED)
    print("watchdog: last setpoint after %d ms, outputs zero at %d ms (MCU clock)" % (t_prev, zero.uptime_ms))
    assert zero.uptime_ms - t_prev <= 300, (t_prev, zero)
    assert any(t.state == P.STATE_ARMED for t in after)     # it was driving on `last`
    t = link.telemetry
    assert t.faults & P.FAULT_COMMAND_TIMEOUT
    assert t.out_a == 0 and t.out_b == 0
    assert t.watchdog_trips == 1
    assert link.fault_events >= 1 and link.last_fault.fault == P.FAULT_COMMAND_TIMEOUT
    # latched: ARM is refused until CLEAR_FAULTS
    link.arm()
    pump(link, lambda: len(log) > 5 and log[-1].state == P.STATE_FAULT)
    link.clear_faults()
    pump(link, lambda: link.telemetry.state == P.STATE_DISARMED)
    assert link.telemetry.faults == 0


def test_configure_a_faulted_mcu(link):
    # a watchdog trip leaves the MCU in FAULT; the computer must be able to configure it again
    # (every parameter, the "not while armed" ones included) before CLEAR_FAULTS and ARM
    link.configure(CFG.drive, 5.0)
    link.arm()
    pump(link, lambda: link.telemetry.state == P.STATE_ARMED, sending=lambda: link.send_setpoint(100, 0))
    pump(link, lambda: link.telemetry.state == P.STATE_FAULT, timeout_s=5.0)   # stopped sending
    drive = replace(CFG, "drive", track_m=0.2, wheel_base_m=0.3).drive
    link.configure(drive, 5.0)
    assert link.read_param(P.P_TRACK_MM, 5.0) == 200.0
    assert link.read_param(P.P_WHEEL_BASE_MM, 5.0) == 300.0
    link.clear_faults()
    pump(link, lambda: link.telemetry.state == P.STATE_DISARMED)


def test_reconnect_after_mcu_restart(kind, tmp_path, host_binary):
    clock = time.monotonic_ns
    first = HostMcu(tmp_path, clock="realtime", plant=False, can=kind == "can",
                    binary=host_binary).start()
    try:
        cfg = link_config(kind, first, reconnect_min_s=0.05, reconnect_max_s=0.4)
        with open_link(cfg, clock) as lk:
            lk.wait_hello(5.0)
            pump(lk, lambda: lk.telemetry_count > 0)
            up0 = lk.telemetry.uptime_ms
            first.stop()                                  # the MCU goes away (USB unplug, crash)
            # the path goes with it, as udev removes /dev/serial/by-id links on unplug (the host
            # build leaves its symlink behind, and the dead pty's number can be reused by any
            # other pty on the machine: reopening it would reach a stranger)
            if os.path.lexists(path_of(kind, first)):
                os.unlink(path_of(kind, first))
            wait_until(lambda: link_dropped(lk), 5.0, "the loss was not noticed")
            assert lk.counters.io_errors >= 1 and lk.last_error
            assert lk.poll() == 0 and lk.send_setpoint(0, 0) == -1 and lk.arm() == -1
            assert lk.link_lost(clock())
            # some failed attempts while nothing is there (the backoff grows)
            t_end = time.monotonic() + 0.3
            while time.monotonic() < t_end:
                lk.service(clock())
                time.sleep(0.005)                         # time is what is tested: 0.3 s of retries
            assert not lk.connected and lk.counters.reconnects == 0
            second = HostMcu(tmp_path, clock="realtime", plant=False, can=kind == "can",
                             binary=host_binary).start()
            try:
                assert path_of(kind, second) == path_of(kind, first)
                wait_until(lambda: link_back(lk, clock), 10.0,
                           lambda: "no reconnect to the new MCU: %r" % lk.last_error)
                assert lk.counters.reconnects == 1
                n0 = lk.telemetry_count
                pump(lk, lambda: lk.telemetry_count > n0 + 3)
                assert lk.telemetry.uptime_ms < up0 + 10_000  # the new process's clock
                assert not lk.link_lost(clock())
                lk.configure(CFG.drive, 5.0)               # a fresh MCU is configured again
            finally:
                second.stop()
    finally:
        first.stop()


def test_open_missing_port_names_it(kind, tmp_path):
    path = str(tmp_path / "no_such_port")
    cfg = replace(CFG, "link", kind=kind, port=path, interface="slcan", channel=path).link
    with pytest.raises(LinkError) as err:
        open_link(cfg)
    msg = str(err.value)
    assert msg.startswith(path + ": ") and "\n" not in msg
    lk = open_link(cfg, connect=False)                  # start disconnected, keep trying
    assert not lk.connected
    lk.service(time.monotonic_ns())
    assert not lk.connected and lk.last_error.startswith(path)
    with pytest.raises(LinkError, match="not connected"):
        lk.wait_hello(0.1)
    lk.close()
    lk.close()
