"""flash.py's user-facing errors: one line on stderr, non-zero exit, never a traceback."""
from __future__ import annotations

import os
import tty
from pathlib import Path

import pytest
import serial

from tests.hil_sim.boot_harness import BootSim, run_flash

PTY = ("--parity", "none")


def _one_line_error(result, code: int = 1) -> str:
    assert result.returncode == code, (result.returncode, result.stderr, result.stdout)
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("flash.py: error: "), result.stderr
    return lines[0]


@pytest.fixture()
def fw(tmp_path: Path) -> Path:
    path = tmp_path / "fw.bin"
    path.write_bytes(b"\x00" * 1024)
    return path


def test_missing_port(tmp_path: Path, fw: Path) -> None:
    line = _one_line_error(run_flash("--port", str(tmp_path / "ttyNOPE"), str(fw)))
    assert "ttyNOPE does not exist" in line


def test_busy_port(tmp_path: Path, fw: Path) -> None:
    with BootSim(tmp_path) as sim:
        holder = serial.Serial(str(sim.link), exclusive=True)  # another program has it open
        try:
            result = run_flash("--port", str(sim.link), *PTY, str(fw), retry_busy=False)
        finally:
            holder.close()
        sim.stop()
    assert "is busy: another program has it open" in _one_line_error(result)


@pytest.mark.parametrize("enter, hint", [
    ("via-app", "--enter dtr-rts"),
    ("manual", "BOOT0 is high during reset"),
])
def test_no_answer_to_sync(tmp_path: Path, fw: Path, enter: str, hint: str) -> None:
    master, slave = os.openpty()  # a line with nothing behind it
    tty.setraw(slave)
    try:
        result = run_flash("--port", os.ttyname(slave), *PTY, "--enter", enter,
                           "--sync-timeout", "0.5", str(fw))
    finally:
        os.close(master)
        os.close(slave)
    line = _one_line_error(result)
    assert "no answer from the bootloader" in line and hint in line


def test_dtr_rts_on_a_line_without_modem_lines(tmp_path: Path, fw: Path) -> None:
    with BootSim(tmp_path) as sim:
        line = _one_line_error(run_flash("--port", str(sim.link), *PTY, "--enter", "dtr-rts", str(fw)))
        sim.stop()
    assert "cannot drive RTS/DTR" in line and "--enter manual" in line


@pytest.mark.parametrize("name, content, message", [
    ("bad.hex", ":020000040800F2\n:0400000001020304F0\n:00000001FF\n", "bad.hex line 2: checksum mismatch"),
    ("cut.elf", b"\x7fELF\x01\x01\x01", "cut.elf: not an ELF file"),
    ("fw.srec", "S00600004844521B\n", "unknown firmware type '.srec'"),
])
def test_bad_file(tmp_path: Path, name: str, content, message: str) -> None:
    path = tmp_path / name
    path.write_bytes(content.encode() if isinstance(content, str) else content)
    assert message in _one_line_error(run_flash("--port", "/dev/null", "--dry-run", str(path)))


def test_unreadable_file(tmp_path: Path) -> None:
    line = _one_line_error(run_flash("--port", "/dev/null", str(tmp_path / "gone.bin")))
    assert "cannot read" in line and "gone.bin" in line


@pytest.mark.parametrize("size, base, message", [
    (1024, "0x20000000", "lies outside the STM32F405's flash (0x08000000-0x080FFFFF)"),
    (1024, "0x080FFE00", "lies outside"),
    (1024 * 1024 + 4, None, "larger than the STM32F405's 1024 KiB flash"),
])
def test_image_outside_or_larger_than_flash(tmp_path: Path, size: int, base, message: str) -> None:
    path = tmp_path / "big.bin"
    path.write_bytes(b"\x00" * size)
    args = ["--base", base] if base else []
    assert message in _one_line_error(run_flash("--port", "/dev/null", *args, str(path)))


def test_usage_errors() -> None:
    assert "no FIRMWARE file given" in _one_line_error(run_flash("--port", "/dev/null"))
    line = _one_line_error(run_flash("--port", "/dev/null", "--reset-map", "boot0=cts", "--enter",
                                     "dtr-rts", "--dry-run", "x.bin"), code=2)
    assert "--reset-map: 'boot0=cts' is not boot0=[!]rts|dtr" in line
    assert "not an address" in _one_line_error(run_flash("--port", "/dev/null", "--base", "nowhere",
                                                         "x.bin"), code=2)
    assert "--port" in _one_line_error(run_flash("x.bin"), code=2)
