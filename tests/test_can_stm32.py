"""The STM32F405 CAN driver (mcu/board/stm32f405_can.c) in the cross-built image: its interrupt handlers
sit in the vector table at bxCAN1's positions, the driver is linked and the core calls it, and the QEMU
variant (no bxCAN) still builds. The BTR value the driver writes comes from can_map_btr, checked here."""
from __future__ import annotations

import shutil
import struct
import subprocess

import pytest

from tests.hil_sim.mcu_runner import BUILD_DIR, build

pytestmark = pytest.mark.skipif(shutil.which("arm-none-eabi-gcc") is None,
                                reason="arm-none-eabi-gcc missing (make deps installs it)")

ELF = BUILD_DIR / "stm32f405" / "motor_ctrl.elf"
IRQS = {"CAN1_TX_IRQHandler": 19, "CAN1_RX0_IRQHandler": 20, "CAN1_SCE_IRQHandler": 22}  # RM0090 table 61


def symbols() -> dict[str, int]:
    nm = subprocess.run(["arm-none-eabi-nm", str(ELF)], capture_output=True, text=True, check=True).stdout
    return {p[2]: int(p[0], 16) for p in (l.split() for l in nm.splitlines()) if len(p) == 3}


@pytest.fixture(scope="module")
def image() -> bytes:
    build("stm32f405")
    return (BUILD_DIR / "stm32f405" / "motor_ctrl.bin").read_bytes()


def test_can_interrupts_are_in_the_vector_table(image):
    sym = symbols()
    for name, irq in IRQS.items():
        vec = struct.unpack_from("<I", image, 4 * (16 + irq))[0]
        assert vec & 1, name                                     # Thumb bit
        assert vec & ~1 == sym[name], "%s: vector %#x, handler at %#x" % (name, vec, sym[name])
        assert sym[name] != sym["Default_Handler"]
    for name in ("hal_can_send", "hal_can_recv", "hal_can_bus_off", "hal_can_counters",
                 "stm32_can_init", "stm32_can_filter", "can_map_encode", "can_map_decode", "mc_can_enable"):
        assert name in sym, name


def test_driver_touches_only_bxcan1_and_gpiob():
    src = (BUILD_DIR.parent / "board" / "stm32f405_can.c").read_text()
    assert "#define CAN1_BASE     0x40006400u" in src          # RM0090: bxCAN1
    assert "0x40020400u" in src                                # GPIOB (PB8/PB9)
    core = (BUILD_DIR.parent / "can_map.c").read_text()
    assert "0x4000" not in core and "REG(" not in core          # the mapping stays portable


@pytest.mark.parametrize("bitrate,brp", [(500_000, 6), (1_000_000, 3), (250_000, 12), (125_000, 24)])
def test_bit_timing(bitrate, brp):
    """can_map_btr (what the driver writes to CAN_BTR) from APB1 = 42 MHz."""
    import ctypes
    lib = ctypes.CDLL(str(build("lib")))
    lib.can_map_btr.restype = ctypes.c_uint32
    lib.can_map_btr.argtypes = [ctypes.c_uint32, ctypes.c_uint32]
    btr = lib.can_map_btr(42_000_000, bitrate)
    assert btr & 0x3FF == brp - 1                              # BRP
    assert (btr >> 16) & 0xF == 11 - 1 and (btr >> 20) & 0x7 == 2 - 1 and (btr >> 24) & 0x3 == 0
    assert 42_000_000 / (brp * (1 + 11 + 2)) == bitrate        # exact: no bit-rate error
    assert lib.can_map_btr(42_000_000, 800_000) == 0           # 42 MHz / 14 / 800k is not whole
    assert lib.can_map_btr(42_000_000, 0) == 0


def test_qemu_variant_builds_without_can():
    build("netduinoplus2")
    elf = BUILD_DIR / "netduinoplus2" / "motor_ctrl.elf"
    nm = subprocess.run(["arm-none-eabi-nm", str(elf)], capture_output=True, text=True, check=True).stdout
    assert "hal_can_send" in nm
