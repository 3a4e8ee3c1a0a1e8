"""Fault injection in the simulator: NACKed writes, lost bytes, a chip that goes silent."""
from __future__ import annotations

import random
import re
from pathlib import Path

import pytest

from tests.hil_sim.boot_harness import BootSim, run_flash

KIB = 1024
PTY = ("--parity", "none")
IMAGE = random.Random(11).randbytes(16 * KIB)
# Bytes the host sends before the first WRITE: 0x7F, GET, GET_ID, EXTENDED_ERASE of sectors 0..
# (2 + 2 + 2 * 1 + 1); each 256-byte WRITE is then 2 + 5 + 258 = 265 bytes.
BEFORE_WRITES = 1 + 2 + 2 + 2 + 5
WRITE_BYTES = 265


@pytest.fixture()
def fw(tmp_path: Path) -> Path:
    path = tmp_path / "fw.bin"
    path.write_bytes(IMAGE)
    return path


def test_transient_write_nack_is_retried(tmp_path: Path, fw: Path) -> None:
    with BootSim(tmp_path, "--nack-write-block", "3") as sim:
        result = run_flash("--port", str(sim.link), *PTY, "--verify", str(fw))
        log = sim.log.read_text()
        flash = sim.stop()
    assert result.returncode == 0, result.stderr
    assert "injected NACK on write #3 at 0x08000300" in log
    assert "recovered from 1 transient line error" in result.stdout
    assert flash[:len(IMAGE)] == IMAGE


def test_persistent_write_nack_is_reported_with_progress(tmp_path: Path, fw: Path) -> None:
    with BootSim(tmp_path, "--nack-write-block", "3", "--nack-repeat", "1000") as sim:
        result = run_flash("--port", str(sim.link), *PTY, "--go", str(fw))
        log = sim.log.read_text()
        sim.stop()
    assert result.returncode == 1
    line = result.stderr.strip()
    assert "\n" not in line and "Traceback" not in line
    assert line.startswith("flash.py: error: write stopped at 0x08000300 after 768 of 16384 bytes:")
    assert "NACK on the data" in line
    assert "GO " not in log


@pytest.mark.parametrize("drops", [
    [0],                                                  # the first 0x7F
    [BEFORE_WRITES - 3],                                  # inside the erase's sector list
    [BEFORE_WRITES + 1],                                  # a WRITE's command complement
    [BEFORE_WRITES + 2 * WRITE_BYTES + 4],                # inside an address
    [BEFORE_WRITES + 5 * WRITE_BYTES + 100],              # inside a data block
    [BEFORE_WRITES + 9 * WRITE_BYTES + 264],              # a data block's checksum
    [BEFORE_WRITES + 20 * WRITE_BYTES + 50 + k for k in range(3)],  # three in a row
    [BEFORE_WRITES + 64 * WRITE_BYTES + 9 * 7 + 3],       # during verify (9 bytes per READ)
])
def test_lost_bytes_are_recovered(tmp_path: Path, fw: Path, drops: list[int]) -> None:
    args = [a for n in drops for a in ("--drop-byte-at", str(n))]
    with BootSim(tmp_path, *args) as sim:
        result = run_flash("--port", str(sim.link), *PTY, "--verify", str(fw))
        flash = sim.stop()
    assert result.returncode == 0, result.stderr
    assert flash[:len(IMAGE)] == IMAGE
    assert flash[len(IMAGE):] == b"\xff" * (len(flash) - len(IMAGE))


def test_stall_mid_write_reports_how_far_it_got(tmp_path: Path, fw: Path) -> None:
    stall = BEFORE_WRITES + 7 * WRITE_BYTES + 120  # silent in the middle of the 8th block
    with BootSim(tmp_path, "--stall-after", str(stall)) as sim:
        result = run_flash("--port", str(sim.link), *PTY, "--verify", str(fw))
        sim.stop()
    assert result.returncode == 1
    m = re.search(r"write stopped at (0x[0-9A-F]{8}) after (\d+) of 16384 bytes: .*no longer answers",
                  result.stderr)
    assert m, result.stderr
    assert int(m.group(1), 16) == 0x0800_0000 + 7 * 256 and int(m.group(2)) == 7 * 256
    assert "Traceback" not in result.stderr


def test_readout_protected_chip_is_explained(tmp_path: Path, fw: Path) -> None:
    with BootSim(tmp_path, "--readout-protected") as sim:
        result = run_flash("--port", str(sim.link), *PTY, "--verify", str(fw))
        flash = sim.stop()
    assert result.returncode == 1
    line = result.stderr.strip()
    assert "\n" not in line and "EXTENDED_ERASE of sectors 0: NACK on the command byte" in line
    assert "readout protection (RDP)" in line
    assert flash == b"\xff" * len(flash)
