"""Bootloader entry (reset wiring, manual) and progress output."""
from __future__ import annotations

import io
from pathlib import Path

import pytest

from tests.hil_sim.boot_harness import BootSim, run_flash
from tools.stm32boot.entry import ResetMap, parse_reset_map, reset_sequence, run_lines
from tools.stm32boot.errors import UsageError
from tools.stm32boot.port import Port
from tools.stm32boot.progress import Progress


class LineRecorder(Port):
    """A Port whose modem-line writes are recorded instead of sent (a pty has no modem lines)."""

    def __init__(self) -> None:
        super().__init__("recorder", 115200, "even")
        self.calls: list[tuple[bool | None, bool | None]] = []

    def set_lines(self, rts: bool | None = None, dtr: bool | None = None) -> None:
        self.calls.append((rts, dtr))


def test_default_wiring_is_rts_boot0_dtr_nrst_active_low() -> None:
    rmap = parse_reset_map(None)
    assert rmap == ResetMap("rts", False, "dtr", False)
    # BOOT0 high = RTS pin high = RTS released; NRST low (reset) = DTR pin low = DTR asserted.
    assert rmap.lines(boot0_high=True, in_reset=True) == {"rts": False, "dtr": True}
    assert rmap.lines(boot0_high=True, in_reset=False) == {"rts": False, "dtr": False}
    assert rmap.lines(boot0_high=False, in_reset=False) == {"rts": True, "dtr": False}


@pytest.mark.parametrize("spec, expected", [
    ("swap", ResetMap("dtr", False, "rts", False)),
    ("invert-boot0", ResetMap("rts", True, "dtr", False)),
    ("swap,invert-nrst", ResetMap("dtr", False, "rts", True)),
    ("boot0=!dtr,nrst=rts", ResetMap("dtr", True, "rts", False)),
])
def test_reset_map_specs(spec: str, expected: ResetMap) -> None:
    assert parse_reset_map(spec) == expected


@pytest.mark.parametrize("spec", ["boot0=rts,nrst=rts", "bogus", "nrst=!cts"])
def test_reset_map_errors(spec: str) -> None:
    with pytest.raises(UsageError, match="--reset-map"):
        parse_reset_map(spec)


def test_reset_sequence_holds_boot0_high_through_reset() -> None:
    port, waits = LineRecorder(), []
    rmap = parse_reset_map("swap,invert-boot0")  # BOOT0 <- !DTR, NRST <- RTS
    run_lines(port, rmap, reset_sequence(rmap), sleep=waits.append)
    # step 1: in reset (RTS asserted -> NRST low), BOOT0 high (inverted DTR: asserted)
    # step 2: reset released, BOOT0 still high
    assert port.calls == [(True, True), (False, True)]
    assert waits and all(w > 0 for w in waits)


def test_manual_entry_without_a_terminal(tmp_path: Path) -> None:
    fw = tmp_path / "fw.bin"
    fw.write_bytes(bytes(range(256)) * 4)
    with BootSim(tmp_path) as sim:
        result = run_flash("--port", str(sim.link), "--parity", "none", "--enter", "manual",
                           "--verify", str(fw))
        flash = sim.stop()
    assert result.returncode == 0, result.stderr
    assert "hold BOOT0 high and press RESET" in result.stdout
    assert flash[:1024] == fw.read_bytes()


def test_quiet_prints_nothing(tmp_path: Path) -> None:
    fw = tmp_path / "fw.bin"
    fw.write_bytes(b"\x01" * 512)
    with BootSim(tmp_path) as sim:
        result = run_flash("--port", str(sim.link), "--parity", "none", "--quiet", "--verify", str(fw))
        sim.stop()
    assert result.returncode == 0 and result.stdout == "" and result.stderr == ""


class FakeTty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_progress_bar_and_lines() -> None:
    out = FakeTty()
    bar = Progress("auto", out)
    assert bar.mode == "bar"
    bar.start("write", 4096)
    bar.update(1024)
    bar._draw()
    bar.update(4096)
    bar.finish()
    text = out.getvalue()
    assert "\rwrite" in text and " 25%" in text and "100%" in text and "KiB/s" in text
    assert "4.0/4.0 KiB" in text and text.endswith("\n")

    plain = io.StringIO()
    lines = Progress("auto", plain)
    assert lines.mode == "lines"
    lines.start("verify", 2048)
    for done in range(256, 2049, 256):
        lines.update(done)
    lines.finish()
    text = plain.getvalue().splitlines()
    assert text[:3] == ["verify: 25% (512 of 2048 bytes)", "verify: 50% (1024 of 2048 bytes)",
                        "verify: 75% (1536 of 2048 bytes)"]
    assert text[3].startswith("verify: 2048 bytes in ") and len(text) == 4

    quiet = io.StringIO()
    q = Progress("quiet", quiet)
    q.start("write", 10)
    q.update(10)
    q.finish()
    q.info("hello")
    assert quiet.getvalue() == ""


def test_sync_does_not_take_chatter_for_an_ack() -> None:
    import os
    import threading
    import time
    import tty

    from tools.stm32boot.session import Session

    master, slave = os.openpty()
    tty.setraw(slave)
    os.set_blocking(master, False)
    stop = threading.Event()

    def chatter() -> None:  # an application streaming bytes that look like ACKs
        while not stop.is_set():
            try:
                os.write(master, b"\x79" * 64)
            except BlockingIOError:
                pass  # nobody reading: drop, as a UART would
            time.sleep(0.005)  # paces the chattering peer (about 12 kB/s), not a wait

    thread = threading.Thread(target=chatter, daemon=True)
    thread.start()
    port = Port(os.ttyname(slave), 115200, "none")
    try:
        port.open()
        assert not Session(port).try_sync(0.5)
    finally:
        stop.set()
        thread.join()
        port.close()
        os.close(master)
        os.close(slave)


def test_manual_entry_on_a_terminal_prompts_and_shows_a_bar(tmp_path: Path) -> None:
    """flash.py on a real terminal (a pty as its stdin/stdout): it asks, waits for Enter, and
    draws progress bars."""
    import os
    import select
    import subprocess
    import sys
    import time

    from tests.hil_sim.boot_harness import FLASH_PY, ROOT

    fw = tmp_path / "fw.bin"
    fw.write_bytes(bytes(range(256)) * 8)
    with BootSim(tmp_path) as sim:
        master, slave = os.openpty()
        proc = subprocess.Popen([sys.executable, str(FLASH_PY), "--port", str(sim.link), "--parity",
                                 "none", "--enter", "manual", "--verify", str(fw)],
                                cwd=ROOT, stdin=slave, stdout=slave, stderr=slave)
        os.close(slave)
        seen = b""

        def read_until(marker: bytes, timeout: float = 20) -> None:
            nonlocal seen
            deadline = time.monotonic() + timeout
            while marker not in seen and time.monotonic() < deadline:
                if select.select([master], [], [], 0.1)[0]:
                    try:
                        seen += os.read(master, 4096)
                    except OSError:  # EIO: the child closed the terminal
                        break
            assert marker in seen, seen

        read_until(b"then press Enter")
        assert sim.log.read_text().count("synchronised") == 0  # nothing sent before Enter
        os.write(master, b"\n")
        read_until(b"verify  [")
        assert proc.wait(20) == 0
        read_until(b"100%")
        os.close(master)
        flash = sim.stop()
    assert b"write   [" in seen and b"KiB/s" in seen
    assert flash[:2048] == fw.read_bytes()
