"""`python -m firmware check` against the host build of the MCU program on a pty, and what it says
when a part is missing: the camera (device named), the port (port named), HELLO (wiring hint), or a
protocol mismatch (both versions named)."""
from __future__ import annotations

import importlib.util
import os
import re
import subprocess
import sys
import threading
from pathlib import Path

import cv2
import pytest

from firmware import protocol as P
from firmware.check import next_step
from tests.synth_frames import line_frame

ROOT = Path(__file__).resolve().parent.parent


def run_check(overlay: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "firmware", "check", "--overlay", str(overlay), *extra],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)


@pytest.fixture(scope="module")
def frames(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("frames")
    for i in range(5):
        cv2.imwrite(str(d / f"f{i}.png"), line_frame(offset=10 * i).frame)
    return d


def overlay(tmp_path: Path, port: str, camera: str) -> Path:
    path = tmp_path / "overlay.toml"
    path.write_text(f'[camera]\n{camera}\n[link]\nport = "{port}"\n')
    return path


def replay(frames: Path) -> str:
    return f'backend = "replay"\nreplay_path = "{frames}"'


@pytest.fixture
def host_mcu(tmp_path: Path, host_binary: Path):
    from tests.hil_sim.mcu_runner import HostMcu, build_id
    with HostMcu(tmp_path / "mcu", clock="realtime", plant=False, binary=host_binary) as mcu:
        mcu.build_id = build_id("host")
        yield mcu


def test_check_passes_against_the_host_mcu(tmp_path: Path, frames: Path, host_mcu) -> None:
    proc = run_check(overlay(tmp_path, host_mcu.link_path, replay(frames)))
    out = proc.stdout
    assert proc.returncode == 0, out + proc.stderr
    hello = re.search(r"mcu +ok +HELLO: protocol (\d+), firmware (\d+\.\d+\.\d+), build id 0x([0-9a-f]{8}), "
                      r"board (\w+), drive type (\w+)", out)
    assert hello, out
    assert int(hello.group(1)) == P.PROTOCOL_VERSION
    assert int(hello.group(3), 16) == host_mcu.build_id
    assert hello.group(4) == "host" and hello.group(5) == "differential"
    fps = float(re.search(r"frames +ok +\d+ frames in [0-9.]+ s: ([0-9.]+) fps", out).group(1))
    assert 20.0 <= fps <= 40.0, out      # replay at [camera] fps = 30
    telem = re.search(r"telemetry +ok +([0-9.]+) Hz, state (\w+)", out)
    assert telem and float(telem.group(1)) > 10 and telem.group(2) == "DISARMED", out   # never armed
    assert re.search(r"counters +computer: tx_frames \d+, .*rx_frames [1-9]\d*, rx_errors 0", out), out
    assert re.search(r"counters +MCU: frames_ok [1-9]", out), out
    assert out.strip().splitlines()[-1] == "check: all checks passed; next: " + next_step()


def test_next_step_installs_the_service_first_when_it_is_not_there(tmp_path: Path) -> None:
    assert next_step(tmp_path / "ains.service") == (
        "install the service (sudo .venv/bin/python -m firmware install), then "
        "sudo systemctl enable --now ains; docs/deploy.md")
    (tmp_path / "ains.service").write_text("[Unit]\n")
    assert next_step(tmp_path / "ains.service") == "sudo systemctl enable --now ains"


def test_missing_port_is_named(tmp_path: Path, frames: Path) -> None:
    port = str(tmp_path / "ttyNOPE0")
    proc = run_check(overlay(tmp_path, port, replay(frames)))
    assert proc.returncode == 1
    assert re.search(r"link +FAIL +" + re.escape(port) + r": no such port", proc.stdout), proc.stdout
    assert "camera     ok" in proc.stdout           # the other checks still run and report
    assert "FAILED: link" in proc.stdout and "Traceback" not in proc.stderr


def test_missing_replay_source_is_named(tmp_path: Path, host_mcu) -> None:
    gone = tmp_path / "no-frames-here"
    proc = run_check(overlay(tmp_path, host_mcu.link_path, f'backend = "replay"\nreplay_path = "{gone}"'))
    assert proc.returncode == 1
    assert re.search(r"camera +FAIL +.*" + re.escape(str(gone)), proc.stdout), proc.stdout
    assert "mcu        ok" in proc.stdout
    assert "FAILED: camera" in proc.stdout and "Traceback" not in proc.stderr


@pytest.mark.skipif(importlib.util.find_spec("firmware.hal.camera_v4l2") is None,
                    reason="the v4l2 camera backend has not landed")
def test_missing_v4l2_device_is_named(tmp_path: Path, host_mcu) -> None:
    proc = run_check(overlay(tmp_path, host_mcu.link_path, 'backend = "v4l2"\ndevice = "/dev/video97"'))
    assert proc.returncode == 1
    assert re.search(r"camera +FAIL +.*/dev/video97", proc.stdout), proc.stdout
    assert "Traceback" not in proc.stderr


class FakeMcu:
    """The far end of a pty that sends HELLO frames of a chosen version and records what it gets."""

    def __init__(self, frame_version: int, hello_version: int) -> None:
        self.master, slave = os.openpty()
        self.path = os.ttyname(slave)
        self._slave = slave
        hello = P.Hello()
        hello.protocol_version, hello.fw_major, hello.build_id = hello_version, 9, 0xDEADBEEF
        content = bytes([frame_version, P.HELLO, 0, 0]) + hello.encode()
        content += P.crc16(content).to_bytes(2, "little")
        self.wire = P.cobs_encode(content) + b"\0"
        self.received = bytearray()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        import select
        while not self._stop.is_set():
            os.write(self.master, self.wire)
            r, _, _ = select.select([self.master], [], [], 0.05)
            if r:
                try:
                    self.received += os.read(self.master, 4096)
                except OSError:
                    pass

    def sent_types(self) -> set[int]:
        return {fr.type for fr in P.Decoder().feed(bytes(self.received))}

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        os.close(self.master)
        os.close(self._slave)


@pytest.mark.parametrize("frame_version, hello_version", [(2, 2), (1, 3)])
def test_protocol_mismatch_names_both_versions(tmp_path: Path, frames: Path, frame_version: int,
                                                hello_version: int) -> None:
    mcu = FakeMcu(frame_version, hello_version)
    try:
        proc = run_check(overlay(tmp_path, mcu.path, replay(frames)), "--hello-timeout", "0.5")
    finally:
        mcu.close()
    assert proc.returncode == 1
    assert re.search(rf"mcu +FAIL +.*protocol version {hello_version}, this program (speaks )?"
                     rf"{P.PROTOCOL_VERSION}", proc.stdout), proc.stdout
    # the computer asked for HELLO and nothing else: check never arms
    assert mcu.sent_types() == {P.HELLO_REQUEST}


def test_silent_port_says_no_hello_with_a_wiring_hint(tmp_path: Path, frames: Path) -> None:
    master, slave = os.openpty()
    try:
        proc = run_check(overlay(tmp_path, os.ttyname(slave), replay(frames)), "--hello-timeout", "0.3")
    finally:
        os.close(master)
        os.close(slave)
    assert proc.returncode == 1
    line = next(l for l in proc.stdout.splitlines() if " mcu " in l)
    assert "no HELLO from the MCU within 0.3 s" in line and "nothing received" in line
    assert "MCU TX -> computer RX" in line and "baud" in line


def test_bad_config_is_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[link]\nbaud = 12\n")
    proc = run_check(bad)
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and "baud" in proc.stderr and str(bad) in proc.stderr


class _FakeLink:
    """Just enough of a Link for check's own code paths."""

    def __init__(self, faults: int = 0, hello_error: Exception | None = None) -> None:
        from firmware.hal.link import LinkCounters
        self.telemetry = P.Telemetry()
        self.telemetry.faults = faults
        self.telemetry_count = 0
        self.counters = LinkCounters()
        self.hello_error = hello_error

    def poll(self) -> int:
        self.telemetry_count += 1
        return 1

    def wait_hello(self, timeout_s: float):
        raise self.hello_error

    def close(self) -> None:
        pass


def test_telemetry_faults_named_by_the_protocol_module(capsys):
    from firmware import check
    from firmware.config import load_config
    rep = check.Report()
    check._watch(None, _FakeLink(faults=P.FAULT_COMMAND_TIMEOUT | 0x0100), load_config(), 0.01, rep)
    out = capsys.readouterr().out
    assert "faults " + P.fault_names(P.FAULT_COMMAND_TIMEOUT | 0x0100) + "," in out   # unknown bit kept
    check._watch(None, _FakeLink(), load_config(), 0.01, rep)
    assert "faults none," in capsys.readouterr().out


def test_link_closed_during_hello_is_one_line_without_the_flash_hint(capsys, monkeypatch):
    from firmware import check
    from firmware.config import load_config
    from firmware.hal import link as link_mod
    err = link_mod.LinkClosed("/dev/ttyUSB0: HELLO: not connected (port closed by the other end)")
    monkeypatch.setattr(link_mod, "open_link", lambda cfg: _FakeLink(hello_error=err))
    rep = check.Report()
    assert check._open_link(load_config(), rep, 0.1) is None
    lines = [ln for ln in capsys.readouterr().out.splitlines() if " mcu " in ln]
    assert len(lines) == 1 and "FAIL" in lines[0] and "port closed" in lines[0]
    assert "flash" not in lines[0]
    assert rep.failed == ["mcu"]


def test_no_fixture_turns_a_broken_build_into_a_skip():
    # a C build error must show as a failure: a skip would hide it in the summary
    here = Path(__file__).resolve().parent
    bad = [f.name for f in sorted(here.glob("test_*.py"))
           if re.search(r"skip\([^)]*build failed", f.read_text())]
    assert bad == []

