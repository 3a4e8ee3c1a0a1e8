"""`python -m firmware` end to end: a replay camera (folders of synthetic frames) and the real host
build of the MCU program on a pty. Each test drives the state machine through transitions and reads
what the loop logged (one line per event) and what the MCU reports.

The version-mismatch test uses a small fake MCU on a pty (a test double of a wrongly flashed MCU).
"""
from __future__ import annotations

import os
import queue
import signal
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from firmware import protocol as P
from firmware.config import load_config, replace
from firmware.hal.link import open_link
from tests.hil_sim.mcu_runner import HostMcu, build
from tests.support import REPO, write_config
from tests.synth_frames import make_frames

pytestmark = pytest.mark.timeout(120)


@pytest.fixture(scope="module", autouse=True)
def _mcu_binary():
    build("host")


class LoopProc:
    """`python -m firmware` as a child; its stderr lines collected by a thread."""

    def __init__(self, config: Path, *extra: str, env: dict | None = None) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "firmware", "--config", str(config), *extra], cwd=REPO,
            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.lines: list[str] = []
        self._q: queue.Queue[str] = queue.Queue()
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()

    def _read(self) -> None:
        for line in self.proc.stderr:
            self.lines.append(line.rstrip("\n"))
            self._q.put(line)

    def wait_for(self, text: str, timeout: float = 30.0, after: int = 0) -> int:
        """Index of the first line (from `after`) containing text; fails after timeout."""
        deadline = time.monotonic() + timeout
        while True:
            for i in range(after, len(self.lines)):
                if text in self.lines[i]:
                    return i
            if time.monotonic() > deadline or (self.proc.poll() is not None and self._q.empty()
                                               and not self._t.is_alive()):
                raise AssertionError(f"no {text!r} in the loop's log:\n" + "\n".join(self.lines))
            try:
                self._q.get(timeout=0.05)
            except queue.Empty:
                pass

    def finish(self, timeout: float = 60.0) -> int:
        try:
            rc = self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            raise
        self._t.join(5)
        return rc

    def log(self) -> str:
        return "\n".join(self.lines)

    def transitions(self) -> list[str]:
        return [ln.split("state ", 1)[1] for ln in self.lines if " state " in ln and "->" in ln
                and "mcu:" not in ln]

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


@pytest.fixture
def mcu(tmp_path):
    with HostMcu(tmp_path / "mcu", plant=False) as m:
        yield m


def _mkdir(p: Path) -> Path:
    p.mkdir(parents=True, exist_ok=True)
    return p


def read_mcu(port: str, seconds: float = 0.5) -> P.Telemetry:
    """Open the MCU's link ourselves (after the loop exited) and return fresh telemetry."""
    link = open_link(replace(load_config(), "link", port=port).link)
    try:
        n0 = link.telemetry_count
        deadline = time.monotonic() + 5.0
        while link.telemetry_count < n0 + 3 and time.monotonic() < deadline:
            link.poll()
            time.sleep(0.01)
        assert link.telemetry_count >= n0 + 3, "no telemetry from the MCU"
        return link.telemetry
    finally:
        link.close()


def test_follow_line_lost_recover_and_stop(tmp_path, mcu):
    # 2 s line (boot and arming take some), 0.17 s gap (< line_lost_timeout: straight back),
    # 1 s line, 1 s gap (stops), line again
    frames = make_frames(tmp_path / "f", "L" * 60 + "." * 5 + "L" * 30 + "." * 30 + "L" * 40)
    cfg = write_config(tmp_path / "c.toml", frames, mcu.link_path, camera={"replay_loop": False})
    lp = LoopProc(cfg, "--max-ticks", "520")
    assert lp.finish() == 0, lp.log()
    t = lp.transitions()
    if t[2:4] == ["ARMING -> STOPPED (MCU armed)", "STOPPED -> FOLLOWING (line seen)"]:
        t[2:4] = ["ARMING -> FOLLOWING (MCU armed)"]     # armed before reacquire_frames frames
    want = ["BOOT -> READY (booted)", "READY -> ARMING (arm requested)",
            "ARMING -> FOLLOWING (MCU armed)", "FOLLOWING -> LINE_LOST (line lost)",
            "LINE_LOST -> FOLLOWING (line seen)", "FOLLOWING -> LINE_LOST (line lost)",
            "LINE_LOST -> STOPPED (line lost too long)", "STOPPED -> FOLLOWING (line seen)"]
    assert t[:len(want)] == want, lp.log()
    following = [ln for ln in lp.lines if "status: state=FOLLOWING" in ln and "mcu=ARMED" in ln]
    assert following, lp.log()
    assert any("out=0/0" not in ln for ln in following)          # the MCU drove the motors
    assert "zero speed and DISARM sent (MCU DISARMED)" in lp.log()


