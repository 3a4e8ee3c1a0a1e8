"""flash.py's user-facing errors: one line on stderr, non-zero exit, never a traceback."""
from __future__ import annotations

import contextlib
import os
import termios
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
    line = _one_line_error(run_flash("x.bin"), code=2)   # before the missing file: usage first
    assert line == "flash.py: error: --port PORT is required (only --dry-run opens no port)"


def test_parity_a_pty_cannot_carry_is_one_line(tmp_path: Path, fw: Path) -> None:
    """Linux takes 8E1 on a pty by dropping PARENB while the speed changes, and refuses it (EINVAL)
    once nothing else would change: pyserial's termios.error used to escape as a traceback."""
    with BootSim(tmp_path) as sim:
        with contextlib.suppress(termios.error):      # as a first run at 115200 8E1 leaves it
            serial.Serial(str(sim.link), 115200, parity=serial.PARITY_EVEN).close()
        result = run_flash("--port", str(sim.link), "--parity", "even", str(fw))
        sim.stop()
    assert "Traceback" not in result.stderr
    if result.returncode == 0:
        pytest.skip("this kernel takes 8E1 on a pty without complaint")
    assert _one_line_error(result) == (
        "flash.py: error: port %s refused 115200 baud 8E1: Invalid argument (a pseudo-terminal, "
        "such as the bootloader simulator, carries no parity: use --parity none or auto)" % sim.link)


def test_every_port_layer_error_is_a_port_error(monkeypatch) -> None:
    """Whatever pyserial or termios raise while opening, reading or writing becomes a PortError."""
    from tools.stm32boot import port as P
    from tools.stm32boot.errors import PortError

    class Broken:
        rts = dtr = None

        def open(self):
            raise termios.error(22, "Invalid argument")

        def read(self, n):
            raise OSError(5, "Input/output error")

        write = read

    monkeypatch.setattr(P.serial, "serial_for_url", lambda *a, **k: Broken())
    port = P.Port("/dev/ttyUSB7", 115200, "even")
    with pytest.raises(PortError, match=r"^port /dev/ttyUSB7 refused 115200 baud 8E1: Invalid "
                                        r"argument \(check --baud and --parity\)$"):
        port.open()
    port._ser = Broken()
    with pytest.raises(PortError, match="failed while reading: .*Input/output error"):
        port.read(1, 0.0)
    with pytest.raises(PortError, match="failed while writing: .*Input/output error"):
        port.write(b"\x7f")


def test_auto_parity_is_none_only_on_a_pty(tmp_path: Path) -> None:
    from tools.stm32boot.port import resolve_parity
    master, slave = os.openpty()
    try:
        (tmp_path / "link").symlink_to(os.ttyname(slave))
        assert resolve_parity("auto", str(tmp_path / "link")) == "none"
        assert resolve_parity("even", str(tmp_path / "link")) == "even"
    finally:
        os.close(master)
        os.close(slave)
    assert resolve_parity("auto", "/dev/null") == "even"          # a character device, not a pty
    assert resolve_parity("auto", "socket://localhost:7") == "even"
    assert resolve_parity("auto", str(tmp_path / "ttyNOPE")) == "even"   # open says it is missing
