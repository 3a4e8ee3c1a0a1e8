"""Serial backend and Link base rules that need no MCU: real ptys with a Python peer, pyserial URLs.

The MCU-facing behaviour (HELLO, configure, watchdog, reconnect) is in tests/test_link_contract.py
against the real host build; here: error messages, backoff schedule, link timeout, hang-up,
byte accounting, allocation.
"""
from __future__ import annotations

import dataclasses
import gc
import os
import pty
import struct
import time
import tracemalloc

import pytest

from firmware import protocol as P
from firmware.config import load_config, replace
from firmware.hal.link import LinkClosed, LinkError, LinkTimeout, open_link
from tests.support import polling, wait_until

pytestmark = pytest.mark.timeout(60)
CFG = load_config()


class FakeClock:
    def __init__(self, t: int = 1_000_000_000) -> None:
        self.t = t

    def __call__(self) -> int:
        return self.t


class Peer:
    """A pty whose slave the link opens; the test plays the MCU on the master side."""

    def __init__(self, tmp_path):
        self.master, slave = pty.openpty()
        self.slave_name = os.ttyname(slave)
        os.close(slave)
        self.path = str(tmp_path / "uart")
        os.symlink(self.slave_name, self.path)
        os.set_blocking(self.master, False)
        self.dec = P.Decoder()

    def send(self, data: bytes) -> None:
        os.write(self.master, data)

    def read_frames(self, timeout_s: float = 2.0, want: int = 1):
        out, deadline = [], time.monotonic() + timeout_s
        while len(out) < want and time.monotonic() < deadline:
            try:
                data = os.read(self.master, 4096)
            except BlockingIOError:
                time.sleep(0.002)             # the poll interval of a read that returns what came
                continue
            out += [(f.type, f.seq, bytes(f.payload)) for f in self.dec.feed(data)]
        return out

    def drain(self) -> int:
        n = 0
        while True:
            try:
                n += len(os.read(self.master, 1024))
            except (BlockingIOError, OSError):
                return n

    def hang_up(self) -> None:
        os.close(self.master)
        self.master = -1

    def close(self) -> None:
        if self.master >= 0:
            os.close(self.master)
            self.master = -1


@pytest.fixture
def peer(tmp_path):
    p = Peer(tmp_path)
    yield p
    p.close()


def serial_cfg(port: str, **kw):
    return replace(CFG, "link", kind="serial", port=port, **kw).link


# ---- errors: one line naming the port or key -----------------------------------------------------

def test_missing_port(tmp_path):
    port = str(tmp_path / "ttyUSB9")
    with pytest.raises(LinkError, match=r"^%s: no such port" % port) as err:
        open_link(serial_cfg(port))
    assert "\n" not in str(err.value)


def test_bad_url_names_it():
    with pytest.raises(LinkError, match=r"^bogus://x: .*bogus") as err:
        open_link(serial_cfg("bogus://x"))
    assert "\n" not in str(err.value)


def test_not_a_serial_port(tmp_path):
    path = tmp_path / "plain.txt"
    path.write_text("x")
    with pytest.raises(LinkError, match=r"^%s: not a serial port" % path):
        open_link(serial_cfg(str(path)))


def test_busy_port(peer):
    with open_link(serial_cfg(peer.path)) as first:
        assert first.connected
        with pytest.raises(LinkError, match=r"^%s: busy" % peer.path):
            open_link(serial_cfg(peer.path))


def test_unknown_kind():
    cfg = dataclasses.replace(CFG.link, kind="carrier-pigeon")
    with pytest.raises(LinkError, match="kind.*carrier-pigeon"):
        open_link(cfg)


def test_setpoint_out_of_range_is_a_link_error():
    with open_link(serial_cfg("loop://")) as link:
        with pytest.raises(LinkError, match="int16"):
            link.send_setpoint(70000, 0)


# ---- lifecycle -----------------------------------------------------------------------------------

def test_close_twice_context_manager_and_closed_use():
    link = open_link(serial_cfg("loop://"))
    with link:
        assert link.connected
    assert not link.connected
    link.close()
    assert link.send_setpoint(1, 1) == -1 and link.arm() == -1 and link.poll() == 0
    with pytest.raises(LinkClosed):
        link.wait_hello(0.1)
    link.service(time.monotonic_ns() + 10**12)      # closed: no reopening
    assert not link.connected
    link.open()                                     # an explicit open works again
    assert link.connected
    link.close()


