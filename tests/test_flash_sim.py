"""tools/flash.py against the bootloader simulator on a real pty: formats, partial sectors,
verify, GO, dry run, via-app entry, erase variants, chip id, read-back."""
from __future__ import annotations

import random
import subprocess
from pathlib import Path

import pytest

from tests.hil_sim.boot_harness import FLASH_BASE, BootSim, objcopy, run_flash

KIB = 1024
FLASH_SIZE = 1024 * KIB
PTY = ("--parity", "none")  # a pty carries no parity: the simulator speaks 8N1


def _random(n: int, seed: int) -> bytes:
    return random.Random(seed).randbytes(n)


def _ok(result) -> str:
    assert result.returncode == 0, result.stderr + result.stdout
    assert "Traceback" not in result.stderr
    return result.stdout


def test_bin_write_verify_go(tmp_path: Path) -> None:
    image = _random(40 * KIB + 12, 1)
    fw = tmp_path / "fw.bin"
    fw.write_bytes(image)
    with BootSim(tmp_path) as sim:
        out = _ok(run_flash("--port", str(sim.link), *PTY, "--go", str(fw)))
        flash = sim.flash()  # dumped by the GO
        log = sim.log.read_text()
        sim.stop()
    assert flash[:len(image)] == image
    assert flash[len(image):] == b"\xff" * (FLASH_SIZE - len(image))
    assert "GO 0x08000000" in log
    assert "erased sectors [0, 1, 2]" in log  # 40 KiB + 12 covers the first three 16 KiB sectors
    assert "verify: %d bytes" % len(image) in out and "go: started the application at 0x08000000" in out


@pytest.mark.parametrize("fmt", ["elf", "ihex"])
def test_elf_and_hex_images(tmp_path: Path, tiny_elf: Path, fmt: str) -> None:
    reference = objcopy(tiny_elf, "binary", tmp_path / "ref.bin").read_bytes()
    fw = tiny_elf if fmt == "elf" else objcopy(tiny_elf, "ihex", tmp_path / "tiny.hex")
    with BootSim(tmp_path) as sim:
        _ok(run_flash("--port", str(sim.link), *PTY, "--verify", "--go", str(fw)))
        flash = sim.flash()
    padded = reference + b"\xff" * (-len(reference) % 4)
    assert flash[:len(padded)] == padded  # what binutils says belongs in flash, .data's LMA copy too
    assert flash[len(padded):] == b"\xff" * (FLASH_SIZE - len(padded))


def test_partial_sectors_leave_the_rest_untouched(tmp_path: Path) -> None:
    old = _random(FLASH_SIZE, 2)
    (tmp_path / "old.bin").write_bytes(old)
    image = _random(20 * KIB, 3)
    fw = tmp_path / "part.bin"
    fw.write_bytes(image)
    start = 0x0800_4000 - FLASH_BASE  # sector 1; 20 KiB reaches into sector 2
    with BootSim(tmp_path, "--image-in", str(tmp_path / "old.bin")) as sim:
        out = _ok(run_flash("--port", str(sim.link), *PTY, "--base", "0x08004000", "--verify", str(fw)))
        flash = sim.stop()
    assert "erase: sectors 1,2 " in out
    assert flash[:start] == old[:start]                                    # sector 0 untouched
    assert flash[start:start + len(image)] == image
    assert flash[start + len(image):0xC000] == b"\xff" * (0xC000 - start - len(image))  # rest of 2
    assert flash[0xC000:] == old[0xC000:]                                  # sectors 3.. untouched


def test_hex_with_gap_writes_only_its_segments(tmp_path: Path) -> None:
    def rec(rtype: int, offset: int, data: bytes) -> str:
        body = bytes([len(data)]) + offset.to_bytes(2, "big") + bytes([rtype]) + data
        return ":" + (body + bytes([(-sum(body)) & 0xFF])).hex()
    fw = tmp_path / "gap.hex"
    fw.write_text("\n".join([rec(4, 0, b"\x08\x00"), rec(0, 0x0001, b"\x11\x22\x33"),
                             rec(4, 0, b"\x08\x02"), rec(0, 0x0100, b"\x44" * 8), rec(1, 0, b"")]))
    with BootSim(tmp_path) as sim:
        out = _ok(run_flash("--port", str(sim.link), *PTY, "--verify", str(fw)))
        flash = sim.stop()
    assert flash[:8] == b"\xff\x11\x22\x33\xff\xff\xff\xff"
    assert flash[0x20100:0x20108] == b"\x44" * 8
    assert flash.count(0xFF) == FLASH_SIZE - 11
    assert "erase: sectors 0,5 " in out  # 0x08020100 is in the first 128 KiB sector


