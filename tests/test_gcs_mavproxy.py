"""MAVProxy itself as the ground station, driven through its stdin (no terminal needed)."""
from __future__ import annotations

import hashlib
import os
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from firmware.gcs import GcsLink
from tests.test_gcs_support import VehicleDouble, gcs_config, wait_until

MAVPROXY = Path(sys.executable).with_name("mavproxy.py")
MODULES = "link,signing,param,arm,mode"


class MavProxy:
    """mavproxy.py --master=udpout:… with a private HOME; commands on stdin, output collected."""

    def __init__(self, port: int, home: Path) -> None:
        env = dict(os.environ, HOME=str(home))
        self.p = subprocess.Popen(
            [str(MAVPROXY), f"--master=udpout:127.0.0.1:{port}", "--no-state",
             f"--default-modules={MODULES}"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
            cwd=home, env=env)
        self.out: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.p.stdout:
            self.out.append(line)

    def text(self) -> str:
        return "".join(self.out)

    def send(self, line: str) -> None:
        self.p.stdin.write(line + "\n")
        self.p.stdin.flush()

    def wait_for(self, needle: str, timeout: float = 20.0) -> bool:
        return wait_until(lambda: needle in self.text(), timeout=timeout, step=0.1)

    def close(self) -> None:
        if self.p.poll() is None:
            self.p.terminate()
            try:
                self.p.wait(10)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait(5)
        self._reader.join(5)


pytestmark = [pytest.mark.timeout(120),
              pytest.mark.skipif(not MAVPROXY.exists(), reason="MAVProxy not installed in .venv")]


def test_mavproxy_sees_the_rover_arms_changes_mode_and_sets_a_param(tmp_path):
    cfg, overlay = gcs_config(tmp_path)
    vehicle = VehicleDouble()
    with GcsLink(cfg, vehicle, overlay=overlay) as link:
        mp = MavProxy(link.local_address[1], tmp_path)
        try:
            assert mp.wait_for("Detected vehicle 1:1"), mp.text()
            assert mp.wait_for("Received 20 parameters"), mp.text()
            assert "Mode(20)" in mp.text()             # READY, our custom_mode 20
            mp.send("arm throttle")
            assert mp.wait_for("COMPONENT_ARM_DISARM: ACCEPTED"), mp.text()
            assert vehicle.count("arm") == 1 and vehicle.armed
            mp.send("mode HOLD")                       # MAVProxy maps HOLD to 4 (Rover's numbers)
            assert mp.wait_for("DO_SET_MODE: ACCEPTED"), mp.text()
            assert ("mode", "HOLD") in vehicle.calls
            assert mp.wait_for("HOLD>"), mp.text()     # the prompt follows our HEARTBEAT
            mp.send("param set LOOP_SPEED 0.8")
            assert wait_until(lambda: vehicle.params, timeout=10), mp.text()
            assert vehicle.params[-1][0] == {"loop.speed_m_s": 0.8}
            mp.send("param set LOOP_SPEED 99")
            assert mp.wait_for("out of range"), mp.text()
        finally:
            mp.close()
    assert "speed_m_s = 0.8" in overlay.read_text()


def test_mavproxy_with_the_signing_key(tmp_path):
    keyfile = tmp_path / "gcs.key"
    keyfile.write_text(hashlib.sha256(b"ains-passphrase").hexdigest() + "\n")
    cfg, overlay = gcs_config(tmp_path, key_file=str(keyfile))
    vehicle = VehicleDouble()
    with GcsLink(cfg, vehicle, overlay=overlay) as link:
        mp = MavProxy(link.local_address[1], tmp_path)
        try:
            # unsigned, MAVProxy gets nothing back and cannot command the vehicle
            assert wait_until(lambda: link.stats()["unsigned_refused"] >= 2, timeout=20), mp.text()
            assert "Detected vehicle" not in mp.text()
            mp.send("signing key ains-passphrase")
            assert mp.wait_for("Detected vehicle 1:1"), mp.text()
            mp.send("arm throttle")
            assert mp.wait_for("COMPONENT_ARM_DISARM: ACCEPTED"), mp.text()
            assert vehicle.armed
        finally:
            mp.close()