def test_loop_url_counts_every_byte_written():
    """tx_bytes = every byte put on the wire (the simulator's link_rx_total depends on it)."""
    with open_link(serial_cfg("loop://")) as link:
        # at open: a 0x00 flush byte and a HELLO_REQUEST (6 content bytes -> 8 on the wire)
        assert link.counters.tx_bytes == 1 + 8 and link.counters.tx_frames == 1
        seq = link.send_setpoint(-300, 1500)
        assert link.counters.tx_bytes == 1 + 8 + 12 and link.counters.tx_frames == 2
        assert link.param_set(P.P_ACCEL, 2500.0) == seq + 1
        assert link.counters.tx_bytes == 1 + 8 + 12 + 13
        wait_until(polling(link, lambda: link.counters.rx_frames == 3), 2.0,
                   "loopback: our own three frames return")
        assert link.counters.rx_errors == 0


def test_setpoint_encoded_once(peer, monkeypatch):
    """The payload Link packs is framed as it is: not unpacked and packed again by the backend."""
    link = open_link(serial_cfg(peer.path))
    try:
        peer.read_frames(want=1)                             # the HELLO_REQUEST at open

        def no(*a, **k):
            raise AssertionError("setpoint re-encoded")
        monkeypatch.setattr(P, "encode_setpoint", no)
        seq = link.send_setpoint(-300, 1500)
        got = peer.read_frames(want=1)
        assert got == [(P.SETPOINT, seq, P.setpoint_payload(-300, 1500))]
        assert link.counters.tx_bytes == 1 + 8 + P.SETPOINT_WIRE_SIZE
    finally:
        link.close()


def test_modem_lines_keep_a_shared_flashing_adapter_running(peer, monkeypatch):
    """RTS -> BOOT0, DTR -> NRST (docs/flash.md, pins active-low): the link and `firmware check`
    open with DTR released (NRST high) and RTS asserted (BOOT0 low). A pty has no modem lines, so
    the levels are read off the Serial object as it opens."""
    import serial

    from firmware import check
    from firmware.hal.serial_link import serial_port

    ser = serial_port(peer.path, 115200)
    assert not ser.is_open and (ser.dtr, ser.rts) == (False, True)
    seen = []
    real_open = serial.Serial.open

    def spy_open(self):
        seen.append((self.dtr, self.rts))
        real_open(self)
    monkeypatch.setattr(serial.Serial, "open", spy_open)
    with open_link(serial_cfg(peer.path)) as link:
        assert link.connected
    check._sniff_versions(peer.path, 115200, 0.01)
    assert seen == [(False, True), (False, True)]


def test_seq_wraps():
    with open_link(serial_cfg("loop://")) as link:
        link._seq = 65534
        assert [link.send_setpoint(0, 0) for _ in range(3)] == [65534, 65535, 0]


# ---- receive path, link timeout, hang-up ---------------------------------------------------------

def telemetry_frame(seq: int, **fields) -> bytes:
    t = P.Telemetry()
    for k, v in fields.items():
        setattr(t, k, v)
    return P.frame_bytes(P.TELEMETRY, seq, t.encode())


def test_receive_records_and_link_timeout(peer):
    clock = FakeClock()
    link = open_link(serial_cfg(peer.path, link_timeout_ms=300), clock)
    try:
        hello = peer.read_frames(want=1)
        assert hello[0][0] == P.HELLO_REQUEST
        assert not link.link_lost(clock.t + 299_000_000)     # counted from the open
        assert link.link_lost(clock.t + 301_000_000)
        clock.t += 50_000_000
        peer.send(b"\x00" + telemetry_frame(1, state=P.STATE_ARMED, uptime_ms=1234, battery_mv=11800)
                  + P.frame_bytes(P.HELLO, 2, struct.pack("<BBBBIBB", 1, 0, 1, 0, 0xABCD, 0, 0))
                  + P.frame_bytes(P.PARAM_ACK, 77, struct.pack("<BBf", 2, 0, 2500.0))
                  + P.frame_bytes(P.FAULT, 3, struct.pack("<HHB", 2, 2, 4)))
        wait_until(polling(link, lambda: link.fault_events == 1), 2.0, "one fault event")
        t = link.telemetry
        assert (t.state, t.uptime_ms, t.battery_mv) == (P.STATE_ARMED, 1234, 11800)
        assert link.telemetry_ns == clock.t and link.telemetry_count == 1
        assert link.hello.build_id == 0xABCD and link.hello.fw_version == "0.1.0"
        assert (link.param_ack.id, link.param_ack.value, link.param_ack.seq) == (2, 2500.0, 77)
        assert link.last_fault.fault == P.FAULT_ESTOP and link.last_fault.state == P.STATE_ESTOP
        assert link.counters.rx_frames == 4
        assert not link.link_lost(clock.t + 300_000_000)
        assert link.link_lost(clock.t + 300_000_001)
        # garbage is counted, never raised
        peer.send(b"\x13\x37\x00\x02\x01\x00" + b"\xff" * 100 + b"\x00" + telemetry_frame(4, uptime_ms=5))
        wait_until(polling(link, lambda: link.telemetry.uptime_ms == 5), 2.0, "the telemetry of uptime 5 ms")
        assert link.counters.rx_errors == 3
        assert link.decoder.counters() == {"ok": 5, "crc": 0, "length": 2, "cobs": 1, "version": 0,
                                           "unknown": 0}
    finally:
        link.close()


