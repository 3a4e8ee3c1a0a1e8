"""`python -m firmware` under a stand-in for systemd: NOTIFY_SOCKET and WATCHDOG_USEC set, a
replay camera, the host build of the MCU program behind a relay pty.

The relay lets the test hold the MCU back at first (READY must wait for its HELLO) and see when
the HELLO passed; SIGSTOP freezes the process as a hung tick would (no WATCHDOG may arrive then).
"""
from __future__ import annotations

import os
import select
import signal
import socket
import subprocess
import sys
import threading
import time
import tty
from pathlib import Path

import cv2
import pytest

from firmware import protocol as P
from tests.synth_frames import line_frame

ROOT = Path(__file__).resolve().parent.parent
WATCHDOG_USEC = 300_000          # the loop then pings at most every 75 ms
HOLD_S = 1.5                     # the MCU is cut off this long after the loop starts
FREEZE_S = 1.2                   # SIGSTOP this long


class NotifyListener:
    """The datagram socket systemd would hold; every message with its arrival time."""

    def __init__(self, path: str) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(path)
        self.path = path
        self.messages: list[tuple[float, str]] = []
        self._stop = False
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop:
            r, _, _ = select.select([self.sock], [], [], 0.05)
            if r:
                data = self.sock.recv(4096)
                self.messages.append((time.monotonic(), data.decode()))

    def first(self, prefix: str, timeout: float) -> float | None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for t, m in list(self.messages):
                if m.startswith(prefix):
                    return t
            time.sleep(0.01)
        return None

    def times(self, message: str) -> list[float]:
        return [t for t, m in list(self.messages) if m == message]

    def close(self) -> None:
        self._stop = True
        self._thread.join()
        self.sock.close()


class Relay:
    """Bytes between the loop's pty and the MCU's pty, cut until `connect()`; notes the first HELLO."""

    def __init__(self, mcu_path: str) -> None:
        self.master, self._slave = os.openpty()
        tty.setraw(self._slave)
        self.path = os.ttyname(self._slave)
        self.mcu = os.open(mcu_path, os.O_RDWR | os.O_NOCTTY)
        tty.setraw(self.mcu)
        self.connected = threading.Event()
        self.hello_at: float | None = None
        self._decoder = P.Decoder()
        self._stop = False
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop:
            r, _, _ = select.select([self.master, self.mcu], [], [], 0.02)
            for fd in r:
                try:
                    data = os.read(fd, 4096)
                except OSError:
                    continue
                if not self.connected.is_set():
                    continue            # cut: both directions dropped
                if fd == self.mcu:
                    if self.hello_at is None and any(f.type == P.HELLO for f in self._decoder.feed(data)):
                        self.hello_at = time.monotonic()
                    os.write(self.master, data)
                else:
                    os.write(self.mcu, data)

    def close(self) -> None:
        self._stop = True
        self._thread.join()
        for fd in (self.master, self._slave, self.mcu):
            os.close(fd)


@pytest.fixture
def rig(tmp_path: Path):
    from tests.hil_sim.mcu_runner import HostMcu, build
    build("host")            # a broken C build fails the test (RuntimeError), never a skip
    frames = tmp_path / "frames"
    frames.mkdir()
    for i in range(4):
        cv2.imwrite(str(frames / f"f{i}.png"), line_frame(offset=8 * i).frame)
    with HostMcu(tmp_path / "mcu", clock="realtime", plant=False) as mcu:
        relay = Relay(mcu.link_path)
        listener = NotifyListener(str(tmp_path / "notify"))
        overlay = tmp_path / "overlay.toml"
        overlay.write_text(f'[camera]\nbackend = "replay"\nreplay_path = "{frames}"\n'
                           f'[link]\nport = "{relay.path}"\n[loop]\nstatus_period_s = 0.5\n')
        env = dict(os.environ, NOTIFY_SOCKET=listener.path, WATCHDOG_USEC=str(WATCHDOG_USEC))
        env.pop("WATCHDOG_PID", None)
        t_spawn = time.monotonic()
        proc = subprocess.Popen([sys.executable, "-m", "firmware", "--overlay", str(overlay)],
                                cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True)
        try:
            yield proc, relay, listener, t_spawn
        finally:
            if proc.poll() is None:
                proc.send_signal(signal.SIGCONT)
                proc.kill()
            proc.communicate(timeout=10)
            listener.close()
            relay.close()


