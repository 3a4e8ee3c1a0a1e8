"""Cross-check with a real peer nobody here wrote: Debian's stm32flash against our simulator,
and our flasher and stm32flash reading each other's work back byte for byte."""
from __future__ import annotations

import random
import shutil
import subprocess
from pathlib import Path

import pytest

from tests.hil_sim.boot_harness import BootSim, run_flash

pytestmark = pytest.mark.skipif(shutil.which("stm32flash") is None,
                                reason="stm32flash not installed (Debian package stm32flash)")
KIB = 1024
IMAGE = random.Random(21).randbytes(36 * KIB + 52)  # ragged length, three sectors


def stm32flash(*args: str) -> subprocess.CompletedProcess:
    result = subprocess.run(["stm32flash", "-m", "8n1", "-b", "115200", *args],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr
    return result


def test_stm32flash_writes_and_flash_py_reads_it_back(tmp_path: Path) -> None:
    img = tmp_path / "img.bin"
    img.write_bytes(IMAGE)
    with BootSim(tmp_path) as sim:
        out = stm32flash("-w", str(img), "-v", "-S", "0x08000000", str(sim.link))
        assert "Device ID    : 0x0413" in out.stdout
        stm32flash("-r", str(tmp_path / "theirs.bin"), "-S", "0x08000000:%d" % len(IMAGE), str(sim.link))
        ours = run_flash("--port", str(sim.link), "--parity", "none", "--read-back",
                         str(tmp_path / "ours.bin"), "--length", str(len(IMAGE)))
        assert ours.returncode == 0, ours.stderr
        # and our verify agrees with what stm32flash wrote
        check = run_flash("--port", str(sim.link), "--parity", "none", "--erase", "none", "--verify",
                          str(img))
        assert check.returncode == 0, check.stderr
        flash = sim.stop()
    assert (tmp_path / "theirs.bin").read_bytes() == IMAGE
    assert (tmp_path / "ours.bin").read_bytes() == IMAGE
    assert flash[:len(IMAGE)] == IMAGE


def test_flash_py_writes_and_stm32flash_reads_it_back(tmp_path: Path) -> None:
    img = tmp_path / "img.bin"
    img.write_bytes(IMAGE[::-1])
    with BootSim(tmp_path) as sim:
        ours = run_flash("--port", str(sim.link), "--parity", "none", "--verify", str(img))
        assert ours.returncode == 0, ours.stderr
        stm32flash("-r", str(tmp_path / "theirs.bin"), "-S", "0x08000000:%d" % len(IMAGE), str(sim.link))
        sim.stop()
    assert (tmp_path / "theirs.bin").read_bytes() == IMAGE[::-1]