@pytest.mark.parametrize("sim_args, flash_args", [
    (("--ignore-erase",), ()),    # the chip claims to erase but does not
    ((), ("--erase", "none")),    # the user skipped the erase over old firmware
])
def test_verify_mismatch_reports_first_address_and_does_not_go(tmp_path: Path, sim_args, flash_args
                                                               ) -> None:
    old = bytearray(b"\xff" * FLASH_SIZE)
    old[0x1234] = 0x00  # one programmed byte under the new image
    old[0x3000:0x3010] = b"\x0f" * 16
    (tmp_path / "old.bin").write_bytes(old)
    image = bytearray(b"\x5a" * (16 * KIB))
    fw = tmp_path / "fw.bin"
    fw.write_bytes(image)
    with BootSim(tmp_path, "--image-in", str(tmp_path / "old.bin"), *sim_args) as sim:
        result = run_flash("--port", str(sim.link), *PTY, "--go", *flash_args, str(fw))
        log = sim.log.read_text()
        flash = sim.stop()
    assert result.returncode == 1
    assert "verify failed: first difference at 0x08001234 (flash 0x00, image 0x5A)" in result.stderr
    assert "no GO" in result.stderr and "Traceback" not in result.stderr
    assert "GO " not in log
    assert flash[0x3000] == 0x5A & 0x0F  # programming only clears bits, as on the chip


def test_erase_all_mass_erases(tmp_path: Path) -> None:
    old = b"\x00" * FLASH_SIZE
    (tmp_path / "old.bin").write_bytes(old)
    fw = tmp_path / "fw.bin"
    fw.write_bytes(b"\x01\x02\x03\x04")
    with BootSim(tmp_path, "--image-in", str(tmp_path / "old.bin")) as sim:
        _ok(run_flash("--port", str(sim.link), *PTY, "--erase", "all", "--verify", str(fw)))
        log = sim.log.read_text()
        flash = sim.stop()
    assert "mass erase" in log
    assert flash == b"\x01\x02\x03\x04" + b"\xff" * (FLASH_SIZE - 4)


def test_legacy_erase_command_when_get_offers_only_0x43(tmp_path: Path) -> None:
    image = _random(20 * KIB, 4)
    fw = tmp_path / "fw.bin"
    fw.write_bytes(image)
    # Preloaded with the image inverted: verify can only pass if ERASE 0x43 really erased.
    (tmp_path / "inv.bin").write_bytes(bytes(b ^ 0xFF for b in image))
    with BootSim(tmp_path, "--legacy-erase", "--image-in", str(tmp_path / "inv.bin")) as sim:
        out = _ok(run_flash("--port", str(sim.link), *PTY, "--verify", str(fw)))
        flash = sim.stop()
    assert "legacy erase" in out
    assert flash[:len(image)] == image


def test_dry_run_touches_no_port(tmp_path: Path, tiny_elf: Path) -> None:
    result = run_flash("--port", str(tmp_path / "no-such-port"), "--go", "--dry-run", str(tiny_elf))
    out = _ok(result)
    assert "erase: sector 0 (16 KiB, 0x08000000-0x08003FFF)" in out
    assert "write: 636 bytes in 3 blocks" in out and "go: 0x08000000" in out
    with BootSim(tmp_path) as sim:  # a live bootloader sees nothing either
        _ok(run_flash("--port", str(sim.link), *PTY, "--dry-run", str(tiny_elf)))
        log = sim.log.read_text()
        flash = sim.stop()
    assert "synchronised" not in log and flash == b"\xff" * FLASH_SIZE


def test_dry_run_needs_no_port(tmp_path: Path, tiny_elf: Path) -> None:
    out = _ok(run_flash("--dry-run", "--go", str(tiny_elf)))
    assert "write: 636 bytes in 3 blocks" in out and "go: 0x08000000" in out


def test_typical_use_command_on_the_simulator_twice(tmp_path: Path) -> None:
    """docs/flash.md's "Typical use" line with the simulator's pty as PORT, no --parity: the default
    (auto) talks 8N1 on a pty. The second run used to end in `termios.error: (22, ...)`."""
    images = [_random(8 * KIB, 11), _random(6 * KIB, 12)]
    with BootSim(tmp_path, "--app-mode") as sim:
        for i, image in enumerate(images):
            (tmp_path / "fw.bin").write_bytes(image)
            result = run_flash("--port", str(sim.link), "--go", str(tmp_path / "fw.bin"))
            out = _ok(result)
            assert ("port: %s is a pseudo-terminal, which carries no parity: talking 8N1"
                    % sim.link) in result.stderr + out, i
            assert "go: started the application at 0x08000000" in result.stderr + out, i
        flash = sim.stop()
    assert flash[:len(images[1])] == images[1]


