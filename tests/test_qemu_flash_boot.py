"""Flash, then boot: tools/flash.py writes the netduinoplus2 firmware into the AN3155 bootloader
simulator, and the 1 MiB flash image the simulator dumps is what QEMU boots. The booted program
answers HELLO with the build id the build recorded (mcu/build/netduinoplus2/build_id.txt).

QEMU loads a -kernel file that is not an ELF as a raw image at address 0, where netduinoplus2
aliases its flash (0x08000000): the dump's first words are the vector table (initial SP, reset
handler in 0x0800xxxx), exactly what the chip's flash holds after a real flashing."""
from __future__ import annotations

import struct
import time

import pytest

from firmware import protocol as P
from firmware.hal.link import open_link
from tests.hil_sim import mcu_runner
from tests.hil_sim.boot_harness import FLASH_BASE, BootSim, run_flash
from tests.hil_sim.qemu_runner import BOARD, QemuMcu
from tests.qemu_tier import qemu_tools  # noqa: F401  (autouse: skip or, in CI, fail without QEMU)
from tests.test_link_contract import CFG, link_config, pump

pytestmark = pytest.mark.timeout(180)
FLASH_SIZE = 1024 * 1024


@pytest.mark.parametrize("fmt", ["bin", "elf"])
def test_flash_dump_boot_hello(tmp_path, fmt):
    elf = mcu_runner.build(BOARD)
    image = elf.with_suffix(".bin")
    want_id = mcu_runner.build_id(BOARD)
    firmware = image if fmt == "bin" else elf

    # 1. flash: the real flasher against the bootloader simulator on a pty
    with BootSim(tmp_path) as sim:
        result = run_flash("--port", str(sim.link), "--parity", "none", "--go", str(firmware))
        assert result.returncode == 0, result.stdout + result.stderr
        assert "go: started the application at 0x08000000" in result.stdout
        flash = sim.flash()                          # the dump the simulator wrote after the GO
        sim.stop()
    dump = tmp_path / "ttyBOOT_flash.bin"
    assert len(flash) == FLASH_SIZE
    body = image.read_bytes()
    assert flash[:len(body)] == body                  # what the build made is what flash holds
    assert flash[len(body):] == b"\xff" * (FLASH_SIZE - len(body))       # the rest erased
    sp, reset = struct.unpack_from("<II", flash)
    assert 0x2000_0000 < sp <= 0x2002_0000 and FLASH_BASE < reset < FLASH_BASE + len(body)

    # 2. boot the dump in QEMU; 3. it answers HELLO with the recorded build id
    with QemuMcu(tmp_path / "qemu", plant=False, image=dump) as mcu:
        with open_link(link_config("serial", mcu)) as lk:
            hello = lk.wait_hello(10.0)
            assert hello.build_id == want_id, "booted %08x, build recorded %08x" % (hello.build_id, want_id)
            assert hello.board == P.BOARD_NETDUINOPLUS2
            pump(lk, lambda: lk.telemetry_count > 2)
            assert lk.telemetry.state == P.STATE_DISARMED       # boots disarmed
            lk.configure(CFG.drive, 5.0)                        # and takes commands
            t_end = time.monotonic() + 0.2
            while time.monotonic() < t_end:
                lk.poll()
            assert lk.telemetry.frames_ok > 0
