"""The real host build (mcu/build/host/motor_ctrl, and its ASan/UBSan twin) through its pty UART and
the plant port, driven by tests/hil_sim/mcu_runner.py. Lockstep timing is exact on the virtual clock."""
from __future__ import annotations

import math
import signal
import socket
import subprocess
import time

import pytest
import serial

from firmware import protocol as P
from tests.hil_sim.mcu_runner import HostMcu, McuError, build, build_id


class Link:
    """The computer's side of the UART: frames out, decoded frames in, bytes-written counter."""

    def __init__(self, port: str) -> None:
        self.ser = serial.Serial(port, 115200, timeout=0)
        self.dec = P.Decoder()
        self.written = 0
        self.seq = 0

    def send(self, msg_type: int, payload: bytes = b"", seq: int | None = None) -> int:
        if seq is None:
            self.seq = (self.seq + 1) & 0xFFFF
            seq = self.seq
        data = P.frame_bytes(msg_type, seq, payload)
        self.ser.write(data)
        self.ser.flush()
        self.written += len(data)
        return seq

    def frames(self, wait: float = 0.05) -> list[tuple[int, int, bytes]]:
        out = []
        deadline = time.monotonic() + wait
        while True:
            data = self.ser.read(65536)
            if data:
                out += [(f.type, f.seq, bytes(f.payload)) for f in self.dec.feed(data)]
            elif time.monotonic() > deadline:
                return out
            else:
                time.sleep(0.005)

    def wait_for(self, msg_type: int, timeout: float = 3.0) -> tuple[int, int, bytes]:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for f in self.frames(0.02):
                if f[0] == msg_type:
                    return f
        raise AssertionError("no frame of type 0x%02x within %.1f s" % (msg_type, timeout))

    def close(self) -> None:
        self.ser.close()


class Wheel:
    """First-order wheel: speed follows duty beyond a dead-band; cumulative encoder ticks."""

    def __init__(self, max_mm_s: float = 3000.0, deadband: float = 50.0, tau_s: float = 0.05) -> None:
        self.v = 0.0
        self.pos = 0.0
        self.max, self.db, self.tau = max_mm_s, deadband, tau_s

    def step(self, duty: int) -> int:
        eff = math.copysign(max(0.0, abs(duty) - self.db), duty) / (1000.0 - self.db)
        self.v += (eff * self.max - self.v) * 0.001 / self.tau
        self.pos += self.v * 0.001
        return int(self.pos * 4.0)                 # 4000 ticks/m


@pytest.fixture(params=["host", "host-asan"])
def binary(request):
    return build(request.param)


def assert_clean_stderr(mcu: HostMcu) -> None:
    err = mcu.stderr_text()
    assert "AddressSanitizer" not in err and "runtime error" not in err, err