def test_camera_loss_faults_with_zero_speed_then_reopens(tmp_path, mcu):
    frames = make_frames(tmp_path / "f", "L" * 60)                # 2 s, then it stops
    cfg = write_config(tmp_path / "c.toml", frames, mcu.link_path, camera={"replay_loop": False})
    lp = LoopProc(cfg, "--max-ticks", "2000")
    try:
        lp.wait_for(" -> FOLLOWING")
        i = lp.wait_for("no frame for")
        ms = int(lp.lines[i].split("no frame for ")[1].split(" ms")[0])
        assert 100 <= ms < 1000                                   # frame_timeout_ms = 100
        j = lp.wait_for("-> FAULT (fault): camera", after=0)
        lp.wait_for("mcu: DISARM sent", after=j)
        k = lp.wait_for("reopened", after=j)
        lp.wait_for("FAULT -> READY (faults cleared)", after=k)
        lp.wait_for(" -> FOLLOWING", after=k)               # auto_arm drives again
    finally:
        lp.proc.send_signal(signal.SIGTERM)
    assert lp.finish() == 0, lp.log()


def test_link_loss_reconnects_and_boots_again(tmp_path):
    frames = make_frames(tmp_path / "f", "L" * 20)
    work = _mkdir(tmp_path / "mcu")
    first = HostMcu(work, plant=False).start()
    cfg = write_config(tmp_path / "c.toml", frames, first.link_path,
                       link={"reconnect_min_s": 0.05, "reconnect_max_s": 0.4})
    lp = LoopProc(cfg, "--max-ticks", "4000")
    second = None
    try:
        lp.wait_for(" -> FOLLOWING")
        first.stop()                                              # the serial port disappears
        i = lp.wait_for("link: lost")
        lp.wait_for("FAULT (fault): link", after=i - 3)
        time.sleep(0.5)           # the port stays away (time is the test): reconnects fail meanwhile
        second = HostMcu(work, plant=False).start()
        j = lp.wait_for("reconnected", after=i)
        lp.wait_for("FAULT -> BOOT (link back: boot again)", after=i)
        lp.wait_for("HELLO from the MCU", after=j)
        lp.wait_for("BOOT -> READY", after=j)
        lp.wait_for(" -> FOLLOWING", after=j)
        lp.proc.send_signal(signal.SIGTERM)
        assert lp.finish() == 0, lp.log()
        tel = read_mcu(second.link_path)
        assert tel.state == P.STATE_DISARMED
    finally:
        lp.kill()
        first.stop()
        if second is not None:
            second.stop()


def test_mcu_fault_stops_logs_and_clears(tmp_path, mcu):
    frames = make_frames(tmp_path / "f", "L" * 20)
    cfg = write_config(tmp_path / "c.toml", frames, mcu.link_path)
    lp = LoopProc(cfg, "--max-ticks", "4000")
    try:
        lp.wait_for(" -> FOLLOWING")
        n = len(lp.lines)
        os.kill(lp.proc.pid, signal.SIGSTOP)                      # the computer stalls: the MCU's
        time.sleep(0.8)           # a stall longer than the command watchdog (time is the test)
        os.kill(lp.proc.pid, signal.SIGCONT)
        i = lp.wait_for("mcu: fault COMMAND_TIMEOUT", after=n)
        lp.wait_for("-> FAULT (fault): mcu fault", after=n)
        j = lp.wait_for("CLEAR_FAULTS sent", after=i)
        lp.wait_for("FAULT -> READY (faults cleared)", after=j)
        lp.wait_for(" -> FOLLOWING", after=j)
    finally:
        lp.proc.send_signal(signal.SIGCONT)
        lp.proc.send_signal(signal.SIGTERM)
    assert lp.finish() == 0, lp.log()


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_commands_zero_and_disarm_then_exits_0(tmp_path, mcu, sig):
    frames = make_frames(tmp_path / "f", "L" * 20)
    cfg = write_config(tmp_path / "c.toml", frames, mcu.link_path)
    lp = LoopProc(cfg)                                            # no max ticks: runs until signalled
    try:
        lp.wait_for(" -> FOLLOWING")
        i = lp.wait_for("status: state=FOLLOWING")
        assert "mcu=ARMED" in lp.lines[i] and "out=0/0" not in lp.lines[i], lp.log()
        lp.proc.send_signal(sig)
        assert lp.finish(30) == 0, lp.log()
    finally:
        lp.kill()
    assert "signal: zero speed and DISARM sent" in lp.log()
    tel = read_mcu(mcu.link_path)
    assert tel.state == P.STATE_DISARMED
    assert (tel.out_a, tel.out_b) == (0, 0)
    assert tel.faults == 0