def _wait(cond, timeout: float) -> bool:
    """Poll `cond` until it holds or `timeout` s passed."""
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


def test_ready_after_hello_watchdog_while_ticking_none_while_stuck(rig) -> None:
    proc, relay, listener, t_spawn = rig

    # 1. with the MCU cut off, the loop runs but must not say READY
    assert listener.first("READY=1", HOLD_S) is None, "READY before the MCU's HELLO"
    assert proc.poll() is None, proc.communicate()[1]
    relay.connected.set()
    t_ready = listener.first("READY=1", 15.0)
    assert t_ready is not None, "no READY=1 once the MCU answered: " + proc.stderr.read(2000)
    assert relay.hello_at is not None and relay.hello_at < t_ready
    # ...and meanwhile, waiting for the HELLO, it keeps the watchdog fed: a bounded wait is no hang
    waiting = [t for t in listener.times("WATCHDOG=1") if t_spawn + 1.0 < t < t_ready]
    assert len(waiting) >= 3, f"{len(waiting)} WATCHDOG=1 while waiting for the MCU"
    assert max(b - a for a, b in zip(waiting, waiting[1:])) < WATCHDOG_USEC / 1e6

    # 2. the tick pings the watchdog, well inside its interval
    assert _wait(lambda: len([t for t in listener.times("WATCHDOG=1") if t >= t_ready]) >= 10, 10.0)
    t_stop = time.monotonic()
    pings = [t for t in listener.times("WATCHDOG=1") if t_ready <= t < t_stop]
    assert len(pings) >= 5, f"{len(pings)} WATCHDOG=1 in {t_stop - t_ready:.1f} s"
    gaps = sorted(b - a for a, b in zip(pings, pings[1:]))
    assert gaps[len(gaps) // 2] < WATCHDOG_USEC / 1e6 / 2

    # 3. a stuck process sends nothing; pings resume when it runs again
    os.kill(proc.pid, signal.SIGSTOP)
    time.sleep(FREEZE_S)                 # the stall itself is what is tested
    t_cont = time.monotonic()
    os.kill(proc.pid, signal.SIGCONT)
    assert _wait(lambda: any(t > t_cont for t in listener.times("WATCHDOG=1")), 10.0), \
        "no WATCHDOG=1 after SIGCONT"
    frozen = [t for t in listener.times("WATCHDOG=1") if t_stop + 0.1 < t < t_cont]
    assert frozen == []
    after = [t for t in listener.times("WATCHDOG=1") if t > t_cont]
    assert after, "no WATCHDOG=1 after SIGCONT"
    before = max(t for t in listener.times("WATCHDOG=1") if t <= t_stop + 0.1)
    assert after[0] - before > WATCHDOG_USEC / 1e6   # systemd would have fired here

    # 4. STATUS carries the state and the rate; SIGTERM ends with STOPPING=1 and exit 0
    status = [m for _, m in listener.messages if m.startswith("STATUS=")]
    assert status and "state=" in status[-1] and "rate=" in status[-1], status
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=10) == 0
    assert listener.first("STOPPING=1", 1.0) is not None
    order = [m.partition("=")[0] for _, m in listener.messages]
    assert order.index("READY") < order.index("STOPPING")
    print(f"ready {t_ready - t_spawn:.2f} s after spawn (MCU held back {HOLD_S} s); "
          f"{len(pings)} pings in {t_stop - t_ready:.1f} s, median gap {gaps[len(gaps) // 2] * 1000:.0f} ms; "
          f"gap across SIGSTOP {after[0] - before:.2f} s")