def test_lockstep_arm_follow_then_timeout_ramp_and_fault(tmp_path, binary):
    mcu = HostMcu(tmp_path, clock="lockstep", binary=binary).start()
    link = Link(mcu.link_path)
    try:
        t = 1000
        out = mcu.step(t, 0, 0)
        assert (out.state, out.faults, out.out_a, out.out_b) == (0, 0, 0, 0) and out.time_us == t

        link.send(P.HELLO_REQUEST)
        t += 1000
        mcu.step(t, 0, 0, link_rx_total=link.written)
        hello = P.Hello().decode(link.wait_for(P.HELLO)[2])
        assert hello.build_id == build_id("host") and hello.board == 0 and hello.drive_type == 0

        link.send(P.ARM)
        wheels = [Wheel(), Wheel(max_mm_s=2600.0)]
        outs = []
        last_fresh = None
        enc = (0, 0)
        for i in range(1500):                      # 1.5 s: setpoint every 10 ms, 1 ms steps
            if i % 10 == 0:
                link.send(P.SETPOINT, P.setpoint_payload(900, 500))
                last_fresh = t + 1000              # taken at the next tick
            t += 1000
            out = mcu.step(t, enc[0], enc[1], link_rx_total=link.written)
            assert out.time_us == t
            enc = (wheels[0].step(out.out_a), wheels[1].step(out.out_b))
            outs.append(out)
        assert all(o.state == P.STATE_ARMED for o in outs)
        want = (900 * (1 - 0.5e-3 * 70), 900 * (1 + 0.5e-3 * 70))   # 0.5 /m left turn, track 140 mm
        assert wheels[0].v == pytest.approx(want[0], rel=0.03)
        assert wheels[1].v == pytest.approx(want[1], rel=0.03)
        assert outs[-1].out_b > outs[-1].out_a > 0

        tel = [P.Telemetry().decode(f[2]) for f in link.frames() if f[0] == P.TELEMETRY]
        assert tel and tel[-1].state == P.STATE_ARMED and tel[-1].frames_ok >= 150
        by_time = {o.time_us // 1000: o for o in outs}
        for tm in tel[-10:]:                       # the plant sees exactly the telemetry's outputs
            o = by_time[tm.uptime_ms]
            assert (tm.out_a, tm.out_b) == (o.out_a, o.out_b)

        # Stop sending: STOPPING exactly cmd_timeout after the last fresh setpoint, ramp at
        # failsafe_decel (6 mm/s per tick from 900) and FAULT with zero outputs.
        trip = fault = None
        ramp = []
        while fault is None and t < last_fresh + 1_000_000:
            t += 1000
            out = mcu.step(t, enc[0], enc[1], link_rx_total=link.written)
            enc = (wheels[0].step(out.out_a), wheels[1].step(out.out_b))
            if out.state == P.STATE_STOPPING:
                trip = trip or t
                ramp.append(out)
            if out.state == P.STATE_FAULT:
                fault = t
                assert (out.out_a, out.out_b) == (0, 0)
                assert out.faults == P.FAULT_COMMAND_TIMEOUT
        assert trip == last_fresh + 250_000
        assert fault == trip + (math.ceil(900 / 6) - 1) * 1000
        assert abs(ramp[-1].out_a) < abs(ramp[0].out_a)
        for _ in range(50):                        # latched: zero outputs while nothing is sent
            t += 1000
            out = mcu.step(t, enc[0], enc[1], link_rx_total=link.written)
            assert (out.state, out.out_a, out.out_b) == (P.STATE_FAULT, 0, 0)
        ev = [P.FaultEvent().decode(f[2]) for f in link.frames() if f[0] == P.FAULT]
        assert ev and ev[0].fault == P.FAULT_COMMAND_TIMEOUT
        tel = [P.Telemetry().decode(f[2]) for f in link.frames(0.0) if f[0] == P.TELEMETRY]
        link.send(P.HELLO_REQUEST)                  # flush one more telemetry period
        for _ in range(25):
            t += 1000
            mcu.step(t, enc[0], enc[1], link_rx_total=link.written)
        tel = [P.Telemetry().decode(f[2]) for f in link.frames() if f[0] == P.TELEMETRY]
        assert tel[-1].watchdog_trips == 1 and tel[-1].state == P.STATE_FAULT
    finally:
        link.close()
        assert mcu.stop() == 0
    assert_clean_stderr(mcu)


def test_lockstep_ackermann_outputs_pulses(tmp_path):
    with HostMcu(tmp_path, clock="lockstep", drive="ackermann") as mcu:
        link = Link(mcu.link_path)
        t = 0
        link.send(P.ARM)
        for i in range(600):
            if i % 10 == 0:
                link.send(P.SETPOINT, P.setpoint_payload(1250, -1000))   # right turn, 1 /m
            t += 1000
            out = mcu.step(t, 0, 0, link_rx_total=link.written)
        assert out.out_a == round(1500 + math.degrees(math.atan(0.16)) / 30 * 500)
        assert out.out_b == 1500 + 250 + 30
        link.send(P.ESTOP)
        t += 1000
        out = mcu.step(t, 0, 0, link_rx_total=link.written)
        assert (out.state, out.out_a, out.out_b) == (P.STATE_ESTOP, 0, 0)
        link.close()


def test_sigterm_zeroes_outputs_then_exits_0(tmp_path):
    mcu = HostMcu(tmp_path, clock="realtime").start()
    link = Link(mcu.link_path)
    try:
        link.send(P.PARAM_SET, P.param_set_payload(P.P_CMD_TIMEOUT_MS, 1000))   # a loaded CI box stalls
        link.send(P.ARM)
        deadline = time.monotonic() + 5.0
        out = None
        while time.monotonic() < deadline:
            link.send(P.SETPOINT, P.setpoint_payload(800, 0))
            mcu.send_plant(0, 0)
            time.sleep(0.02)
            out = mcu.latest() or out
            if out and out.state == P.STATE_ARMED and out.out_a > 100:
                break
        assert out and out.state == P.STATE_ARMED and out.out_a > 100
        mcu.proc.send_signal(signal.SIGTERM)
        assert mcu.proc.wait(timeout=5) == 0
        last = mcu.latest()
        assert last is not None and (last.out_a, last.out_b) == (0, 0)
        assert last.state == P.STATE_DISARMED
    finally:
        link.close()
        assert mcu.stop() == 0
        assert mcu.stop() == 0                     # safe twice


def test_plant_port_closing_stops_the_mcu(tmp_path):
    mcu = HostMcu(tmp_path, clock="lockstep").start()
    mcu.step(5000, 0, 0)
    mcu._sock.close()
    mcu._sock = None
    assert mcu.proc.wait(timeout=5) == 0
    assert "plant port closed" in mcu.stderr_text()
    mcu.stop()


def test_realtime_without_plant_answers_hello_and_streams_telemetry(tmp_path):
    with HostMcu(tmp_path, plant=False) as mcu:
        with pytest.raises(McuError):
            mcu.latest()
        link = Link(mcu.link_path)
        link.send(P.HELLO_REQUEST)
        hello = P.Hello().decode(link.wait_for(P.HELLO)[2])
        assert hello.build_id == build_id("host")
        tel = P.Telemetry().decode(link.wait_for(P.TELEMETRY)[2])
        assert tel.battery_mv == 12000 and tel.state == P.STATE_DISARMED
        link.close()


def test_uart_over_tcp(tmp_path):
    proc = subprocess.Popen([str(build("host")), "--uart", "tcp:0", "--plant", "none"],
                            stdout=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline().split()
        assert line[0] == "uart" and line[1].startswith("socket://127.0.0.1:")
        port = int(line[1].rsplit(":", 1)[1])
        s = socket.create_connection(("127.0.0.1", port), timeout=5)
        s.sendall(P.frame_bytes(P.HELLO_REQUEST, 1))
        dec = P.Decoder()
        deadline = time.monotonic() + 5
        got = []
        while time.monotonic() < deadline and P.HELLO not in got:
            got += [f.type for f in dec.feed(s.recv(4096))]
        assert P.HELLO in got
        s.close()
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=5) == 0


def test_bad_command_line_is_refused():
    proc = subprocess.run([str(build("host")), "--uart", "bogus:1", "--plant", "none"],
                          capture_output=True, text=True, timeout=10)
    assert proc.returncode == 2 and "usage" in proc.stderr
    proc = subprocess.run([str(build("host")), "--uart", "tcp:0", "--plant", "none", "--clock", "lockstep"],
                          capture_output=True, text=True, timeout=10)
    assert proc.returncode == 2 and "lockstep" in proc.stderr


def test_lockstep_waits_for_announced_link_bytes(tmp_path):
    """A STEP announcing link_rx_total bytes is not run until they arrived (here: written late)."""
    import threading

    with HostMcu(tmp_path, clock="lockstep") as mcu:
        link = Link(mcu.link_path)
        mcu.step(1000, 0, 0)
        arm = P.frame_bytes(P.ARM, 1)
        late = threading.Timer(0.3, lambda: (link.ser.write(arm), link.ser.flush()))
        late.start()
        t0 = time.monotonic()
        out = mcu.step(2000, 0, 0, link_rx_total=len(arm))
        late.join()
        assert time.monotonic() - t0 >= 0.25          # it blocked for the bytes ...
        assert out.state == P.STATE_ARMED and out.time_us == 2000   # ... and handled them at t = 2 ms
        link.close()


def test_lockstep_with_tcp_uart_and_tcp_plant():
    from tests.hil_sim.mcu_runner import PLANT_IN, PLANT_OUT

    proc = subprocess.Popen([str(build("host")), "--uart", "tcp:0", "--plant", "tcp:0", "--clock", "lockstep"],
                            stdout=subprocess.PIPE, text=True)
    try:
        uart = proc.stdout.readline().split()[1]
        plant = proc.stdout.readline().split()[1]
        assert uart.startswith("socket://127.0.0.1:") and plant.startswith("tcp:127.0.0.1:")
        ps = socket.create_connection(("127.0.0.1", int(plant.rsplit(":", 1)[1])), timeout=5)
        us = socket.create_connection(("127.0.0.1", int(uart.rsplit(":", 1)[1])), timeout=5)
        arm = P.frame_bytes(P.ARM, 1)
        us.sendall(arm)

        def step(t, rx):
            ps.sendall(PLANT_IN.pack(1, 0, 0, 12000, t, rx))
            buf = b""
            while len(buf) < PLANT_OUT.size:
                buf += ps.recv(PLANT_OUT.size - len(buf))
            return PLANT_OUT.unpack(buf)

        assert step(1000, len(arm))[1] == P.STATE_ARMED
        estop = P.frame_bytes(P.ESTOP, 2)
        us.sendall(estop)
        assert step(2000, len(arm) + len(estop))[1] == P.STATE_ESTOP
        ps.close()
        assert proc.wait(timeout=5) == 0
        us.close()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_realtime_watchdog_trips_when_setpoints_stop(tmp_path):
    """Realtime clock: no timing asserted, only that silence ends in a latched timeout fault."""
    with HostMcu(tmp_path, clock="realtime") as mcu:
        link = Link(mcu.link_path)
        link.send(P.ARM)
        link.send(P.SETPOINT, P.setpoint_payload(300, 0))
        deadline = time.monotonic() + 10.0
        out = None
        while time.monotonic() < deadline:
            mcu.send_plant(0, 0)
            time.sleep(0.02)
            out = mcu.latest() or out
            if out and out.state == P.STATE_FAULT:
                break
        assert out and out.state == P.STATE_FAULT and out.faults == P.FAULT_COMMAND_TIMEOUT
        assert (out.out_a, out.out_b) == (0, 0)
        ev = P.FaultEvent().decode(link.wait_for(P.FAULT)[2])
        assert ev.fault == P.FAULT_COMMAND_TIMEOUT
        link.close()
