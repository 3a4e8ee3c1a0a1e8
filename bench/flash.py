"""Flashing speed at a realistic 115200 baud: tools/flash.py vs stm32flash, same simulator.

The simulator runs with --timing (bytes cross the pty no faster than 115200 8N1 would carry
them), so these are wire-bound figures comparable to a real chip, minus the erase time.
"""
from __future__ import annotations

import random
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

from tests.hil_sim.boot_harness import BootSim, run_flash

SIZE = 64 * 1024


def _timed(fn) -> float:
    t0 = time.monotonic()
    fn()
    return time.monotonic() - t0


def measure() -> dict[str, float | str]:
    figures: dict[str, float | str] = {}
    with tempfile.TemporaryDirectory(prefix="bench_flash_") as tmp:
        work = Path(tmp)
        img = work / "img64k.bin"
        img.write_bytes(random.Random(64).randbytes(SIZE))

        def ours() -> None:
            r = run_flash("--port", str(sim.link), "--parity", "none", "--baud", "115200",
                          "--verify", "--quiet", str(img))
            if r.returncode:
                raise RuntimeError("flash.py failed: " + r.stderr.strip())

        def theirs() -> None:
            r = subprocess.run(["stm32flash", "-m", "8n1", "-b", "115200", "-w", str(img), "-v",
                                "-S", "0x08000000", str(sim.link)], capture_output=True, text=True,
                               timeout=300)
            if r.returncode:
                raise RuntimeError("stm32flash failed: " + r.stderr.strip()[-300:])

        # The floor: bytes that must cross the wire at 10 bits each (per 256-byte block: a WRITE
        # of 2 + 5 + 258 bytes and its 3 ACKs, a READ of 2 + 5 + 2 bytes, 3 ACKs and 256 data).
        blocks = SIZE // 256
        figures["flash_64k_wire_floor_s"] = round(blocks * (265 + 3 + 9 + 3 + 256) * 10 / 115200, 3)
        with BootSim(work, "--timing", "--baud", "115200", "--quiet") as sim:
            figures["flash_64k_s"] = round(_timed(ours), 3)
            if shutil.which("stm32flash"):
                figures["flash_64k_stm32flash_s"] = round(_timed(theirs), 3)
                figures["flash_speed_ratio"] = round(
                    figures["flash_64k_stm32flash_s"] / figures["flash_64k_s"], 3)
            else:  # a missing figure is never silent
                figures["flash_stm32flash_error"] = "stm32flash not installed (Debian package stm32flash)"
            flash = sim.stop()
        if flash[:SIZE] != img.read_bytes():
            raise RuntimeError("flash content differs from the image after the bench")
    return figures