class FakeMcu:
    """A pty peer that answers HELLO_REQUEST with a HELLO of another protocol version and sends
    telemetry; it records every message type it receives."""

    def __init__(self, link_path: str, version: int) -> None:
        self.master, slave = os.openpty()
        self.slave_name = os.ttyname(slave)
        os.close(slave)
        os.symlink(self.slave_name, link_path)
        self.version = version
        self.received: list[int] = []
        self.stop = False
        self.seq = 0
        self.t = threading.Thread(target=self._run, daemon=True)
        self.t.start()

    def _frame(self, msg_type: int, payload: bytes) -> bytes:
        self.seq += 1
        return P.frame_bytes(msg_type, self.seq, payload)

    def _run(self) -> None:
        import select
        dec = P.Decoder()
        hello = struct.pack("<BBBBIBB", self.version, 9, 9, 9, 0xDEADBEEF, 0, 0)
        telem = bytes(44)                                         # DISARMED, no faults
        next_tel = 0.0
        while not self.stop:
            r, _, _ = select.select([self.master], [], [], 0.02)
            if r:
                try:
                    data = os.read(self.master, 4096)
                except OSError:
                    data = b""
                for fr in dec.feed(data):
                    self.received.append(fr.type)
                    if fr.type == P.HELLO_REQUEST:
                        os.write(self.master, self._frame(P.HELLO, hello))
            if time.monotonic() >= next_tel:
                next_tel = time.monotonic() + 0.02
                try:
                    os.write(self.master, self._frame(P.TELEMETRY, telem))
                except OSError:
                    pass

    def close(self) -> None:
        self.stop = True
        self.t.join(2)
        os.close(self.master)


def test_protocol_version_mismatch_refuses_to_arm(tmp_path):
    frames = make_frames(tmp_path / "f", "L" * 10)
    link_path = str(tmp_path / "fake_uart")
    fake = FakeMcu(link_path, version=P.PROTOCOL_VERSION + 1)
    try:
        cfg = write_config(tmp_path / "c.toml", frames, link_path)
        lp = LoopProc(cfg, "--max-ticks", "250")
        assert lp.finish() == 0, lp.log()
    finally:
        fake.close()
    msg = "the MCU speaks protocol version %d, this program speaks %d" % (P.PROTOCOL_VERSION + 1,
                                                                           P.PROTOCOL_VERSION)
    assert msg in lp.log()
    assert "BOOT -> FAULT (fault): protocol version" in lp.log()
    assert P.HELLO_REQUEST in fake.received
    assert P.ARM not in fake.received and P.PARAM_SET not in fake.received
    assert "READY" not in " ".join(lp.transitions())


def _one_line_failure(tmp_path, cfg: Path, rc: int) -> str:
    r = subprocess.run([sys.executable, "-m", "firmware", "--config", str(cfg), "--max-ticks", "5"],
                       cwd=REPO, capture_output=True, text=True, timeout=60)
    assert r.returncode == rc, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert "Traceback" not in r.stderr
    return lines[0]


def test_missing_camera_device_is_named(tmp_path, mcu):
    cfg = write_config(tmp_path / "c.toml", "", mcu.link_path,
                       camera={"backend": "v4l2", "device": "/dev/video97"})
    line = _one_line_failure(tmp_path, cfg, 1)
    assert "camera v4l2 /dev/video97: no such device" in line


