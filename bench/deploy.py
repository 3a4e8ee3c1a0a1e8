"""Deployment figures: the unit's systemd-analyze security exposure, and start-to-READY time.

ready_time_s: from spawning `python -m firmware` (replay camera of synthetic frames, the host build
of the MCU program on a pty, NOTIFY_SOCKET set as systemd would) to the READY=1 datagram, i.e. what
`systemctl start ains` waits for. Median of RUNS cold starts; min and max are reported too.
"""
from __future__ import annotations

import os
import re
import select
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path, PurePosixPath

import cv2

from firmware import install
from tests.hil_sim.mcu_runner import HostMcu, build
from tests.synth_frames import line_frame

ROOT = Path(__file__).resolve().parent.parent
RUNS = 5
READY_TIMEOUT_S = 30.0


def exposure(workdir: Path) -> float:
    """`systemd-analyze security --offline=true` overall exposure of the unit install renders."""
    unit = workdir / "ains.service"
    unit.write_text(install.checkout_unit(
        install.Target(root=Path("/"), user="ains", config_dir=PurePosixPath("/etc/ains"))))
    out = subprocess.run(["systemd-analyze", "security", "--offline=true", "--no-pager", str(unit)],
                         capture_output=True, text=True, timeout=60).stdout
    m = re.search(r"Overall exposure level for \S+: ([0-9.]+)", out)
    if not m:
        raise RuntimeError("no exposure level in systemd-analyze output: " + out[-300:])
    return float(m.group(1))


def ready_once(workdir: Path, overlay: Path) -> float:
    path = workdir / "notify"
    path.unlink(missing_ok=True)
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(path))
    env = dict(os.environ, NOTIFY_SOCKET=str(path))
    env.pop("WATCHDOG_USEC", None)
    t0 = time.monotonic()
    proc = subprocess.Popen([sys.executable, "-m", "firmware", "--overlay", str(overlay), "--quiet"],
                            cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        while True:
            left = t0 + READY_TIMEOUT_S - time.monotonic()
            if left <= 0 or proc.poll() is not None:
                raise RuntimeError("no READY=1 within %.0f s: %s" % (
                    READY_TIMEOUT_S, proc.stderr.read(500).decode(errors="replace") if proc.poll() is not None else "timeout"))
            r, _, _ = select.select([sock], [], [], min(left, 0.1))
            if r and sock.recv(4096).startswith(b"READY=1"):
                return time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        proc.stderr.close()
        sock.close()


def measure() -> dict[str, float | int | str]:
    figures: dict[str, float | int | str] = {}
    with tempfile.TemporaryDirectory(prefix="ains-bench-deploy-") as tmp:
        work = Path(tmp)
        if shutil.which("systemd-analyze"):
            figures["systemd_security_exposure"] = exposure(work)
        else:
            figures["systemd_security_exposure_error"] = "systemd-analyze not installed"
        build("host")
        frames = work / "frames"
        frames.mkdir()
        for i in range(4):
            cv2.imwrite(str(frames / f"f{i}.png"), line_frame(offset=8 * i).frame)
        times = []
        for run in range(RUNS):
            # a fresh MCU each run: the loop's start includes its HELLO and PARAM_SETs from cold
            with HostMcu(work / f"mcu{run}", clock="realtime", plant=False) as mcu:
                overlay = work / "overlay.toml"
                overlay.write_text(f'[camera]\nbackend = "replay"\nreplay_path = "{frames}"\n'
                                   f'[link]\nport = "{mcu.link_path}"\n')
                times.append(ready_once(work, overlay))
        figures["ready_time_s"] = round(statistics.median(times), 3)
        figures["ready_time_min_s"] = round(min(times), 3)
        figures["ready_time_max_s"] = round(max(times), 3)
        figures["ready_time_runs"] = RUNS
    return figures
