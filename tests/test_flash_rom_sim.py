"""The bootloader simulator itself, byte for byte against AN3155, and its flash model."""
from __future__ import annotations

import time
from pathlib import Path

import pytest
import serial

from tests.hil_sim.boot_harness import BootSim, run_flash
from tests.hil_sim.flash_model import FLASH_BASE, ChipMemory, sector_starts
from tests.support import wait_until

ACK, NACK = b"\x79", b"\x1f"


def _xor(data: bytes) -> int:
    x = 0
    for b in data:
        x ^= b
    return x


def _addr(a: int) -> bytes:
    raw = a.to_bytes(4, "big")
    return raw + bytes([_xor(raw)])


@pytest.fixture()
def rom(tmp_path: Path):
    with BootSim(tmp_path) as sim:
        ser = serial.Serial(str(sim.link), 115200, timeout=1)
        ser.write(b"\x7f")
        assert ser.read(1) == ACK
        yield ser
        ser.close()
        sim.stop()


def _cmd(ser: serial.Serial, code: int) -> bytes:
    ser.write(bytes([code, code ^ 0xFF]))
    return ser.read(1)


def test_get_version_and_id(rom: serial.Serial) -> None:
    assert _cmd(rom, 0x00) == ACK
    n = rom.read(1)[0]
    body = rom.read(n + 1)
    assert body == bytes([0x31, 0x00, 0x01, 0x02, 0x11, 0x21, 0x31, 0x44, 0x63, 0x73, 0x82, 0x92])
    assert rom.read(1) == ACK
    assert _cmd(rom, 0x01) == ACK and rom.read(4) == b"\x31\x00\x00\x79"
    assert _cmd(rom, 0x02) == ACK and rom.read(4) == b"\x01\x04\x13\x79"


def test_sync_when_awake_and_bad_complement(rom: serial.Serial) -> None:
    # Awake, 0x7F is taken as a command byte: a second 0x7F is its (wrong) complement -> NACK.
    rom.timeout = 0.2
    rom.write(b"\x7f")
    assert rom.read(1) == b""
    rom.timeout = 1
    rom.write(b"\x7f")
    assert rom.read(1) == NACK
    rom.write(b"\x11\x11")
    assert rom.read(1) == NACK
    assert _cmd(rom, 0x63) == NACK  # write protect: refused
    assert _cmd(rom, 0x43) == NACK  # the F4 offers extended erase only


def test_write_read_and_refusals(rom: serial.Serial) -> None:
    data = bytes(range(16))
    assert _cmd(rom, 0x31) == ACK
    rom.write(_addr(0x0800_0100))
    assert rom.read(1) == ACK
    frame = bytes([len(data) - 1]) + data
    rom.write(frame + bytes([_xor(frame)]))
    assert rom.read(1) == ACK
    assert _cmd(rom, 0x11) == ACK
    rom.write(_addr(0x0800_00FC))
    assert rom.read(1) == ACK
    rom.write(b"\x13\xec")
    assert rom.read(1) == ACK and rom.read(20) == b"\xff" * 4 + data
    # address checksum wrong / unmapped address / ragged flash write / bad data checksum
    assert _cmd(rom, 0x11) == ACK
    rom.write(_addr(0x0800_0000)[:4] + b"\x00")
    assert rom.read(1) == NACK
    assert _cmd(rom, 0x11) == ACK
    rom.write(_addr(0x0900_0000))
    assert rom.read(1) == NACK
    assert _cmd(rom, 0x31) == ACK
    rom.write(_addr(0x0800_0202))
    assert rom.read(1) == ACK
    rom.write(b"\x03\x00\x00\x00\x00\x03")
    assert rom.read(1) == NACK
    assert _cmd(rom, 0x31) == ACK
    rom.write(_addr(0x0800_0200))
    assert rom.read(1) == ACK
    rom.write(b"\x03\x00\x00\x00\x00\x00")
    assert rom.read(1) == NACK


def test_extended_erase_forms(rom: serial.Serial) -> None:
    assert _cmd(rom, 0x44) == ACK
    body = b"\x00\x01\x00\x00\x00\x04"  # two sectors: 0 and 4
    rom.write(body + bytes([_xor(body)]))
    assert rom.read(1) == ACK
    assert _cmd(rom, 0x44) == ACK
    rom.write(b"\x00\x00\x00\x0c\x0c")  # sector 12 does not exist
    assert rom.read(1) == NACK
    assert _cmd(rom, 0x44) == ACK
    rom.write(b"\xff\xfe\x01")          # bank erase: single-bank chip
    assert rom.read(1) == NACK
    assert _cmd(rom, 0x44) == ACK
    rom.write(b"\xff\xff\x00")          # mass erase
    assert rom.read(1) == ACK


