"""Crash tests while driving: the vehicle program killed or hung, the MCU program killed.

The rig is the real vehicle program (`python -m firmware`, a replay camera that always sees the line,
auto-arm) and the real host build of the MCU program in realtime with its plant port, through a relay
pty that stands for the UART: a dead MCU leaves the port open and silent, as a real UART does, and the
relay records every frame the vehicle program sends. A thread reads the MCU's PLANT_OUT records
(every 1 ms, stamped with the MCU's own clock), so "time to zero output" is the MCU's figure:
from its first record after the kill to its first with both outputs zero.

Already covered elsewhere, not repeated here: the MCU's COMMAND_TIMEOUT latch and the loop's
clear-and-drive after a stall (test_loop_run.test_mcu_fault_stops_logs_and_clears), the pty
vanishing and coming back (test_loop_run.test_link_loss_reconnects_and_boots_again), pings resuming
after SIGCONT (test_deploy_notify_loop).
"""
from __future__ import annotations

import os
import select
import signal
import threading
import time
import tty
from pathlib import Path

import pytest

from firmware import protocol as P
from tests.hil_sim.mcu_runner import HostMcu, build
from tests.support import wait_until, write_config
from tests.synth_frames import make_frames
from tests.test_deploy_notify_loop import NotifyListener
from tests.test_loop_run import LoopProc

pytestmark = pytest.mark.timeout(60)
WATCHDOG_USEC = 300_000            # what the unit's WatchdogSec would be (here: 0.3 s)


class PlantWatch:
    """The MCU's plant port in realtime: zero encoders in, every PLANT_OUT out with its arrival time."""

    def __init__(self, mcu: HostMcu) -> None:
        self.mcu = mcu
        self.records: list[tuple[float, object]] = []     # (monotonic s, PlantOut)
        self._stop = False
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop:
            try:
                self.mcu.send_plant(0, 0, 12000)
                out = self.mcu.latest()
            except OSError:
                return                     # the MCU went away (the MCU-kill test)
            if out is not None:
                self.records.append((time.monotonic(), out))
            time.sleep(0.001)

    def latest(self):
        return self.records[-1][1] if self.records else None

    def driving(self) -> bool:
        out = self.latest()
        return out is not None and out.state == P.STATE_ARMED and (out.out_a, out.out_b) != (0, 0)

    def time_to_zero(self, after: float, timeout: float = 10.0) -> float:
        """The MCU's time (s) from its first record after `after` (monotonic) to its first zero one."""
        def zero():
            recs = [o for t, o in list(self.records) if t >= after]
            hit = next((o for o in recs if (o.out_a, o.out_b) == (0, 0)), None)
            return hit and (hit.time_us - recs[0].time_us) * 1e-6 + 1e-9
        return wait_until(zero, timeout, lambda: "outputs not zero: %s" % self.latest())

    def close(self) -> None:
        self._stop = True
        self._thread.join(2)


class Relay:
    """The UART: the vehicle program's pty <-> the MCU's pty, the MCU side replaceable; every frame
    from the vehicle program decoded and kept with its arrival time."""

    def __init__(self, mcu_path: str) -> None:
        self.master, self._slave = os.openpty()
        tty.setraw(self._slave)
        self.path = os.ttyname(self._slave)
        self.sent: list[tuple[float, int, bytes]] = []       # (monotonic s, type, payload)
        self._decoder = P.Decoder()
        self._mcu: int | None = None
        self.attach(mcu_path)
        self._stop = False
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def attach(self, mcu_path: str) -> None:
        fd = os.open(mcu_path, os.O_RDWR | os.O_NOCTTY)
        tty.setraw(fd)
        old, self._mcu = self._mcu, fd
        if old is not None:
            os.close(old)

    def _run(self) -> None:
        while not self._stop:
            mcu = self._mcu
            fds = [self.master] + ([mcu] if mcu is not None else [])
            r, _, _ = select.select(fds, [], [], 0.02)
            for fd in r:
                try:
                    data = os.read(fd, 4096)
                    if fd == self.master:
                        now = time.monotonic()
                        self.sent += [(now, f.type, bytes(f.payload)) for f in self._decoder.feed(data)]
                        if mcu is not None:
                            os.write(mcu, data)
                    else:
                        os.write(self.master, data)
                except OSError:            # the MCU died: its side is silent until attach()
                    if mcu is not None and self._mcu == mcu:
                        self._mcu = None
                        os.close(mcu)

    def setpoints(self, start: float, end: float) -> list[tuple[int, int]]:
        return [P.SETPOINT_STRUCT.unpack(p) for t, k, p in list(self.sent)
                if k == P.SETPOINT and start <= t < end]

    def close(self) -> None:
        self._stop = True
        self._thread.join(2)
        for fd in (self.master, self._slave, self._mcu):
            if fd is not None:
                os.close(fd)


@pytest.fixture
def rig(tmp_path: Path):
    build("host")
    frames = make_frames(tmp_path / "f", "L" * 20)         # replayed in a loop: always a line
    mcu = HostMcu(tmp_path / "mcu", clock="realtime").start()
    watch = PlantWatch(mcu)
    relay = Relay(mcu.link_path)
    cfg = write_config(tmp_path / "c.toml", frames, relay.path)
    made: list[LoopProc] = []

    def vehicle(env: dict | None = None) -> LoopProc:
        made.append(LoopProc(cfg, env=env))
        return made[-1]

    try:
        yield mcu, watch, relay, vehicle, tmp_path
    finally:
        for lp in made:
            lp.proc.send_signal(signal.SIGCONT)
            lp.kill()
        relay.close()
        watch.close()
        mcu.stop()