def test_wait_hello_timeout_names_port(peer):
    with open_link(serial_cfg(peer.path)) as link:
        with pytest.raises(LinkTimeout, match=r"^%s: no HELLO" % peer.path):
            link.wait_hello(0.3)
        assert len(peer.read_frames(want=2)) >= 2          # it asked (and asked again)


def test_hang_up_disconnects_without_raising_then_backoff(peer):
    clock = FakeClock()
    cfg = serial_cfg(peer.path, reconnect_min_s=0.1, reconnect_max_s=0.5)
    link = open_link(cfg, clock)
    try:
        peer.hang_up()
        os.unlink(peer.path)                                # like a USB unplug: the path vanishes
        assert link.poll() == 0
        assert not link.connected and link.counters.io_errors == 1
        assert "hang-up" in link.last_error or "Errno 5" in link.last_error
        assert link.hello is None
        # waits before each attempt: 0.1, 0.2, 0.4, 0.5, 0.5 s (doubling, capped at reconnect_max_s)
        attempts, start = [], clock.t
        last_next = link.next_retry_ns
        assert last_next == start + 100_000_000
        while clock.t < start + 2_500_000_000:
            clock.t += 1_000_000
            link.service(clock.t)
            if link.next_retry_ns != last_next:
                attempts.append(round((clock.t - start) / 1e6))
                last_next = link.next_retry_ns
        assert attempts[:5] == [100, 300, 700, 1200, 1700], attempts
        assert not link.connected and "no such port" in link.last_error
        # the port comes back: the next attempt connects and asks for HELLO
        p2 = Peer.__new__(Peer)
        p2.master, slave = pty.openpty()
        os.symlink(os.ttyname(slave), peer.path)
        os.close(slave)
        p2.dec = P.Decoder()
        os.set_blocking(p2.master, False)
        try:
            clock.t = link.next_retry_ns
            link.service(clock.t)
            assert link.connected and link.counters.reconnects == 1
            assert p2.read_frames(want=1)[0][0] == P.HELLO_REQUEST
            # after a success the backoff starts again at the minimum
            p2.close()
            assert link.poll() == 0 and not link.connected
            assert link.next_retry_ns == clock.t + 100_000_000
        finally:
            p2.close()
    finally:
        link.close()


# ---- allocation ----------------------------------------------------------------------------------

def test_send_setpoint_and_poll_steady_state_allocation(peer):
    link = open_link(serial_cfg(peer.path))
    try:
        frame = telemetry_frame(9, state=1, uptime_ms=99999, frames_ok=12345)

        def tick(i):
            link.send_setpoint(200 + (i & 63), -(i & 31))
            peer.send(frame)
            link.poll()
            if (i & 15) == 0:
                peer.drain()

        for i in range(300):
            tick(i)
        gc.collect()
        tracemalloc.start()
        try:
            tick(0)
            before, _ = tracemalloc.get_traced_memory()
            tracemalloc.reset_peak()
            for i in range(3000):
                tick(i)
            after, peak = tracemalloc.get_traced_memory()
        finally:
            tracemalloc.stop()
        assert link.connected and link.telemetry.uptime_ms == 99999
        assert link.telemetry_count > 2000
        assert after - before < 4096, "send+poll keeps %d bytes over 3000 ticks" % (after - before)
        assert peak - before < 64 * 1024, "transient peak %d bytes" % (peak - before)
    finally:
        link.close()