def test_via_app_entry_and_back_after_go(tmp_path: Path) -> None:
    first, second = _random(8 * KIB, 5), _random(12 * KIB, 6)
    (tmp_path / "a.bin").write_bytes(first)
    (tmp_path / "b.bin").write_bytes(second)
    with BootSim(tmp_path, "--app-mode") as sim:
        out = _ok(run_flash("--port", str(sim.link), *PTY, "--go", str(tmp_path / "a.bin")))
        assert "application jumped to the bootloader" in out
        assert sim.flash()[:len(first)] == first
        # After GO the application runs again: a second flash goes through ENTER_BOOTLOADER again.
        out = _ok(run_flash("--port", str(sim.link), *PTY, "--enter", "via-app", "--go",
                            str(tmp_path / "b.bin")))
        assert "application jumped to the bootloader" in out
        log = sim.log.read_text()
        flash = sim.stop()
    assert log.count("ENTER_BOOTLOADER: jumping to the ROM") == 2
    assert flash[:len(second)] == second


def test_via_app_disarms_an_armed_application_first(tmp_path: Path) -> None:
    image = _random(4 * KIB, 9)
    (tmp_path / "a.bin").write_bytes(image)
    with BootSim(tmp_path, "--app-mode", "--app-armed") as sim:
        out = _ok(run_flash("--port", str(sim.link), *PTY, "--verify", str(tmp_path / "a.bin")))
        log = sim.log.read_text()
        flash = sim.stop()
    assert "application jumped to the bootloader" in out
    assert "ENTER_BOOTLOADER refused in state STOPPING" in log  # the first try, mid-ramp
    assert flash[:len(image)] == image


def test_wrong_chip_id_names_both(tmp_path: Path) -> None:
    fw = tmp_path / "fw.bin"
    fw.write_bytes(b"\x00" * 64)
    with BootSim(tmp_path, "--pid", "0x0419") as sim:
        result = run_flash("--port", str(sim.link), *PTY, str(fw))
        flash = sim.stop()
    assert result.returncode == 1
    assert "chip id 0x0419 is not the expected STM32F405 (0x0413)" in result.stderr
    assert flash == b"\xff" * FLASH_SIZE  # nothing erased or written


def test_read_back(tmp_path: Path) -> None:
    image = _random(3 * KIB + 100, 7)
    (tmp_path / "old.bin").write_bytes(image)
    with BootSim(tmp_path, "--image-in", str(tmp_path / "old.bin")) as sim:
        _ok(run_flash("--port", str(sim.link), *PTY, "--read-back", str(tmp_path / "rb.bin"),
                      "--length", str(len(image))))
        sim.stop()
    assert (tmp_path / "rb.bin").read_bytes() == image


def test_last_sector(tmp_path: Path) -> None:
    image = _random(256, 8)
    fw = tmp_path / "top.bin"
    fw.write_bytes(image)
    with BootSim(tmp_path) as sim:
        out = _ok(run_flash("--port", str(sim.link), *PTY, "--base", "0x080FFF00", "--verify", str(fw)))
        flash = sim.stop()
    assert "erase: sector 11 " in out
    assert flash[-256:] == image and flash[:-256] == b"\xff" * (FLASH_SIZE - 256)


REAL_BUILD = Path(__file__).resolve().parents[1] / "mcu" / "build" / "stm32f405"


@pytest.mark.parametrize("name", ["motor_ctrl.elf", "motor_ctrl.hex"])
def test_real_motor_ctrl_image(tmp_path: Path, name: str) -> None:
    """The motor program as the mcu build makes it, when it has been built."""
    if not (REAL_BUILD / name).exists():
        pytest.skip("mcu/build/stm32f405/%s not built" % name)
    fw = tmp_path / name
    fw.write_bytes((REAL_BUILD / name).read_bytes())  # a copy: a rebuild may be under way
    ref = tmp_path / "ref.bin"
    flags = ["-I", "ihex"] if name.endswith(".hex") else []
    subprocess.run(["arm-none-eabi-objcopy", *flags, "-O", "binary", str(fw), str(ref)], check=True)
    reference = ref.read_bytes()
    with BootSim(tmp_path) as sim:
        _ok(run_flash("--port", str(sim.link), *PTY, "--go", str(fw)))
        flash = sim.flash()
    assert flash[:len(reference)] == reference
