"""MCU figures: STM32F405 image size (flash, RAM) and the C frame parser's host throughput."""
from __future__ import annotations

import re
import statistics
import subprocess

from tests.hil_sim.mcu_runner import BUILD_DIR, build


def elf_sections(elf) -> dict[str, int]:
    """Section name -> size in bytes of an ELF (arm-none-eabi-objdump -h), for the flash/RAM figures."""
    out = subprocess.run(["arm-none-eabi-objdump", "-h", str(elf)], capture_output=True, text=True,
                         check=True).stdout
    return {m.group(1): int(m.group(2), 16)
            for m in re.finditer(r"^\s*\d+\s+(\S+)\s+([0-9a-f]+)", out, re.M)}


def measure() -> dict[str, float | int]:
    elf = build("stm32f405")
    sec = elf_sections(elf)
    flash = sec[".isr_vector"] + sec[".text"] + sec.get(".ARM.exidx", 0)
    ram = sec.get(".data", 0) + sec[".bss"] + sec.get(".noinit", 0)   # without the stack reserve
    build("tools")
    runs = []
    for _ in range(3):
        out = subprocess.run([str(BUILD_DIR / "tools" / "frametool"), "bench", "100"],
                             capture_output=True, text=True, check=True).stdout
        runs.append(float(out.split("mb_s")[1]))
    return {
        "fw_text_bytes": flash,
        "fw_data_bytes": sec.get(".data", 0),
        "fw_ram_bytes": ram,
        "mcu_parser_mb_s": round(statistics.median(runs), 1),
    }
