"""The `hil` build (`make -C mcu hil`): the STM32F405 image for a real board in the simulator's board
tier (docs/hil.md "With your board"). It keeps the chip's set-up (clocks waited for, pins, IWDG, CAN)
and adds the plant port of the QEMU variant on USART2, so its USART2 interrupt and the plant code
are linked in, and it reports its own board id."""
from __future__ import annotations

import shutil
import struct
import subprocess

import pytest

from firmware import protocol as P
from tests.hil_sim.mcu_runner import BUILD_DIR, build

pytestmark = pytest.mark.skipif(shutil.which("arm-none-eabi-gcc") is None,
                                reason="arm-none-eabi-gcc missing (make deps installs it)")

IRQS = {"USART1_IRQHandler": 37, "USART2_IRQHandler": 38, "CAN1_RX0_IRQHandler": 20}  # RM0090 table 61


def _symbols(elf) -> dict[str, int]:
    nm = subprocess.run(["arm-none-eabi-nm", str(elf)], capture_output=True, text=True, check=True).stdout
    return {p[2]: int(p[0], 16) for p in (line.split() for line in nm.splitlines()) if len(p) == 3}


def test_hil_image_has_the_plant_port_and_the_chip_set_up():
    elf = build("hil")
    build("netduinoplus2")
    image = (BUILD_DIR / "hil" / "motor_ctrl.bin").read_bytes()
    sym = _symbols(elf)
    for name, irq in IRQS.items():
        vec = struct.unpack_from("<I", image, 4 * (16 + irq))[0]
        assert vec & ~1 == sym[name] != sym["Default_Handler"], name
    for name in ("qemu_plant_init", "qemu_plant_send", "qemu_clock_us", "stm32_can_init"):
        assert name in sym, name
    src = (BUILD_DIR.parent / "board" / "stm32f405.c").read_text()
    assert "#ifdef BOARD_HIL\n#define BOARD_PLANT_PORT 1\n#endif" in src    # not BOARD_EMULATED
    assert (BUILD_DIR / "hil" / "build_id.txt").read_text().strip() != (
        BUILD_DIR / "netduinoplus2" / "build_id.txt").read_text().strip()
    assert P.BOARD_NAMES[P.BOARD_STM32F405_HIL] == "stm32f405-hil"
