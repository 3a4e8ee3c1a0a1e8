"""The STM32F405 image: cross-built with -Werror, within its flash/RAM budget, a sane vector table,
the build id compiled in, and a portable core that never touches registers or vendor headers."""
from __future__ import annotations

import re
import shutil
import struct
import subprocess

import pytest

from tests.hil_sim.mcu_runner import BUILD_DIR, MCU_DIR, build, build_id

pytestmark = pytest.mark.skipif(shutil.which("arm-none-eabi-gcc") is None,
                                reason="arm-none-eabi-gcc missing (make deps installs it)")

OUT = BUILD_DIR / "stm32f405"
FLASH_BASE = 0x08000000


def symbols() -> dict[str, int]:
    nm = subprocess.run(["arm-none-eabi-nm", str(OUT / "motor_ctrl.elf")], capture_output=True,
                        text=True, check=True).stdout
    return {parts[2]: int(parts[0], 16) for parts in (l.split() for l in nm.splitlines()) if len(parts) == 3}


def sections() -> dict[str, int]:
    out = subprocess.run(["arm-none-eabi-objdump", "-h", str(OUT / "motor_ctrl.elf")], capture_output=True,
                         text=True, check=True).stdout
    return {m.group(1): int(m.group(2), 16)
            for m in re.finditer(r"^\s*\d+\s+(\S+)\s+([0-9a-f]+)", out, re.M)}


@pytest.fixture(scope="module")
def image() -> bytes:
    build("stm32f405")
    for ext in ("elf", "bin", "hex", "map"):
        assert (OUT / ("motor_ctrl." + ext)).stat().st_size > 0
    return (OUT / "motor_ctrl.bin").read_bytes()


def test_cross_build_uses_werror_and_the_cortex_m4f_flags(image):
    cmd = subprocess.run(["make", "-B", "-n", "-C", str(MCU_DIR), "stm32f405"], capture_output=True,
                         text=True, check=True).stdout
    line = next(l for l in cmd.splitlines() if l.startswith("arm-none-eabi-gcc"))
    for flag in ("-Werror", "-Wall", "-Wextra", "-mcpu=cortex-m4", "-mthumb", "-mfloat-abi=hard",
                 "-mfpu=fpv4-sp-d16", "-Os", "-ffunction-sections", "-fdata-sections",
                 "-Wl,--gc-sections", "--specs=nano.specs"):
        assert flag in line.split(), flag


def test_fits_the_budget(image):
    sec = sections()
    text = sec[".isr_vector"] + sec[".text"] + sec.get(".ARM.exidx", 0) + sec.get(".data", 0)
    ram = sec.get(".data", 0) + sec[".bss"] + sec.get(".noinit", 0)
    assert text <= 24 * 1024
    assert ram <= 8 * 1024
    assert len(image) == text                     # the .bin is exactly the flash contents


def test_vector_table(image):
    sym = symbols()
    sp, reset = struct.unpack_from("<II", image, 0)
    assert sp == 0x20000000 + 128 * 1024
    assert reset == sym["Reset_Handler"] | 1      # Thumb bit
    vec = struct.unpack_from("<98I", image, 0)
    assert vec[15] == sym["SysTick_Handler"] | 1
    assert vec[16 + 37] == sym["USART1_IRQHandler"] | 1
    assert vec[3] & 1 and vec[3] != 0               # HardFault goes to the outputs-off handler


def test_build_id_is_in_the_image(image):
    bid = build_id("stm32f405")
    assert bid != 0
    addr = symbols()["mc_build_id"]
    assert struct.unpack_from("<I", image, addr - FLASH_BASE)[0] == bid


def test_portable_core_has_no_registers_or_vendor_headers():
    core = ["motor_ctrl.c", "protocol.c", "cobs.c", "control.c", "params.c", "motor_ctrl.h",
            "protocol.h", "cobs.h", "control.h", "params.h", "hal.h"]
    for name in core:
        src = (MCU_DIR / name).read_text()
        assert "stm32f405_regs" not in src and "REG(" not in src, name
        assert not re.search(r"0x[4E][0-9A-F]{7}u?\b", src, re.I), name     # peripheral addresses
        assert "malloc" not in src and "#include <unistd.h>" not in src, name
    for path in (MCU_DIR / "board").glob("stm32f405*"):
        src = path.read_text()
        assert "stm32f4xx.h" not in src and "HAL_" not in src, path


def test_missing_cross_compiler_fails_clearly():
    proc = subprocess.run(["make", "-C", str(MCU_DIR), "stm32f405", "CROSS=/nonexistent/arm-none-eabi-"],
                          capture_output=True, text=True)
    assert proc.returncode != 0
    assert "not found" in proc.stderr and "gcc-arm-none-eabi" in proc.stderr