def test_missing_replay_folder_is_named(tmp_path, mcu):
    cfg = write_config(tmp_path / "c.toml", tmp_path / "nothing", mcu.link_path)
    line = _one_line_failure(tmp_path, cfg, 1)
    assert str(tmp_path / "nothing") in line and "no such file or directory" in line


def test_missing_serial_port_is_named(tmp_path):
    frames = make_frames(tmp_path / "f", "L")
    cfg = write_config(tmp_path / "c.toml", frames, "/dev/ttyNOPE7")
    line = _one_line_failure(tmp_path, cfg, 1)
    assert "/dev/ttyNOPE7" in line


def test_bad_config_value_is_named(tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[loop]\nrate_hz = -5.0\n")
    line = _one_line_failure(tmp_path, cfg, 2)
    assert "[loop] rate_hz" in line and str(cfg) in line


def test_unknown_controller_is_named(tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text('[loop]\ncontroller = "nope"\n')
    line = _one_line_failure(tmp_path, cfg, 2)
    assert "[loop] controller" in line and "'nope'" in line


def test_camera_pacing_ticks_on_frame_arrival(tmp_path, mcu):
    frames = make_frames(tmp_path / "f", "L" * 10)
    cfg = write_config(tmp_path / "c.toml", frames, mcu.link_path,
                       loop={"pacing": "camera", "rate_hz": 0.0})          # rate = camera fps
    lp = LoopProc(cfg, "--max-ticks", "90", "--stats-json")
    assert lp.finish() == 0, lp.log()
    assert "camera pacing at 30 Hz" in lp.log()
    assert " -> FOLLOWING" in lp.log()
    import json
    stats = json.loads(lp.proc.stdout.read().strip().splitlines()[-1])["stats"]
    assert stats["pacing"] == "camera"
    assert stats["frames"] >= 0.8 * 90                     # (nearly) every tick had a new frame


def test_ground_station_link_is_started_when_enabled_and_bad_url_is_named(tmp_path, mcu):
    frames = make_frames(tmp_path / "f", "L" * 10)
    cfg = write_config(tmp_path / "c.toml", frames, mcu.link_path)
    ov = tmp_path / "bad.toml"
    ov.write_text('[gcs]\nenabled = true\nurl = "udpin:127.0.0.1"\n')
    r = subprocess.run([sys.executable, "-m", "firmware", "--config", str(cfg), "--overlay",
                        str(ov), "--max-ticks", "5"], cwd=REPO, capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "[gcs] url" in lines[0] and "udpin:127.0.0.1" in lines[0], r.stderr
    ov.write_text('[gcs]\nenabled = true\nurl = "udpin:127.0.0.1:0"\n')
    lp = LoopProc(cfg, "--overlay", str(ov), "--max-ticks", "150")
    assert lp.finish() == 0, lp.log()
    assert " -> FOLLOWING" in lp.log()


def test_arm_button_on_a_gpio_line_arms_and_disarms(tmp_path, mcu):
    """The sysfs GPIO backend against a scratch directory (the real pin cannot exist here)."""
    frames = make_frames(tmp_path / "f", "L" * 10)
    sysfs = _mkdir(tmp_path / "gpio")
    value = _mkdir(sysfs / "gpio17") / "value"
    value.write_text("1\n")                                   # released (active low)
    cfg = write_config(tmp_path / "c.toml", frames, mcu.link_path,
                       loop={"auto_arm": False, "arm_gpio": 17})
    env = dict(os.environ, AINS_GPIO_SYSFS=str(sysfs))
    lp = LoopProc(cfg, "--max-ticks", "3000", env=env)

    def press(seen: str, after: int = 0) -> int:              # held until the loop saw it
        value.write_text("0\n")
        i = lp.wait_for(seen, after=after)
        value.write_text("1\n")
        time.sleep(0.1)          # released for a few 50 Hz polls: the release is an input too
        return i

    try:
        lp.wait_for("BOOT -> READY")
        time.sleep(1.5)           # nothing must happen for a while (time is the test)
        assert "ARMING" not in lp.log()                       # no auto_arm: waits for the button
        i = press("button: GPIO 17 pressed in READY: arm")
        lp.wait_for(" -> FOLLOWING", after=i)
        j = press("pressed in FOLLOWING: disarm", after=i)
        lp.wait_for("FOLLOWING -> READY (disarm requested)", after=j)
        lp.proc.send_signal(signal.SIGTERM)
        assert lp.finish() == 0, lp.log()
    finally:
        lp.kill()
    assert (sysfs / "export").exists() is False               # the line was already exported


def test_arm_button_that_cannot_be_used_is_named(tmp_path, mcu):
    frames = make_frames(tmp_path / "f", "L")
    cfg = write_config(tmp_path / "c.toml", frames, mcu.link_path, loop={"arm_gpio": 23})
    r = subprocess.run([sys.executable, "-m", "firmware", "--config", str(cfg), "--max-ticks", "5"],
                       cwd=REPO, capture_output=True, text=True, timeout=60,
                       env=dict(os.environ, AINS_GPIO_SYSFS=str(tmp_path / "no-gpio")))
    assert r.returncode == 1 and "Traceback" not in r.stderr, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "[loop] arm_gpio 23: cannot use" in lines[0], r.stderr


def test_camera_reopen_backs_off_while_the_camera_is_missing(tmp_path, mcu):
    # 2 s of frames per (re)open: enough for the auto-arm retry (1 s) after the fault clears
    frames = make_frames(tmp_path / "f", "L" * 60)
    # frame_timeout_ms 300: a reopened replay's first frames come late on a loaded machine, and
    # this test is about the reopen backoff, not the 100 ms detection (tested elsewhere)
    cfg = write_config(tmp_path / "c.toml", frames, mcu.link_path,
                       camera={"replay_loop": False, "frame_timeout_ms": 300})
    lp = LoopProc(cfg, "--max-ticks", "3000")
    hidden = tmp_path / "hidden"
    try:
        lp.wait_for(" -> FOLLOWING")
        frames.rename(hidden)                                     # the camera is unplugged
        i = lp.wait_for("no frame for")
        k = lp.wait_for("next try in 800 ms", after=i)
        delays = [int(ln.split("next try in ")[1].split(" ms")[0]) for ln in lp.lines[i:k + 1]
                  if "next try in" in ln]
        assert delays == [200, 400, 800], delays                  # doubling from 100 ms
        assert str(frames) in lp.lines[k]                         # names the device
        hidden.rename(frames)                                     # plugged back in
        j = lp.wait_for("reopened", after=k)
        lp.wait_for(" -> FOLLOWING", after=j)
    finally:
        if hidden.exists():
            hidden.rename(frames)
        lp.proc.send_signal(signal.SIGTERM)
    assert lp.finish() == 0, lp.log()


def test_sd_notify_ready_after_hello_watchdog_status_and_stopping(tmp_path, mcu):
    import socket
    frames = make_frames(tmp_path / "f", "L" * 10)
    cfg = write_config(tmp_path / "c.toml", frames, mcu.link_path, loop={"status_period_s": 0.3})
    sock_path = str(tmp_path / "notify.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(sock_path)
    sock.settimeout(0.2)
    env = dict(os.environ, NOTIFY_SOCKET=sock_path, WATCHDOG_USEC="400000")
    lp = LoopProc(cfg, "--max-ticks", "250", env=env)
    got: list[bytes] = []
    try:
        while lp.proc.poll() is None or len(got) == 0:
            try:
                got.append(sock.recv(4096))
            except socket.timeout:
                if lp.proc.poll() is not None:
                    break
        while True:
            try:
                got.append(sock.recv(4096))
            except socket.timeout:
                break
    finally:
        sock.close()
    assert lp.finish() == 0, lp.log()
    kinds = [m.split(b"=")[0] for m in got]
    assert kinds.count(b"READY") == 1
    ready_at = kinds.index(b"READY")
    assert b"WATCHDOG" in kinds[ready_at:]
    assert any(m.startswith(b"STATUS=state=") for m in got)
    assert kinds[-1] == b"STOPPING"
    # READY only after the MCU's HELLO and configuration (the loop logged both before READY)
    assert "HELLO from the MCU" in lp.log() and "[drive] sent to the MCU" in lp.log()