def _drive(lp: LoopProc, watch: PlantWatch, after: int = 0) -> int:
    """Wait until the vehicle program follows the line and the MCU drives the motors."""
    i = lp.wait_for(" -> FOLLOWING", after=after)
    wait_until(watch.driving, 10, lambda: "MCU not driving: %s\n%s" % (watch.latest(), lp.log()))
    return i


def test_sigkill_mcu_watchdog_stops_and_a_restarted_program_drives_again(rig):
    mcu, watch, relay, vehicle, _ = rig
    first = vehicle()
    _drive(first, watch)
    mcu_pid = mcu.proc.pid
    t_kill = time.monotonic()
    first.proc.kill()                                   # no signal handler, no zero, no DISARM
    first.proc.wait()
    stop_s = watch.time_to_zero(t_kill)
    out = watch.latest()
    wait_until(lambda: watch.latest().faults & P.FAULT_COMMAND_TIMEOUT, 5, "no COMMAND_TIMEOUT latched")
    assert "zero speed and DISARM sent" not in first.log()    # the MCU stopped on its own
    print(f"SIGKILL: MCU outputs zero {stop_s * 1000:.0f} ms after the kill (MCU clock); state {out.state}")
    second = vehicle()                                  # systemd's Restart=on-failure
    i = second.wait_for("BOOT -> FAULT (fault): mcu fault")     # the latched COMMAND_TIMEOUT …
    second.wait_for("FAULT -> READY (faults cleared)", after=i)  # … cleared (auto_arm: by the loop)
    _drive(second, watch)
    assert mcu.proc.pid == mcu_pid and mcu.proc.poll() is None      # the same MCU process throughout
    assert "HELLO from the MCU" in second.log()


def test_sigstop_mcu_stops_and_the_watchdog_pings_stop_within_one_period(rig):
    mcu, watch, relay, vehicle, tmp_path = rig
    listener = NotifyListener(str(tmp_path / "notify"))
    try:
        env = dict(os.environ, NOTIFY_SOCKET=listener.path, WATCHDOG_USEC=str(WATCHDOG_USEC))
        env.pop("WATCHDOG_PID", None)
        hung = vehicle(env)
        _drive(hung, watch)
        wait_until(lambda: len(listener.times("WATCHDOG=1")) >= 3, 5, "no WATCHDOG=1 while driving")
        t_stop = time.monotonic()
        os.kill(hung.proc.pid, signal.SIGSTOP)          # a hung tick: the process runs no code
        stop_s = watch.time_to_zero(t_stop)
        period = WATCHDOG_USEC / 1e6
        wait_until(lambda: time.monotonic() > t_stop + 2 * period, 5, "time")   # systemd's window
        pings = listener.times("WATCHDOG=1")
        assert [t for t in pings if t > t_stop + period] == [], "WATCHDOG=1 from a stopped process"
        last = max(pings)
        # systemd would now act: WatchdogSignal (SIGABRT) then SIGKILL, and Restart= starts it again
        t_abort = time.monotonic()
        assert t_abort - last > period
        hung.proc.kill()
        hung.proc.wait()
        print(f"SIGSTOP: MCU outputs zero {stop_s * 1000:.0f} ms after the stop (MCU clock); last ping "
              f"{(last - t_stop) * 1000:.0f} ms after it")
        again = vehicle(env)
        again.wait_for("FAULT -> READY (faults cleared)")
        _drive(again, watch)
        assert listener.first("READY=1", 1.0) is not None
        assert any(t > t_abort for t in listener.times("WATCHDOG=1"))
    finally:
        listener.close()


def test_mcu_killed_program_faults_sends_zero_and_reconnects(rig):
    mcu, watch, relay, vehicle, tmp_path = rig
    lp = vehicle()
    _drive(lp, watch)
    n = len(lp.lines)
    t_kill = time.monotonic()
    os.kill(mcu.proc.pid, signal.SIGKILL)               # the MCU program dies; the UART stays, silent
    i = lp.wait_for("-> FAULT (fault): link", after=n)
    t_fault = time.monotonic()
    wait_until(lambda: len(relay.setpoints(t_fault, time.monotonic())) >= 10, 5, "no setpoints in FAULT")
    second = HostMcu(tmp_path / "mcu2", clock="realtime", plant=False).start()
    try:
        t_back = time.monotonic()
        held = relay.setpoints(t_fault, t_back)
        assert held and set(held) == {(0, 0)}, held[:10]
        relay.attach(second.link_path)                    # the MCU is back (another process)
        j = lp.wait_for("FAULT -> BOOT (link back: boot again)", after=i)
        lp.wait_for("BOOT -> READY", after=j)
        lp.wait_for(" -> FOLLOWING", after=j)
        t_drive = time.monotonic()
        # until the vehicle was armed again, every setpoint stayed zero
        arm = min((t for t, kind, _ in list(relay.sent) if kind == P.ARM and t > t_back), default=t_drive)
        assert set(relay.setpoints(t_fault, arm)) == {(0, 0)}
        wait_until(lambda: any(sp != (0, 0) for sp in relay.setpoints(arm, time.monotonic())), 5,
                   lambda: "not driving after the reconnect:\n" + lp.log())
        print(f"MCU killed: FAULT {(t_fault - t_kill) * 1000:.0f} ms after the kill (host clock), "
              f"{len(held)} zero setpoints while it was away")
    finally:
        second.stop()