def test_flash_model_programs_by_and_and_erases_sectors() -> None:
    mem = ChipMemory()
    assert mem.write(FLASH_BASE, b"\x0f\xf0\xaa\x55")
    assert mem.write(FLASH_BASE, b"\xff\x00\x0f\xff")
    assert mem.read(FLASH_BASE, 4) == b"\x0f\x00\x0a\x55"
    starts = sector_starts()
    assert [s - FLASH_BASE for s in starts[:6]] == [0, 0x4000, 0x8000, 0xC000, 0x10000, 0x20000]
    assert starts[-1] == 0x080E_0000
    mem.write(starts[1] - 4, b"\x00" * 8)
    assert mem.erase_sector(1)
    assert mem.read(starts[1] - 4, 8) == b"\x00" * 4 + b"\xff" * 4
    assert not mem.erase_sector(12)
    assert mem.read(0x1FFF_C000, 2) == b"\xec\xaa"           # option bytes: RDP level 0
    assert not mem.write(0x2000_0000, b"\x00" * 4)          # RAM the ROM itself uses
    assert mem.write(0x2000_3000, b"\x01\x02") and mem.read(0x2000_3000, 2) == b"\x01\x02"
    assert mem.read(0x0810_0000 - 2, 4) is None


def test_timing_makes_transfers_take_wire_time(tmp_path: Path) -> None:
    size = 2048
    fw = tmp_path / "fw.bin"
    fw.write_bytes(bytes(range(256)) * (size // 256))
    with BootSim(tmp_path, "--timing", "--baud", "115200") as sim:
        t0 = time.monotonic()
        result = run_flash("--port", str(sim.link), "--parity", "none", "--verify", str(fw))
        elapsed = time.monotonic() - t0
        flash = sim.stop()
    assert result.returncode == 0, result.stderr
    assert flash[:size] == fw.read_bytes()
    # Bytes that must cross the wire (8 blocks written and read back) at 10 bits per byte: a
    # lower bound only, which a slow machine cannot break.
    wire = 8 * ((2 + 5 + 257 + 1 + 3) + (2 + 5 + 2 + 3 + 256))
    assert elapsed >= wire * 10 / 115200


def test_app_mode_chatters_answers_hello_and_jumps(tmp_path: Path) -> None:
    from firmware import protocol as p

    with BootSim(tmp_path, "--app-mode") as sim:
        ser = serial.Serial(str(sim.link), 115200, timeout=0.5)
        ser.reset_input_buffer()
        ser.write(b"\x00" + p.frame_bytes(p.HELLO_REQUEST, 0))
        frames = []
        dec = p.Decoder()

        def heard_both() -> bool:
            frames.extend((f.type, bytes(f.payload)) for f in dec.feed(ser.read(64)))
            return {p.HELLO, p.TELEMETRY} <= {t for t, _ in frames}

        wait_until(heard_both, 5.0, "HELLO and TELEMETRY from the application")
        hello = p.Hello().decode(next(pl for t, pl in frames if t == p.HELLO))
        assert hello.board == 1
        assert p.Telemetry().decode(next(pl for t, pl in frames if t == p.TELEMETRY)).state == 0
        ser.write(b"\x7f")                       # the application ignores the ROM's sync
        ser.write(b"\x00" + p.frame_bytes(p.ENTER_BOOTLOADER, 1, p.bootloader_payload(0x12345678)))

        def took_both() -> bool:     # wrong magic: still the application, chattering, both frames taken
            return any(p.Telemetry().decode(f.payload).frames_ok >= 2 for f in dec.feed(ser.read(64))
                       if f.type == p.TELEMETRY)

        wait_until(took_both, 5.0, "telemetry counting the ENTER_BOOTLOADER with the wrong magic")
        ser.write(b"\x00" + p.frame_bytes(p.ENTER_BOOTLOADER, 2, p.bootloader_payload()))
        wait_until(lambda: "jumping to the ROM" in sim.log.read_text(), 5.0, "the jump to the ROM")
        ser.reset_input_buffer()
        ser.timeout = 0.2
        assert ser.read(1) == b""                # the ROM is silent until asked
        ser.timeout = 1
        ser.write(b"\x7f")
        assert ser.read(1) == ACK                # the ROM, silent until asked
        ser.close()
        log = sim.log.read_text()
        sim.stop()
    assert log.count("jumping to the ROM") == 1
