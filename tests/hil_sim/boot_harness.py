"""Test/bench helpers: run the bootloader simulator as a process and flashers against it."""
from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
FLASH_PY = ROOT / "tools" / "flash.py"
FLASH_BASE = 0x0800_0000


class BootSim:
    """`python -m tests.hil_sim bootloader` on a pty at `<dir>/ttyBOOT`; `stop()` returns flash."""

    def __init__(self, workdir: Path, *args: str, name: str = "ttyBOOT") -> None:
        self.link = workdir / name
        self.image_out = workdir / (name + "_flash.bin")
        self.log = workdir / (name + "_sim.log")
        self._log_file = open(self.log, "w")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "tests.hil_sim", "bootloader", "--pty-link", str(self.link),
             "--image-out", str(self.image_out), *args],
            cwd=ROOT, stdout=subprocess.PIPE, stderr=self._log_file, text=True)
        assert self.proc.stdout is not None
        self.pty = self.proc.stdout.readline().strip()  # printed once the pty is ready
        if not self.pty:
            self.proc.wait(5)
            raise RuntimeError("simulator did not start: " + self.log.read_text())

    def flash(self, timeout: float = 20.0) -> bytes:
        """The flash dump the simulator wrote after a GO (waits for it to appear)."""
        deadline = time.monotonic() + timeout
        while not self.image_out.exists():
            if time.monotonic() > deadline:
                raise AssertionError("no flash dump after GO")
            time.sleep(0.02)
        return self.image_out.read_bytes()

    def stop(self) -> bytes:
        """Terminate (SIGTERM: the simulator dumps flash) and return the whole 1 MiB."""
        if self.proc.poll() is None:
            self.proc.terminate()
            self.proc.wait(10)
        self._log_file.close()
        return self.image_out.read_bytes()

    def __enter__(self) -> "BootSim":
        return self

    def __exit__(self, *exc: object) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5)
        if not self._log_file.closed:
            self._log_file.close()


def run_flash(*args: str, timeout: float = 120, stdin: int | None = subprocess.DEVNULL,
              retry_busy: bool = True) -> subprocess.CompletedProcess:
    """tools/flash.py as a user runs it (a script, its own process), output captured.

    On a shared machine a pty number freed by one test is reused by the next pty anywhere, and
    another suite's reconnecting serial link may open it through its stale symlink for a moment:
    flash.py then (rightly) says the port is busy. `retry_busy` runs it again in that case."""
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    for attempt in range(4):
        result = subprocess.run([sys.executable, str(FLASH_PY), *args], cwd=ROOT, env=env,
                                stdin=stdin, capture_output=True, text=True, timeout=timeout)
        if not (retry_busy and "is busy: another program" in result.stderr) or attempt == 3:
            return result
        time.sleep(1.0)
    return result


# A tiny Cortex-M4 program: vector table + code in flash, and initialised .data that runs in RAM
# (VMA 0x20000000) but is stored in flash (LMA after .text): the loader must use LMAs.
_TEST_C = r"""
extern unsigned long _estack;
void reset_handler(void);
__attribute__((section(".isr_vector"), used))
const void *vectors[] = { &_estack, (void *)reset_handler };
volatile unsigned int counter = 0x12345678;
unsigned char table[600] = { 1, 2, 3, 4, 5, 6, 7, 8, [599] = 0xAB };
void reset_handler(void) { for (;;) { counter += table[counter & 511]; } }
"""
_TEST_LD = r"""
MEMORY { FLASH (rx) : ORIGIN = 0x08000000, LENGTH = 1024K
         RAM (rwx)  : ORIGIN = 0x20000000, LENGTH = 128K }
_estack = ORIGIN(RAM) + LENGTH(RAM);
SECTIONS {
  .isr_vector : { KEEP(*(.isr_vector)) } > FLASH
  .text : { *(.text*) *(.rodata*) } > FLASH
  .data : { *(.data*) } > RAM AT > FLASH
  .bss : { *(.bss*) *(COMMON) } > RAM
}
"""


def build_test_elf(workdir: Path) -> Path:
    """Compile the tiny program with arm-none-eabi-gcc; returns the .elf path."""
    src, ld, elf = workdir / "tiny.c", workdir / "tiny.ld", workdir / "tiny.elf"
    src.write_text(_TEST_C)
    ld.write_text(_TEST_LD)
    subprocess.run(["arm-none-eabi-gcc", "-mcpu=cortex-m4", "-mthumb", "-O1", "-nostdlib",
                    "-nostartfiles", "-T", str(ld), "-o", str(elf), str(src)],
                   check=True, capture_output=True)
    return elf


def objcopy(elf: Path, fmt: str, out: Path) -> Path:
    """binutils' own conversion (an independent reference for our loaders)."""
    subprocess.run(["arm-none-eabi-objcopy", "-O", fmt, str(elf), str(out)], check=True,
                   capture_output=True)
    return out
